"""Learning-curve plots (eval return vs env steps and vs wall-clock) from one or more run dirs.

Usage: ``python -m fpdrl_mjx.plot RUN_DIR [RUN_DIR ...] -o curves.png [--label-by KEY]``

Runs are grouped by a label taken from each run's config.json (runs of one label that differ
in a setting, not just their seed, are groups of their own); groups with several runs
(seeds) are drawn as the mean with a shaded min..max band. A metrics.jsonl whose records carry
a "seed" key (a multi-seed run in one process) counts as one run per seed.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# Figure + FigureCanvasAgg directly (not pyplot): renders with Agg without touching pyplot's
# global backend, so it works headless and inside a process that has another backend set.
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from fpdrl_mjx import rundir, sweep
from fpdrl_mjx.metrics import METRICS_JSONL, eval_wall_time, read_metrics
from fpdrl_mjx.names import ablated_settings, distinguishing_settings

# Above this many distinct x values a group is resampled onto a uniform grid of this size.
_MAX_GRID = 1000


class PlotError(Exception):
    """A user-facing problem with the inputs (reported as one line by the CLI)."""


@dataclass
class Curve:
    """Eval returns of one run (one seed), sorted by env steps."""

    label: str
    name: str
    env_steps: np.ndarray
    wall_min: np.ndarray  # NaN where a record had no wall_time_s
    eval_return: np.ndarray


def _num(value: Any) -> float:
    return float(value) if isinstance(value, (int, float)) else math.nan


def read_config(run_dir: Path) -> dict[str, Any]:
    """The run's flat config.json, or {} when there is none."""
    try:
        return rundir.read_config(run_dir, missing_ok=True)
    except rundir.RunDirError as e:
        raise PlotError(str(e)) from None


def run_label(config: dict[str, Any], dir_name: str, label_key: str | None = None) -> str:
    """Group label: ``config[label_key]``, else "ENV ACTOR+CRITIC", else the dir name."""
    if label_key is not None:
        if label_key in config:
            return str(config[label_key])
        print(f"warning: {dir_name}: config has no key {label_key!r}", file=sys.stderr)
        return dir_name
    parts = []
    if config.get("env") is not None:
        parts.append(str(config["env"]))
    if config.get("actor") is not None and config.get("critic") is not None:
        # Ablated settings that differ from the defaults keep ablation runs apart.
        parts.append(" ".join([f"{config['actor']}+{config['critic']}", *ablated_settings(config)]))
    return " ".join(parts) or dir_name


def _monotonic_wall(wall: np.ndarray) -> np.ndarray:
    """Make wall-clock non-decreasing: a resumed run whose clock restarted continues on."""
    out = wall.copy()
    offset = 0.0
    prev: float | None = None
    for i, w in enumerate(wall):
        if math.isnan(w):
            continue
        if prev is not None and w + offset < prev:
            offset = prev - w
        out[i] = w + offset
        prev = out[i]
    return out


def _run_dir(run_dir: Path) -> Path:
    run_dir = Path(run_dir)
    return run_dir.parent if run_dir.is_file() and run_dir.name == METRICS_JSONL else run_dir


def load_run(run_dir: Path, label_key: str | None = None, label: str | None = None) -> list[Curve]:
    """Curves of one run dir: one per member (variant x seed) in its metrics.jsonl (usually
    one); a --sweep run's variants are groups of their own ('LABEL gamma=0.97'). `label`: the
    group's label (else `run_label`'s)."""
    run_dir = _run_dir(run_dir)
    metrics = run_dir / METRICS_JSONL
    if not metrics.is_file():
        raise PlotError(f"{run_dir}: no {METRICS_JSONL}")
    if label is None:
        label = run_label(read_config(run_dir), run_dir.name, label_key)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a torn last line is expected after a kill
        records = read_metrics(metrics)
    by_member: dict[tuple[str, Any], dict[float, dict[str, Any]]] = {}
    for rec in records:
        ret, steps = _num(rec.get("eval_return")), _num(rec.get("env_steps"))
        if math.isnan(ret) or math.isnan(steps):
            continue
        # Keyed by env_steps so a record logged again after a resume replaces the older one.
        by_member.setdefault(sweep.record_member(rec), {})[steps] = rec

    curves = []
    for (variant, seed), recs in by_member.items():
        name = run_dir.name if seed is None else sweep.member_name(run_dir.name, variant, seed)
        keys = sorted(recs)
        steps = np.array(keys, dtype=float)
        rows = [recs[k] for k in keys]
        wall_s = np.array([_num(eval_wall_time(r)) for r in rows], dtype=float)
        curves.append(
            Curve(
                label=f"{label} {variant}" if variant else label,
                name=name,
                env_steps=steps,
                wall_min=_monotonic_wall(wall_s) / 60.0,
                eval_return=np.array([float(r["eval_return"]) for r in rows], dtype=float),
            )
        )
    if not curves:
        print(f"warning: {run_dir}: no records with eval_return", file=sys.stderr)
    return curves


