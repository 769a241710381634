"""Console progress of a training run: a rich bar on a terminal, throttled plain lines otherwise.

Host-side Python numbers only (no jax), like `fpdrl_mjx.metrics`.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rich.console import Console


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
    variants: int | None = None,
    eval_best: tuple[str, float] | None = None,
    eval_worst: tuple[str, float] | None = None,
) -> str:
    """One plain progress line, e.g.

    ``step 40960/1000000 (4.1%) | 21,345 env-steps/s | 5,336 upd/s | eval 512.3 | train 480.1
    | alpha 0.12 | ETA 0:12:31``; missing values print as "-". A sweep adds its size and its
    best and worst variant by latest eval: ``4 variants | ... | eval 300.2 (best 512.3 tau=0.05,
    worst 101.0 tau=0.005)``; eval is then the mean over all members.
    """
    evals = f"eval {_fmt(eval_return, '.1f')}"
    if eval_best is not None and eval_worst is not None:
        evals += (
            f" (best {eval_best[1]:.1f} {eval_best[0]}, worst {eval_worst[1]:.1f} {eval_worst[0]})"
        )
    pct = f"{100.0 * env_steps / total_steps:.1f}%" if total_steps > 0 else "-"
    return " | ".join(
        [
            *([f"{variants} variants"] if variants is not None else []),
            f"step {env_steps}/{total_steps} ({pct})",
            f"{_fmt(env_steps_per_s, ',.0f')} env-steps/s",
            f"{_fmt(updates_per_s, ',.0f')} upd/s",
            evals,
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
_SWEEP_KEYS = ("variants", "eval_best", "eval_worst")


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
        self._sweep: dict[str, Any] = {}  # variants, eval_best, eval_worst of a sweep
        self._rate_ref: tuple[float, int] | None = None
        self._last_print_t: float | None = None
        self._pending = False  # an update that has not been printed yet (non-interactive)
        self._compiled = False
        self._closed = False
        self._bar: Any = None
        self._task: Any = None
        if self.enabled and self.interactive:
            self._start_bar(start_steps)

    def note(self, info: Mapping[str, Any]) -> None:
        """Take the values in `info` (an eval that ran after its chunk was shown) without
        moving the step count or printing; the next update shows them."""
        for k in _INFO_KEYS:
            v = info.get(k)
            if v is not None:
                self._latest[k] = float(v)
        for k in _SWEEP_KEYS:
            if info.get(k) is not None:
                self._sweep[k] = info[k]

    def update(self, env_steps: int, info: Mapping[str, Any] | None = None) -> None:
        """Record progress after a chunk; prints/refreshes as the mode allows."""
        if not self.enabled or self._closed:
            return
        now = self._clock()
        info = info or {}
        self._steps = int(env_steps)
        self.note(info)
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

    def __exit__(self, *exc_info: object) -> None:
        self.close()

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
            **self._sweep,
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
