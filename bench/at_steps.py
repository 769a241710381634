"""Runs side by side at equal env steps (so at equal updates, where the updates per vectorised
step are the same): a Markdown table of chosen metrics, one row per env-step mark, one column
per run (per member of a --sweep / --num-seeds run).

    python -m bench.at_steps RUN_DIR [RUN_DIR ...] [--every 2097152] [--steps N ...]
        [--keys train_return eval_return alpha]

A RUN_DIR may also be a results file of bench/results (`{"runs": {name: {"records": [...]}}}`):
each of its runs is a column, so a new run sits beside a recorded one.

A cell holds the keys' values, " / " between them, from the run's last record at or before the
mark (a record per chunk: `--log-every`); "-" where the run has no record that early, or did
not reach the mark, and for a key the record lacks. `python -m fpdrl_mjx.report --at-minutes`
is the equal-wall-clock view.

    python -m bench.at_steps RUN_DIR ... --windows 2M:6M 6M:11M [--group LABEL=PATTERNS ...]
        [--base LABEL]

With `--windows`, a row per run instead: the mean of each key over the run's records with
LO <= env_steps < HI that carry it ("-" where the run stopped before HI); then a row per group
(the runs whose names match PATTERNS, comma-separated globs): the mean ± sample standard
deviation of its runs' window means. `--base` names the group every other row is also given as
a ratio to.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import sys
from pathlib import Path
from typing import Any

from fpdrl_mjx import sweep
from fpdrl_mjx.metrics import read_metrics
from fpdrl_mjx.report import mean_std

KEYS = ("train_return", "eval_return", "alpha")


def members(run_dir: Path) -> dict[str, list[dict[str, Any]]]:
    """A run dir's records by member: its name alone, or `name[label seed=S]` for the members
    of a run that trained several (their records carry "seed")."""
    return by_member(run_dir.name, read_metrics(run_dir))


def recorded(path: Path) -> dict[str, list[dict[str, Any]]]:
    """A bench/results file's runs by member, as `members` splits a run dir's."""
    out: dict[str, list[dict[str, Any]]] = {}
    for name, run in json.loads(path.read_text())["runs"].items():
        out.update(by_member(name, run["records"]))
    return out


def by_member(name: str, records: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """One run's records by member (`name`, or `name[label seed=S]` per member of several)."""
    out: dict[str, list[dict[str, Any]]] = {}
    for rec in records:
        variant, seed = sweep.record_member(rec)
        member = name if seed is None else sweep.member_name(name, variant, seed)
        out.setdefault(member, []).append(rec)
    return out


def at(records: list[dict[str, Any]], step: int) -> dict[str, Any] | None:
    """The last record at or before `step`, if the run reached `step`; else None."""
    steps = [r.get("env_steps", -1) for r in records]
    if not steps or max(steps) < step:
        return None
    before = [r for r in records if r.get("env_steps", math.inf) <= step]
    return max(before, key=lambda r: r["env_steps"]) if before else None


def fmt(value: Any) -> str:
    if not _number(value):
        return "-"
    size = abs(value)
    return f"{value:,.0f}" if size >= 100 else f"{value:.1f}" if size >= 1 else f"{value:.3f}"


