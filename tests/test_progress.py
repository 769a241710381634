"""fpdrl_mjx.progress: the console progress line and bar, throttling and the ETA."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import pytest

from fpdrl_mjx.progress import Progress, format_eta, format_line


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


def test_note_takes_a_late_eval_without_printing_or_moving_the_steps(
    capsys: pytest.CaptureFixture[str],
) -> None:
    clock = FakeClock()
    p = Progress(1000, interactive=False, print_every_s=0.0, clock=clock)
    p.update(300, {"train_return": 5.0})
    capsys.readouterr()
    p.note({"eval_return": 42.0})  # the eval of an earlier chunk, run once its program was ready
    assert capsys.readouterr().out == ""
    clock.t = 1.0
    p.update(400, {"train_return": 6.0})
    out = capsys.readouterr().out
    assert "step 400/1000" in out and "eval 42.0" in out and "train 6.0" in out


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


def test_eval_summary_names_the_best_eval_its_step_and_when_it_was_in() -> None:
    from fpdrl_mjx.records import eval_summary

    assert eval_summary([{"env_steps": 8, "train_return": 1.0}]) is None  # no eval yet
    recs = [
        {"env_steps": 8, "wall_time_s": 30.0, "eval_return": 10.0},
        {"env_steps": 16, "wall_time_s": 60.0, "train_return": 2.0},  # no eval at this chunk
        # a beside eval: its result was in two minutes after its policy
        {"env_steps": 24, "wall_time_s": 90.0, "eval_return": 50.0, "eval_wall_time_s": 210.0},
        {"env_steps": 32, "wall_time_s": 240.0, "eval_return": 20.0},
    ]
    assert eval_summary(recs) == (
        "best eval 50.0 at env step 24 (in by 3.5 min); last 20.0 at env step 32"
    )
    # Several members: each eval is their mean; the later member's result sets when it was in.
    two = [
        {"env_steps": 8, "seed": 0, "wall_time_s": 30.0, "eval_return": 1_000.0},
        {"env_steps": 8, "seed": 1, "wall_time_s": 30.0, "eval_return": 3_000.0,
         "eval_wall_time_s": 66.0},
        {"env_steps": 16, "seed": 0, "wall_time_s": 60.0, "eval_return": 500.0},
        {"env_steps": 16, "seed": 1, "wall_time_s": 60.0, "eval_return": 700.0},
    ]  # fmt: skip
    assert eval_summary(two) == (
        "best eval 2,000.0 at env step 8 (in by 1.1 min); last 600.0 at env step 16 "
        "(each the mean of 2 members)"
    )
