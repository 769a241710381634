"""Run-directory metrics logging (JSONL, CSV, TensorBoard) and console training progress.

Everything here works on host-side Python numbers: the trainer pulls values off the device
(``float(...)`` / ``jax.device_get``) before calling in, so this module never imports jax and
stays cheap to import from tools such as ``fpdrl_mjx.plot``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rich.console import Console

METRICS_JSONL = "metrics.jsonl"
METRICS_CSV = "metrics.csv"
TB_DIR = "tb"

# Keys that are coordinates of a record rather than curves: env_steps is the TensorBoard global
# step and seed selects the tag suffix, so logging them as scalars would only add clutter.
_TB_SKIP = frozenset({"env_steps", "seed"})


# --------------------------------------------------------------------------------------------
# Metrics files
# --------------------------------------------------------------------------------------------


def _clean_value(value: Any) -> float | int | str | bool | None:
    """One metric value -> a JSON-safe host scalar (NaN/inf become None, i.e. JSON null)."""
    # numpy scalars and 0-d arrays are not JSON-serialisable; .item() gives the Python scalar.
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"metric values must be numbers or strings, got {type(value).__name__}")


def _metrics_file(path: Path) -> Path:
    path = Path(path)
    return path / METRICS_JSONL if path.is_dir() else path


def _parse_jsonl(path: Path) -> tuple[list[dict[str, Any]], int]:
    """Records of a JSONL file and the number of lines that could not be parsed."""
    records: list[dict[str, Any]] = []
    bad = 0
    with open(path, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                bad += 1
                continue
            if isinstance(rec, dict):
                records.append(rec)
            else:
                bad += 1
    return records, bad


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """Read a metrics.jsonl back (``path`` is a run dir or the file itself).

    Non-finite floats were stored as null and come back as None. A line that does not parse
    (e.g. a half-written last line after a hard kill) is skipped with a warning.
    """
    file = _metrics_file(path)
    records, bad = _parse_jsonl(file)
    if bad:
        warnings.warn(f"{file}: skipped {bad} unparsable line(s)", stacklevel=2)
    return records


def _union_keys(records: Iterable[Mapping[str, Any]]) -> list[str]:
    """Keys in order of first appearance, so CSV columns stay in the order the trainer logs."""
    seen: dict[str, None] = {}
    for rec in records:
        for k in rec:
            seen.setdefault(k, None)
    return list(seen)


def _atomic_write_text(path: Path, text: str) -> None:
    # Write-then-rename so a crash during a rewrite never leaves a half-empty file behind.
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(text)
    os.replace(tmp, path)


class MetricsWriter:
    """Append-only metrics log for one run dir: metrics.jsonl, metrics.csv and TensorBoard.

    metrics.jsonl is the source of truth (one JSON object per line, flushed on every write);
    metrics.csv mirrors it for spreadsheets and is rebuilt from the JSONL when a new key shows
    up; TensorBoard event files go to ``run_dir/tb`` with ``record["env_steps"]`` as the step.

    With ``resume=True`` the existing files are continued. Passing ``resume_step`` (the env
    steps of the checkpoint being resumed) also drops records logged after that checkpoint,
    in the JSONL/CSV and, via tensorboardX's ``purge_step``, in TensorBoard, so the curves do
    not fold back on themselves. With ``resume=False`` existing files are truncated.
    """

    def __init__(
        self,
        run_dir: Path,
        *,
        tensorboard: bool = True,
        resume: bool = False,
        resume_step: int | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.jsonl_path = self.run_dir / METRICS_JSONL
        self.csv_path = self.run_dir / METRICS_CSV
        self._n_written = 0
        self._closed = False

        records = self._load_for_resume(resume_step) if resume else []
        self._jsonl = open(self.jsonl_path, "a" if resume else "w", encoding="utf-8")
        self._fields: list[str] = _union_keys(records)
        # Rebuild the CSV from the JSONL in both cases: fresh -> empty file; resume -> a CSV
        # that matches the JSONL even if the previous process died between the two writes.
        self._rewrite_csv(records)
        self._csv_file = open(self.csv_path, "a", encoding="utf-8", newline="")
        self._csv = self._dict_writer()

        self._tb: Any = None
        if tensorboard:
            # Imported lazily: tensorboardX pulls in protobuf, which plot/read-only users skip.
            from tensorboardX import SummaryWriter

            tb_dir = self.run_dir / TB_DIR
            if not resume:
                self._remove_event_files(tb_dir)
            purge = resume_step + 1 if (resume and resume_step is not None) else None
            self._tb = SummaryWriter(logdir=str(tb_dir), purge_step=purge)

    # -- public API --------------------------------------------------------------------------

    def write(self, record: Mapping[str, float | int]) -> None:
        """Append one record (a flat dict of scalars) to every sink and flush."""
        if self._closed:
            raise ValueError("MetricsWriter is closed")
        clean = {str(k): _clean_value(v) for k, v in record.items()}
        self._jsonl.write(json.dumps(clean, allow_nan=False) + "\n")
        self._jsonl.flush()
        self._n_written += 1

        new_keys = [k for k in clean if k not in self._fields]
        if new_keys:
            # A new column: the CSV header is fixed once written, so rebuild the file from the
            # JSONL (already holding this record). Metrics files are small; this is rare.
            self._fields.extend(new_keys)
            self._csv_file.close()
            self._rewrite_csv(read_metrics(self.jsonl_path))
            self._csv_file = open(self.csv_path, "a", encoding="utf-8", newline="")
            self._csv = self._dict_writer()
        else:
            self._csv.writerow(clean)
            self._csv_file.flush()

        if self._tb is not None:
            self._write_tb(clean)

    def close(self) -> None:
        """Flush and close all files; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._jsonl.close()
        self._csv_file.close()
        if self._tb is not None:
            self._tb.close()

    def __enter__(self) -> MetricsWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------------

    def _dict_writer(self) -> csv.DictWriter:
        # restval "" and csv's None -> "" give empty cells for absent or non-finite values.
        return csv.DictWriter(
            self._csv_file, fieldnames=self._fields, restval="", extrasaction="ignore"
        )

    def _rewrite_csv(self, records: list[dict[str, Any]]) -> None:
        tmp = self.csv_path.with_name(self.csv_path.name + ".tmp")
        with open(tmp, "w", encoding="utf-8", newline="") as f:
            if self._fields:
                w = csv.DictWriter(f, fieldnames=self._fields, restval="", extrasaction="ignore")
                w.writeheader()
                w.writerows(records)
        os.replace(tmp, self.csv_path)

    def _load_for_resume(self, resume_step: int | None) -> list[dict[str, Any]]:
        """Records to continue from; repairs a torn last line and drops post-checkpoint ones."""
        if not self.jsonl_path.is_file():
            return []
        records, bad = _parse_jsonl(self.jsonl_path)
        n_before = len(records)
        if resume_step is not None:
            records = [
                r
                for r in records
                if not isinstance(r.get("env_steps"), (int, float)) or r["env_steps"] <= resume_step
            ]
        if bad or len(records) != n_before:
            # Rewrite so that appending does not glue a new record onto a partial line.
            if bad:
                warnings.warn(
                    f"{self.jsonl_path}: dropped {bad} unparsable line(s) on resume", stacklevel=3
                )
            _atomic_write_text(
                self.jsonl_path, "".join(json.dumps(r, allow_nan=False) + "\n" for r in records)
            )
        else:
            # A file that lost only its trailing newline would still glue the next record on.
            with open(self.jsonl_path, "rb") as f:
                f.seek(0, os.SEEK_END)
                if f.tell() > 0:
                    f.seek(-1, os.SEEK_END)
                    needs_newline = f.read(1) != b"\n"
                else:
                    needs_newline = False
            if needs_newline:
                with open(self.jsonl_path, "a", encoding="utf-8") as f:
                    f.write("\n")
        return records

    @staticmethod
    def _remove_event_files(tb_dir: Path) -> None:
        # Truncating a run must also drop old event files, or TensorBoard overlays both runs.
        if tb_dir.is_dir():
            for p in tb_dir.glob("events.out.tfevents.*"):
                if p.is_file():
                    p.unlink()

    def _write_tb(self, clean: Mapping[str, Any]) -> None:
        step_val = clean.get("env_steps")
        step = int(step_val) if isinstance(step_val, (int, float)) else self._n_written
        seed = clean.get("seed")
        # Multi-seed runs log every seed into one file; a per-seed tag keeps their curves apart.
        suffix = f"/seed_{int(seed)}" if isinstance(seed, (int, float)) else ""
        for k, v in clean.items():
            if k in _TB_SKIP or isinstance(v, str) or v is None:
                continue
            self._tb.add_scalar(k + suffix, float(v), global_step=step)
        self._tb.flush()