def table(runs: dict[str, list[dict[str, Any]]], marks: list[int], keys: list[str]) -> str:
    lines = [
        f"| env steps ({' / '.join(keys)}) | " + " | ".join(runs) + " |",
        "| --- |" + " --- |" * len(runs),
    ]
    for step in marks:
        cells = []
        for recs in runs.values():
            rec = at(recs, step)
            cells.append("-" if rec is None else " / ".join(fmt(rec.get(k)) for k in keys))
        lines.append(f"| {step / 1e6:.2f}M | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def window_mean(records: list[dict[str, Any]], lo: float, hi: float, key: str) -> float | None:
    """The mean of `key` over the records with lo <= env_steps < hi, if the run reached hi."""
    if max((r.get("env_steps", -1) for r in records), default=-1) < hi:
        return None
    vals = [r[key] for r in records if lo <= r.get("env_steps", -1) < hi and _number(r.get(key))]
    return sum(vals) / len(vals) if vals else None


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def window_table(
    runs: dict[str, list[dict[str, Any]]],
    windows: list[tuple[float, float]],
    keys: list[str],
    groups: dict[str, str],
    base: str | None,
) -> str:
    cols = [(lo, hi, k) for lo, hi in windows for k in keys]
    means = {n: [window_mean(recs, lo, hi, k) for lo, hi, k in cols] for n, recs in runs.items()}
    rows: dict[str, list[tuple[float, float, int, int] | None]] = {}
    ref: list[tuple[float, float, int, int] | None] | None = None
    for name, vals in means.items():
        rows[name] = [None if v is None else (v, 0.0, 1, 1) for v in vals]
    for label, text in groups.items():
        members = [vals for name, vals in means.items() if matches(name, text)]
        cells: list[tuple[float, float, int, int] | None] = []
        for i in range(len(cols)):
            got = [m[i] for m in members if m[i] is not None]
            if got:
                mean, sd = mean_std(got)
                cells.append((mean, sd or 0.0, len(got), len(members)))
            else:
                cells.append(None)
        rows[f"{label} ({len(members)} run{'' if len(members) == 1 else 's'})"] = cells
        ref = cells if label == base else ref
    head = [f"{k}, {lo / 1e6:g}-{hi / 1e6:g}M" for lo, hi, k in cols]
    lines = ["| run | " + " | ".join(head) + " |", "| --- |" + " ---: |" * len(cols)]
    for label, cells in rows.items():
        out = []
        for i, cell in enumerate(cells):
            if cell is None:
                out.append("-")
                continue
            mean, sd, n, of = cell
            text = (
                fmt(mean)
                if of == 1
                else f"{fmt(mean)} ± {fmt(sd)}" + (f" (n={n})" if n < of else "")
            )
            if ref is not None and ref[i] is not None and cells is not ref and ref[i][0] != 0:
                text += f" ({mean / ref[i][0]:.2f}x)"
            out.append(text)
        lines.append(f"| {label} | " + " | ".join(out) + " |")
    return "\n".join(lines)


def matches(name: str, patterns: str) -> bool:
    """Whether `name` matches one of the comma-separated glob patterns."""
    return any(fnmatch.fnmatchcase(name, pat) for pat in patterns.split(","))


def parse_window(text: str) -> tuple[float, float]:
    """`2M:6M` or `2e6:6e6` as env steps (lo, hi)."""

    def steps(part: str) -> float:
        part = part.strip()
        return float(part[:-1]) * 1e6 if part[-1:] in "mM" and part[:-1] else float(part)

    lo, sep, hi = text.partition(":")
    try:
        window = steps(lo), steps(hi)
    except ValueError:
        window = (0.0, -1.0)
    if not sep or not 0 <= window[0] < window[1] < math.inf:
        raise argparse.ArgumentTypeError(
            f"{text!r}: a window is LO:HI env steps, 0 <= LO < HI (e.g. 2M:6M)"
        )
    return window


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bench.at_steps", description=__doc__.splitlines()[0]
    )
    p.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR")
    p.add_argument("--every", type=int, default=2_097_152, help="a mark every N env steps")
    p.add_argument("--steps", type=int, nargs="+", default=None, help="these marks instead")
    p.add_argument("--keys", nargs="+", default=list(KEYS), help="the metrics.jsonl keys shown")
    p.add_argument(
        "--windows",
        type=parse_window,
        nargs="+",
        default=None,
        metavar="LO:HI",
        help="a row per run: each key's mean over LO <= env steps < HI (e.g. 2M:6M)",
    )
    p.add_argument(
        "--group",
        action="append",
        default=[],
        metavar="LABEL=PATTERNS",
        help="with --windows: a row for the runs whose names match PATTERNS "
        "(comma-separated globs)",
    )
    p.add_argument(
        "--base",
        default=None,
        metavar="LABEL",
        help="with --windows: the group the other rows are given as ratios to",
    )
    a = p.parse_args(argv)
    if a.every <= 0 or any(s <= 0 for s in a.steps or []):
        p.error("--every and --steps take positive env-step counts")
    groups = dict(g.partition("=")[::2] for g in a.group)
    if any(not g.partition("=")[0] or not g.partition("=")[2] for g in a.group):
        p.error("--group takes LABEL=PATTERNS")
    if (groups or a.base) and not a.windows:
        p.error("--group and --base go with --windows")
    if a.base is not None and a.base not in groups:
        p.error(f"--base {a.base}: no --group of that label")
    runs: dict[str, list[dict[str, Any]]] = {}
    for d in a.run_dirs:
        if d.is_file() and d.suffix == ".json":
            try:
                found = recorded(d)
            except (ValueError, KeyError, TypeError, AttributeError) as e:
                p.error(f"{d}: not a results file with runs and their records ({e})")
        elif (d / "metrics.jsonl").is_file():
            found = members(d)
        else:
            p.error(f"{d}: no metrics.jsonl")
        for name, recs in found.items():  # two calls' run dirs, or two files, may share a name
            if name in runs:
                name = f"{d.stem if d.is_file() else d.parent.name}/{name}"
            while name in runs:
                name += "'"
            runs[name] = recs
    for label, patterns in groups.items():
        if not any(matches(name, patterns) for name in runs):
            p.error(f"--group {label}={patterns}: no run's name matches (runs: {', '.join(runs)})")
    if a.windows:
        print(window_table(runs, a.windows, a.keys, groups, a.base))
        return 0
    last = max((r.get("env_steps", 0) for recs in runs.values() for r in recs), default=0)
    marks = a.steps or list(range(a.every, last + 1, a.every))
    if not marks:
        print(f"no run reached {a.every} env steps", file=sys.stderr)
        return 1
    print(table(runs, marks, a.keys))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