def load_curves(run_dirs: Sequence[Path], label_key: str | None = None) -> dict[str, list[Curve]]:
    """Curves of all run dirs grouped by label, in order of first appearance. Without
    `label_key`, runs of one label that differ in a setting (not their seed or how they were
    run) are groups of their own, the label followed by those settings."""
    dirs = [_run_dir(d) for d in run_dirs]
    labels: list[str | None] = [None] * len(dirs)
    if label_key is None:
        configs = [read_config(d) for d in dirs]
        bases = [run_label(c, d.name) for c, d in zip(configs, dirs, strict=True)]
        extras = distinguishing_settings(configs, bases)
        labels = [" ".join([b, *e]) for b, e in zip(bases, extras, strict=True)]
    groups: dict[str, list[Curve]] = {}
    for run_dir, label in zip(dirs, labels, strict=True):
        for curve in load_run(run_dir, label_key, label):
            groups.setdefault(curve.label, []).append(curve)
    return groups


def aggregate(
    xs: Sequence[np.ndarray], ys: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean, min and max of several curves on a common x grid.

    The grid is the union of the runs' x values (exact when seeds share eval steps), resampled
    uniformly if large. Each run counts only inside its own x range, so a shorter (crashed or
    still running) seed does not pull the tail of the mean towards its last value.
    """
    pairs = []
    for x, y in zip(xs, ys, strict=True):
        ok = np.isfinite(x) & np.isfinite(y)
        if ok.any():
            order = np.argsort(x[ok], kind="stable")
            pairs.append((x[ok][order], y[ok][order]))
    if not pairs:
        empty = np.empty(0)
        return empty, empty, empty, empty
    grid = np.unique(np.concatenate([x for x, _ in pairs]))
    if grid.size > _MAX_GRID:
        grid = np.linspace(grid[0], grid[-1], _MAX_GRID)
    stack = np.stack([np.interp(grid, x, y, left=np.nan, right=np.nan) for x, y in pairs])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns between runs
        return grid, np.nanmean(stack, 0), np.nanmin(stack, 0), np.nanmax(stack, 0)


def plot_runs(
    run_dirs: list[Path],
    out: Path,
    *,
    label_key: str | None = None,
    dpi: int = 100,
    figsize: tuple[float, float] = (10, 4),
) -> Path:
    """Draw eval return vs env steps and vs wall-clock minutes for ``run_dirs`` into ``out``.

    The image is exactly ``figsize * dpi`` pixels. Raises PlotError for a run dir without a
    metrics.jsonl.
    """
    groups = load_curves([Path(d) for d in run_dirs], label_key)
    out = Path(out)

    fig = Figure(figsize=figsize, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    ax_steps, ax_wall = fig.subplots(1, 2)
    panels = [(ax_steps, "env_steps", "env steps"), (ax_wall, "wall_min", "wall-clock (min)")]

    for i, (label, curves) in enumerate(groups.items()):
        color = f"C{i % 10}"
        legend = label if len(curves) == 1 else f"{label} (n={len(curves)})"
        for ax, attr, _ in panels:
            xs = [getattr(c, attr) for c in curves]
            ys = [c.eval_return for c in curves]
            grid, mean, lo, hi = aggregate(xs, ys)
            if grid.size == 0:
                continue
            marker = "o" if grid.size == 1 else None
            ax.plot(grid, mean, color=color, label=legend, marker=marker, lw=1.5)
            if len(curves) > 1:
                ax.fill_between(grid, lo, hi, color=color, alpha=0.2, lw=0)

    for ax, _, xlabel in panels:
        ax.set_xlabel(xlabel)
        ax.set_ylabel("eval return")
        ax.grid(alpha=0.3)
    ax_steps.set_title("eval return vs env steps")
    ax_wall.set_title("eval return vs wall-clock")
    if groups:
        ax_steps.legend(fontsize="small", loc="best")
    else:
        for ax, _, _ in panels:
            ax.text(0.5, 0.5, "no eval data", ha="center", va="center", transform=ax.transAxes)

    out.parent.mkdir(parents=True, exist_ok=True)
    # No bbox_inches="tight": that would change the pixel size away from figsize * dpi.
    fig.savefig(out, dpi=dpi)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the process exit code (2 on bad inputs)."""
    parser = argparse.ArgumentParser(
        prog="python -m fpdrl_mjx.plot",
        description="Plot eval return vs env steps and wall-clock for one or more run dirs.",
    )
    parser.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR")
    parser.add_argument("-o", "--out", type=Path, default=Path("curves.png"))
    parser.add_argument(
        "--label-by",
        dest="label_key",
        default=None,
        metavar="CONFIG_KEY",
        help='group runs by this config.json key (default: "ENV ACTOR+CRITIC")',
    )
    parser.add_argument("--dpi", type=int, default=100)
    args = parser.parse_args(argv)
    try:
        out = plot_runs(args.run_dirs, args.out, label_key=args.label_key, dpi=args.dpi)
    except (PlotError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