# --------------------------------------------------------------------------------------------
# Console progress
# --------------------------------------------------------------------------------------------


def _fmt(value: float | None, spec: str) -> str:
    """Format a number, or "-" when it is missing."""
    if value is None:
        return "-"
    return format(value, spec)


def format_eta(seconds: float | None) -> str:
    """Seconds -> "H:MM:SS" (hours may exceed 24); "-" when unknown."""
    if seconds is None or not math.isfinite(seconds) or seconds < 0:
        return "-"
    total = int(round(seconds))
    h, rem = divmod(total, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}"


def format_line(
    env_steps: int,
    total_steps: int,
    *,
    env_steps_per_s: float | None = None,
    updates_per_s: float | None = None,
    eval_return: float | None = None,
    train_return: float | None = None,
    alpha: float | None = None,
    eta_s: float | None = None,
) -> str:
    """One plain progress line, e.g.

    ``step 40960/1000000 (4.1%) | 21,345 env-steps/s | 5,336 upd/s | eval 512.3 | train 480.1
    | alpha 0.12 | ETA 0:12:31``; missing values print as "-".
    """
    pct = f"{100.0 * env_steps / total_steps:.1f}%" if total_steps > 0 else "-"
    return " | ".join(
        [
            f"step {env_steps}/{total_steps} ({pct})",
            f"{_fmt(env_steps_per_s, ',.0f')} env-steps/s",
            f"{_fmt(updates_per_s, ',.0f')} upd/s",
            f"eval {_fmt(eval_return, '.1f')}",
            f"train {_fmt(train_return, '.1f')}",
            f"alpha {_fmt(alpha, '.3g')}",
            f"ETA {format_eta(eta_s)}",
        ]
    )


