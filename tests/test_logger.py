"""Tests for fpdrl_mjx.logger: metrics files (JSONL/CSV/TensorBoard) and console progress."""

from __future__ import annotations

import csv
import io
import json
import math
import struct
from pathlib import Path

import pytest

from fpdrl_mjx.logger import MetricsWriter, Progress, format_eta, format_line, read_metrics


class FakeClock:
    """Monotonic clock the test advances by hand."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _csv_rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


# -- MetricsWriter ------------------------------------------------------------------------------


def test_jsonl_round_trip_nan_is_null(tmp_path: Path) -> None:
    with MetricsWriter(tmp_path, tensorboard=False) as w:
        w.write({"env_steps": 100, "loss": 0.5, "eval_return": float("nan")})
        w.write({"env_steps": 200, "loss": float("inf"), "eval_return": 3.0})
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 2
    # Valid strict JSON: no NaN/Infinity tokens.
    for line in lines:
        json.loads(line, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert '"eval_return": null' in lines[0]
    recs = read_metrics(tmp_path)  # a run dir works ...
    assert recs == read_metrics(tmp_path / "metrics.jsonl")  # ... as does the file
    assert recs == [
        {"env_steps": 100, "loss": 0.5, "eval_return": None},
        {"env_steps": 200, "loss": None, "eval_return": 3.0},
    ]


def test_write_flushes_each_record(tmp_path: Path) -> None:
    w = MetricsWriter(tmp_path, tensorboard=False)
    w.write({"env_steps": 1, "x": 1.0})
    # Readable before close: a crash after write() loses nothing.
    assert read_metrics(tmp_path) == [{"env_steps": 1, "x": 1.0}]
    assert _csv_rows(tmp_path / "metrics.csv")[1] == [{"env_steps": "1", "x": "1.0"}]
    w.close()
    w.close()  # idempotent


def test_numpy_scalars_are_accepted(tmp_path: Path) -> None:
    np = pytest.importorskip("numpy")
    with MetricsWriter(tmp_path, tensorboard=False) as w:
        w.write({"env_steps": np.int64(5), "x": np.float32(0.5), "y": np.float64("nan")})
    assert read_metrics(tmp_path) == [{"env_steps": 5, "x": 0.5, "y": None}]


def test_csv_header_extends_on_new_key(tmp_path: Path) -> None:
    with MetricsWriter(tmp_path, tensorboard=False) as w:
        w.write({"env_steps": 1, "loss": 1.0})
        w.write({"env_steps": 2, "loss": 0.9})
        w.write({"env_steps": 3, "loss": 0.8, "eval_return": 10.0})
        w.write({"env_steps": 4, "loss": float("nan")})
    header, rows = _csv_rows(tmp_path / "metrics.csv")
    assert header == ["env_steps", "loss", "eval_return"]
    assert [r["env_steps"] for r in rows] == ["1", "2", "3", "4"]
    assert rows[0]["eval_return"] == ""
    assert rows[2]["eval_return"] == "10.0"
    assert rows[3]["loss"] == ""  # NaN -> empty cell, like null in JSON
    # Exactly one header line.
    assert (tmp_path / "metrics.csv").read_text().count("env_steps") == 1


def test_resume_appends_and_fresh_truncates(tmp_path: Path) -> None:
    with MetricsWriter(tmp_path, tensorboard=False) as w:
        w.write({"env_steps": 1, "a": 1.0})
    with MetricsWriter(tmp_path, tensorboard=False, resume=True) as w:
        w.write({"env_steps": 2, "a": 2.0, "b": 5})
    assert [r["env_steps"] for r in read_metrics(tmp_path)] == [1, 2]
    header, rows = _csv_rows(tmp_path / "metrics.csv")
    assert header == ["env_steps", "a", "b"]
    assert [r["env_steps"] for r in rows] == ["1", "2"]

    with MetricsWriter(tmp_path, tensorboard=False) as w:  # resume=False
        w.write({"env_steps": 9, "c": 0.0})
    assert read_metrics(tmp_path) == [{"env_steps": 9, "c": 0.0}]
    header, rows = _csv_rows(tmp_path / "metrics.csv")
    assert header == ["env_steps", "c"] and len(rows) == 1


def test_resume_repairs_torn_line_and_drops_after_checkpoint(tmp_path: Path) -> None:
    with MetricsWriter(tmp_path, tensorboard=False) as w:
        for s in (100, 200, 300):
            w.write({"env_steps": s, "a": float(s)})
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"env_steps": 400, "a"')  # process killed mid-write
    with pytest.warns(UserWarning, match="unparsable"):
        w = MetricsWriter(tmp_path, tensorboard=False, resume=True, resume_step=200)
    with w:
        w.write({"env_steps": 300, "a": -1.0})
    assert read_metrics(tmp_path) == [
        {"env_steps": 100, "a": 100.0},
        {"env_steps": 200, "a": 200.0},
        {"env_steps": 300, "a": -1.0},
    ]
    assert [r["a"] for r in _csv_rows(tmp_path / "metrics.csv")[1]] == ["100.0", "200.0", "-1.0"]


def _tb_scalars(tb_dir: Path) -> list[tuple[str, int, float]]:
    """(tag, step, value) of every scalar in the event files (TFRecord framing, Event protos)."""
    from tensorboardX.proto import event_pb2

    out = []
    for path in sorted(tb_dir.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        pos = 0
        while pos < len(data):
            (length,) = struct.unpack("<Q", data[pos : pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12 : pos + 12 + length])
            pos += 12 + length + 4  # length, length crc, payload, payload crc
            for v in event.summary.value:
                out.append((v.tag, event.step, v.simple_value))
    return out


def test_tensorboard_event_file(tmp_path: Path) -> None:
    with MetricsWriter(tmp_path) as w:
        w.write({"env_steps": 10, "loss": 1.0, "eval_return": float("nan")})
        w.write({"env_steps": 20, "loss": 0.5, "seed": 1})
    events = list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert len(events) == 1 and events[0].stat().st_size > 0
    # env_steps is the step, not a curve; null (NaN) values are skipped; seeds get own tags.
    assert _tb_scalars(tmp_path / "tb") == [("loss", 10, 1.0), ("loss/seed_1", 20, 0.5)]
    # A fresh (non-resume) writer drops old event files rather than overlaying both runs.
    with MetricsWriter(tmp_path) as w:
        w.write({"env_steps": 30, "loss": 2.0})
    assert _tb_scalars(tmp_path / "tb") == [("loss", 30, 2.0)]


# -- formatting ---------------------------------------------------------------------------------


def test_format_line_full() -> None:
    line = format_line(
        40960,
        1_000_000,
        env_steps_per_s=21345.4,
        updates_per_s=5336.0,
        eval_return=512.34,
        train_return=480.06,
        alpha=0.12,
        eta_s=751,
    )
    assert line == (
        "step 40960/1000000 (4.1%) | 21,345 env-steps/s | 5,336 upd/s | eval 512.3 | "
        "train 480.1 | alpha 0.12 | ETA 0:12:31"
    )


def test_format_line_missing_values() -> None:
    assert format_line(0, 1000) == (
        "step 0/1000 (0.0%) | - env-steps/s | - upd/s | eval - | train - | alpha - | ETA -"
    )


def test_format_eta() -> None:
    assert format_eta(None) == "-"
    assert format_eta(math.inf) == "-"
    assert format_eta(0) == "0:00:00"
    assert format_eta(90061) == "25:01:01"


# -- Progress -----------------------------------------------------------------------------------


def test_progress_plain_lines_are_throttled(capsys: pytest.CaptureFixture[str]) -> None:
    clock = FakeClock()
    p = Progress(1000, interactive=False, print_every_s=10.0, clock=clock)
    p.update(100, {"env_steps_per_s": 50.0, "eval_return": 1.5})  # first update prints
    for step in range(200, 600, 100):
        clock.t += 2.0
        p.update(step, {"env_steps_per_s": 50.0})  # t = 2, 4, 6, 8: within the interval
    clock.t = 10.0
    p.update(600, {"env_steps_per_s": 50.0})  # 10 s after the last print -> prints
    clock.t = 12.0
    p.update(700, {"env_steps_per_s": 50.0, "alpha": 0.2})  # pending until close
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2
    assert out[0].startswith("step 100/1000 (10.0%) | 50 env-steps/s")
    assert out[1].startswith("step 600/1000 (60.0%)")
    # Eval return persists from the earlier update; ETA from the measured 50 steps/s average.
    assert "eval 1.5" in out[1] and out[1].endswith("ETA 0:00:08")

    p.close()
    final = capsys.readouterr().out.splitlines()
    assert final == [
        "step 700/1000 (70.0%) | 50 env-steps/s | - upd/s | eval 1.5 | train - | alpha 0.2 "
        "| ETA 0:00:06"
    ]
    p.close()  # idempotent, prints nothing more
    assert capsys.readouterr().out == ""


def test_progress_eta_under_a_time_limit(capsys: pytest.CaptureFixture[str]) -> None:
    # 100 steps/s with 900 steps left is 9 s by the step count; a 5 s time limit set at t = 0
    # ends the run first (at t = 4: 1 s left), and the step count wins once it is the sooner.
    clock = FakeClock()
    p = Progress(1000, interactive=False, print_every_s=0.0, clock=clock, time_limit_s=5.0)
    p.update(0, {})
    clock.t = 1.0
    p.update(100, {})
    assert p.line().endswith("ETA 0:00:04")
    clock.t = 4.0
    p.update(400, {})
    assert p.line().endswith("ETA 0:00:01")
    q = Progress(1000, interactive=False, clock=clock, time_limit_s=600.0)
    q.update(0, {})
    clock.t = 5.0
    q.update(900, {})  # 900 steps in 1 s: 100 left take 0.1 s
    assert q.line().endswith("ETA 0:00:00")
    capsys.readouterr()


def test_progress_final_step_always_prints(capsys: pytest.CaptureFixture[str]) -> None:
    clock = FakeClock()
    with Progress(200, interactive=False, clock=clock) as p:
        p.update(100, {})
        clock.t = 1.0
        p.update(200, {})  # reached total: printed at once despite the interval
        assert len(capsys.readouterr().out.splitlines()) == 2
    assert capsys.readouterr().out == ""  # nothing pending at close


def test_progress_close_without_pending_prints_nothing(capsys: pytest.CaptureFixture[str]) -> None:
    with Progress(100, interactive=False, clock=FakeClock()):
        pass
    assert capsys.readouterr().out == ""


def test_compile_done_message(capsys: pytest.CaptureFixture[str]) -> None:
    p = Progress(100, interactive=False, clock=FakeClock())
    p.compile_done(12.34)
    assert capsys.readouterr().out == "compiled train_chunk in 12.3 s\n"
    # compile_s in info reports once, automatically, if compile_done was not called.
    q = Progress(100, interactive=False, clock=FakeClock())
    q.update(10, {"compile_s": 3.0})
    q.update(20, {"compile_s": 3.0})
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "compiled train_chunk in 3.0 s"
    assert sum("compiled" in line for line in out) == 1


def test_progress_disabled_prints_nothing(capsys: pytest.CaptureFixture[str]) -> None:
    with Progress(100, enabled=False, interactive=False) as p:
        p.compile_done(1.0)
        p.log_line("hello")
        p.update(100, {"eval_return": 1.0})
    assert capsys.readouterr().out == ""


def test_progress_interactive_rich_bar() -> None:
    from rich.console import Console

    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=160)
    with Progress(1000, interactive=True, console=console, clock=FakeClock()) as p:
        p.log_line("starting")
        p.compile_done(2.5)
        p.update(500, {"env_steps_per_s": 1234.0, "eval_return": 7.0})
    text = buf.getvalue()
    assert "starting" in text
    assert "compiled train_chunk in 2.5 s" in text
    assert "1,234 env-steps/s" in text and "eval 7.0" in text
