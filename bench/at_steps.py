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
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from fpdrl_mjx import sweep
from fpdrl_mjx.metrics import read_metrics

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
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bench.at_steps", description=__doc__.splitlines()[0]
    )
    p.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR")
    p.add_argument("--every", type=int, default=2_097_152, help="a mark every N env steps")
    p.add_argument("--steps", type=int, nargs="+", default=None, help="these marks instead")
    p.add_argument("--keys", nargs="+", default=list(KEYS), help="the metrics.jsonl keys shown")
    a = p.parse_args(argv)
    if a.every <= 0 or any(s <= 0 for s in a.steps or []):
        p.error("--every and --steps take positive env-step counts")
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
        for name, recs in found.items():  # two calls' run dirs may share a name
            runs[f"{d.parent.name}/{name}" if name in runs else name] = recs
    last = max((r.get("env_steps", 0) for recs in runs.values() for r in recs), default=0)
    marks = a.steps or list(range(a.every, last + 1, a.every))
    if not marks:
        print(f"no run reached {a.every} env steps", file=sys.stderr)
        return 1
    print(table(runs, marks, a.keys))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