def _stdout_is_tty() -> bool:
    isatty = getattr(sys.stdout, "isatty", None)
    try:
        return bool(isatty()) if isatty is not None else False
    except ValueError:  # closed stream
        return False


def _rich_print(console: Console, msg: str) -> None:
    # Plain text: no markup/highlighting (metric names with [brackets] must print verbatim) and
    # soft_wrap so a narrow (or non-terminal, 80-column) console never breaks a log line.
    console.print(msg, markup=False, highlight=False, emoji=False, soft_wrap=True)


_default_console: Console | None = None


def log_line(msg: str, *, console: Console | None = None) -> None:
    """Print a plain start-up/status message: via rich on a terminal, plain print otherwise."""
    global _default_console
    if console is None and _stdout_is_tty():
        if _default_console is None:
            from rich.console import Console

            _default_console = Console()
        console = _default_console
    if console is not None:
        _rich_print(console, msg)
    else:
        print(msg, flush=True)


# Info keys that Progress displays; anything else in `info` is ignored.
_INFO_KEYS = ("env_steps_per_s", "updates_per_s", "eval_return", "train_return", "alpha")


class Progress:
    """Training progress on the console: a rich bar on a terminal, throttled lines otherwise.

    ``update(env_steps, info)`` is cheap and may be called after every chunk. Values missing
    from ``info`` keep their last seen value (eval returns arrive only every few chunks).
    The ETA uses the average env-step rate measured since the first update (so it includes
    eval pauses and excludes the first chunk's compile), falling back to the reported
    ``env_steps_per_s`` until two updates have been seen. With ``time_limit_s`` (a run under
    ``--max-minutes``) the ETA is the sooner of the step count's and the time limit's end.
    """

    def __init__(
        self,
        total_steps: int,
        *,
        start_steps: int = 0,
        enabled: bool = True,
        interactive: bool | None = None,
        print_every_s: float = 10.0,
        console: Console | None = None,
        clock: Callable[[], float] = time.monotonic,
        time_limit_s: float | None = None,
    ) -> None:
        self.total_steps = int(total_steps)
        self._deadline = None if time_limit_s is None else clock() + float(time_limit_s)
        self.enabled = enabled
        self.interactive = _stdout_is_tty() if interactive is None else interactive
        self.print_every_s = float(print_every_s)
        self._clock = clock
        self._console = console
        self._steps = int(start_steps)
        self._latest: dict[str, float] = {}
        self._rate_ref: tuple[float, int] | None = None
        self._last_print_t: float | None = None
        self._pending = False  # an update that has not been printed yet (non-interactive)
        self._compiled = False
        self._closed = False
        self._bar: Any = None
        self._task: Any = None
        if self.enabled and self.interactive:
            self._start_bar(start_steps)

    # -- public API --------------------------------------------------------------------------

    def update(self, env_steps: int, info: Mapping[str, Any] | None = None) -> None:
        """Record progress after a chunk; prints/refreshes as the mode allows."""
        if not self.enabled or self._closed:
            return
        now = self._clock()
        info = info or {}
        self._steps = int(env_steps)
        for k in _INFO_KEYS:
            v = info.get(k)
            if v is not None:
                self._latest[k] = float(v)
        compile_s = info.get("compile_s")
        if compile_s is not None and not self._compiled:
            self.compile_done(float(compile_s))
        if self._rate_ref is None:
            self._rate_ref = (now, self._steps)

        if self._bar is not None:
            self._bar.update(self._task, completed=self._steps, **self._bar_fields(now))
            return
        due = (
            self._last_print_t is None
            or now - self._last_print_t >= self.print_every_s
            or self._steps >= self.total_steps
        )
        if due:
            self._print_status(now)
        else:
            self._pending = True

    def compile_done(self, seconds: float, what: str = "train_chunk") -> None:
        """Report the first chunk's compile time, so it is not read as slow training."""
        self._compiled = True
        self.log_line(f"compiled {what} in {seconds:.1f} s")

    def log_line(self, msg: str) -> None:
        """Print a plain message; on a terminal it goes above the live bar."""
        if not self.enabled:
            return
        if self._bar is not None:
            _rich_print(self._bar.console, msg)
        elif self._console is not None:
            _rich_print(self._console, msg)
        else:
            print(msg, flush=True)

    def line(self) -> str:
        """The current status as a plain line (what non-interactive mode prints)."""
        return self._format(self._clock())

    def close(self) -> None:
        """Print the final status (non-interactive) or leave the finished bar (terminal)."""
        if self._closed:
            return
        if self.enabled:
            if self._bar is not None:
                now = self._clock()
                self._bar.update(self._task, completed=self._steps, **self._bar_fields(now))
                self._bar.stop()
            elif self._pending:
                self._print_status(self._clock())
        self._closed = True

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------------

    def _eta_s(self, now: float) -> float | None:
        remaining = self.total_steps - self._steps
        if remaining <= 0:
            return 0.0
        rate = None
        if self._rate_ref is not None:
            t0, s0 = self._rate_ref
            if now > t0 and self._steps > s0:
                rate = (self._steps - s0) / (now - t0)
        if rate is None:
            rate = self._latest.get("env_steps_per_s")
        by_time = None if self._deadline is None else max(self._deadline - now, 0.0)
        if rate is None or not math.isfinite(rate) or rate <= 0:
            return by_time
        by_steps = remaining / rate
        return by_steps if by_time is None else min(by_steps, by_time)

    def _format(self, now: float) -> str:
        g = self._latest.get
        return format_line(
            self._steps,
            self.total_steps,
            env_steps_per_s=g("env_steps_per_s"),
            updates_per_s=g("updates_per_s"),
            eval_return=g("eval_return"),
            train_return=g("train_return"),
            alpha=g("alpha"),
            eta_s=self._eta_s(now),
        )

    def _print_status(self, now: float) -> None:
        self.log_line(self._format(now))
        self._last_print_t = now
        self._pending = False

    def _bar_fields(self, now: float) -> dict[str, str]:
        g = self._latest.get
        return {
            "sps": _fmt(g("env_steps_per_s"), ",.0f"),
            "ups": _fmt(g("updates_per_s"), ",.0f"),
            "eval": _fmt(g("eval_return"), ".1f"),
            "eta": format_eta(self._eta_s(now)),
        }

    def _start_bar(self, start_steps: int) -> None:
        from rich.progress import BarColumn, TextColumn
        from rich.progress import Progress as RichProgress

        self._bar = RichProgress(
            TextColumn("[bold]train"),
            BarColumn(),
            TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
            TextColumn("{task.percentage:>5.1f}%"),
            TextColumn("{task.fields[sps]} env-steps/s"),
            TextColumn("{task.fields[ups]} upd/s"),
            TextColumn("eval {task.fields[eval]}"),
            TextColumn("ETA {task.fields[eta]}"),
            console=self._console,
            refresh_per_second=4,
        )
        self._task = self._bar.add_task(
            "train",
            total=max(self.total_steps, 1),
            completed=start_steps,
            sps="-",
            ups="-",
            eval="-",
            eta="-",
        )
        self._bar.start()
