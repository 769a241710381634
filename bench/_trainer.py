"""Run `run.py` in a subprocess and read back its metrics: shared by the bench scripts that train.

The scripts call the trainer as a user does (a fresh process, its own compile), so their
timings include nothing a user would not pay for and nothing left over from another variant.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# Every bench run trains only: no checkpoints (they would time disk, not training).
NO_CHECKPOINTS = ("--checkpoint-every", "0", "--no-checkpoint-buffer")


@dataclass
class Trained:
    """One `run.py` process: its exit status, last error line, wall-clock and metrics records."""

    cmd: list[str]
    rc: int
    wall_s: float
    error: str | None = None
    records: list[dict] = field(default_factory=list)


def train(
    env: str, run_dir: Path, *flags: str, timeout: float | None = None, share: int = 1
) -> Trained:
    """`python run.py --env ENV --run-dir RUN_DIR FLAGS...` (no checkpoints), timed start to exit.

    A run killed by `timeout` keeps whatever metrics it had written (rc -1, error "timed out").
    `share` > 1: the run shares its accelerator with that many processes, so it takes only its
    part of the accelerator's memory (JAX would otherwise claim 75% of it in each).
    """
    cmd = [sys.executable, str(ROOT / "run.py"), "--env", env, "--run-dir", str(run_dir),
           *NO_CHECKPOINTS, *flags]  # fmt: skip
    env_vars = dict(os.environ)
    if share > 1:
        env_vars.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / share:.3f}")
    t = time.perf_counter()
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env_vars)
        rc, err = r.returncode, r.stderr.strip()
        error = (err.splitlines()[-1] if err else f"exit {rc}") if rc else None
    except subprocess.TimeoutExpired as e:  # keep the run's last words (its progress line)
        tail = e.stderr.decode(errors="replace") if isinstance(e.stderr, bytes) else e.stderr
        last = [x for x in (tail or "").replace("\r", "\n").splitlines() if x.strip()]
        rc, error = -1, "timed out" + (f"; last stderr line: {last[-1].strip()}" if last else "")
    wall = time.perf_counter() - t
    return Trained(cmd, rc, wall, error, read_metrics(run_dir))


def train_all(
    jobs: list[tuple[str, Path, list[str]]],
    *,
    parallel: int = 1,
    timeout: float | None = None,
    done=None,
) -> list[Trained]:
    """`train(env, run_dir, *flags)` for each job, at most `parallel` processes at once on the
    one accelerator; results in the jobs' order, `done(i, trained)` called as each one ends.

    Several runs at once trade each run's speed for the total: one compiles (on the host) while
    another trains, and the small kernels of 2048-env programs leave the GPU idle between them.
    Their env-steps/s then measure a shared card, not a run alone: use parallel=1 for timings.
    """
    if parallel < 1:
        raise ValueError(f"parallel must be >= 1, got {parallel}")
    share = min(parallel, len(jobs))
    lock = threading.Lock()  # `done` runs one at a time (it may write a shared file)

    def one(i: int) -> Trained:
        env, run_dir, flags = jobs[i]
        t = train(env, run_dir, *flags, timeout=timeout, share=share)
        if done is not None:
            with lock:
                done(i, t)
        return t

    with ThreadPoolExecutor(max_workers=max(share, 1)) as pool:
        return list(pool.map(one, range(len(jobs))))


def refuse_taken(parser, *run_dirs: Path) -> None:
    """Exit with a usage error if any run dir exists: run.py would refuse each one only after
    its compile, so a stale --out-dir is caught here, before anything runs."""
    taken = [str(d) for d in run_dirs if d.exists()]
    if taken:
        parser.error(f"{', '.join(taken)} already hold runs: pick a new --out-dir")


def read_metrics(run_dir: Path) -> list[dict]:
    """The records of RUN_DIR/metrics.jsonl ([] if the run wrote none)."""
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def steady_env_steps_per_s(records: list[dict]) -> float | None:
    """Whole-loop env-steps/s: the median over chunks after the first (which holds the compile)."""
    first = min((r["env_steps"] for r in records), default=None)
    sps = [r["env_steps_per_s"] for r in records if r["env_steps"] != first]
    sps = sps or [r["env_steps_per_s"] for r in records]
    return statistics.median(sps) if sps else None
