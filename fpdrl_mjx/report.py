"""The paper's evaluation metric over run dirs, printed as a Markdown table like its Table 1.

Usage: ``python -m fpdrl_mjx.report RUN_DIR [RUN_DIR ...] [--decimals N] [--at-minutes M ...]``

The metric (fp-drl.tex, Evaluation Protocol, after DACER and DSAC-T): for each seed, the highest
``eval_return`` among the evaluations within the last 10% of training steps; the table gives
the mean and standard deviation of that number across seeds.

"The last 10%" is measured against the **largest env_steps logged** by that seed (any record,
eval or not), not against ``total_steps`` of config.json: an eval counts when its
``env_steps >= 0.9 * max(env_steps logged)``. A run that stopped early (``--max-minutes``, a
crash) is therefore scored on the end of what it trained, with a warning naming how far it got.

Each RUN_DIR holds ``config.json`` (env, actor, critic, seed, total_steps) and
``metrics.jsonl``. Runs are grouped by env (rows) and algorithm (columns): the baselines by
their ``algo`` (TD3, DSAC-T, SAC-Flow, DACER); the fpdrl/sac runs by their networks,
flow+quantile is "FP-DRL", gaussian+mean is "SAC", any other pair (an ablation) is written
"ACTOR+CRITIC". Runs of one algorithm whose configs differ in a setting of what is learnt (not
the seed, the step count, the intervals: ``RUN_CONTROL``) are variants, each a column of its
own named by those settings, e.g. "FP-DRL (policy_delay=2)"; only runs that differ in no such
setting are pooled as seeds. Columns come in the paper's Table 1 order. A metrics.jsonl
whose records carry a "seed" key (several seeds trained in one process) counts as one run per
seed. The std is the sample standard deviation (ddof=1); a cell of one seed shows the mean only.

``--at-minutes M [M ...]`` scores each seed instead at equal wall-clock, as the ant goal is set
(against Brax PPO at 5 and 9 minutes): the highest eval_return among the records whose
``wall_time_s`` (from the run's start, compile included) is at most 60 M; one table per M.

Exit status: 0 with a table; 2 on bad input (a missing run dir, config.json or metrics.jsonl,
invalid JSON), with one line on stderr; 1 when no run had an eval in its last 10% (with
``--at-minutes``: by any of the times; a time by which none had one says "No eval yet.").
Runs without such an eval are skipped with a one-line warning on stderr.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from fpdrl_mjx import sweep
from fpdrl_mjx.metrics import METRICS_JSONL, eval_wall_time, read_metrics
from fpdrl_mjx.names import ORDER, distinguishing_settings, named, variant_name
from fpdrl_mjx.rundir import CONFIG_JSON, RunDirError, read_config

LAST_FRACTION = 0.1  # the window: evals at env_steps >= (1 - LAST_FRACTION) * max env_steps
# env -> algorithm -> the per-seed metric values, in the order the runs were given
Results = dict[str, dict[str, list[float]]]


class ReportError(Exception):
    """Bad input (reported as one line, exit status 2)."""


class NoEvalError(ValueError):
    """A run has no finite eval_return within its last 10% of env steps."""


def _finite(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


def _number(record: Mapping[str, Any], key: str, missing: float) -> float:
    """record[key] as a finite float, or `missing` where it is absent or not finite."""
    value = _finite(record.get(key))
    return missing if value is None else value


def _evals(records: Iterable[Mapping[str, Any]], keep: Any) -> list[float]:
    """The finite eval_returns of the records `keep(record)` accepts."""
    return [ret for r in records if (ret := _finite(r.get("eval_return"))) is not None and keep(r)]


def paper_metric(records: Iterable[Mapping[str, Any]]) -> float:
    """The highest eval_return among records with env_steps >= 0.9 * the largest env_steps.

    The largest env_steps is taken over every record (with or without an eval). Records without
    a finite eval_return (training-only records, NaN stored as null) never count. Raises
    NoEvalError if no eval falls in the window (or nothing logged env_steps).
    """
    records = list(records)
    steps = [s for s in (_finite(r.get("env_steps")) for r in records) if s is not None]
    if not steps:
        raise NoEvalError("no record has env_steps")
    last = max(steps)
    start = (1.0 - LAST_FRACTION) * last
    window = _evals(records, lambda r: _number(r, "env_steps", -math.inf) >= start)
    if not window:
        raise NoEvalError(
            f"no eval_return within the last 10% of training (env_steps >= {start:g} "
            f"of {last:g} logged)"
        )
    return max(window)


def best_by_minutes(records: Iterable[Mapping[str, Any]], minutes: float) -> float:
    """The highest eval_return among evals whose result was in by 60 * minutes s of wall-clock
    (compile included; `metrics.eval_wall_time`). Raises NoEvalError if none was by then."""

    def by(record: Mapping[str, Any]) -> bool:
        t = _finite(eval_wall_time(record))
        return t is not None and t <= 60.0 * minutes

    window = _evals(records, by)
    if not window:
        raise NoEvalError(f"no eval_return by {minutes:g} minutes of wall-clock")
    return max(window)


def _warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr)


def _read_run(run_dir: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: no such run dir")
    config_path = run_dir / CONFIG_JSON
    if not config_path.is_file():
        raise ReportError(f"{run_dir}: no {CONFIG_JSON}")
    try:
        config = read_config(run_dir)
    except RunDirError as e:
        raise ReportError(str(e)) from None
    missing = [k for k in ("env", "actor", "critic") if k not in config]
    if missing:
        raise ReportError(f"{config_path}: missing {', '.join(missing)}")
    metrics_path = run_dir / METRICS_JSONL
    if not metrics_path.is_file():
        raise ReportError(f"{run_dir}: no {METRICS_JSONL}")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        records = read_metrics(metrics_path)
    for w in caught:  # e.g. a torn last line after a kill: one line, not a traceback-style warning
        _warn(str(w.message))
    return config, records


def collect(run_dirs: Sequence[Path | str], minutes: float | None = None) -> Results:
    """The paper metric of every seed of every run, grouped env -> algorithm -> [values]
    (with `minutes`: the best eval by that much wall-clock, `best_by_minutes`, instead).

    A --sweep run gives one algorithm per variant ('FP-DRL gamma=0.97'), its seeds pooled.
    Raises ReportError on bad input; seeds without an eval in their last 10% are skipped with a
    warning on stderr. Envs and algorithms appear in the order first met.
    """
    results: Results = {}
    runs = [(Path(d), *_read_run(Path(d))) for d in run_dirs]
    configs = [config for _, config, _ in runs]
    bases = [variant_name(c) for c in configs]
    # runs of one algorithm on one env that differ in a setting are variants, not seeds
    extras = distinguishing_settings(
        configs, [(str(c["env"]), b) for c, b in zip(configs, bases, strict=True)]
    )
    names = [named(b, e) for b, e in zip(bases, extras, strict=True)]
    for i, (run_dir, config, records) in enumerate(runs):
        env = str(config["env"])
        by_member: dict[tuple[str, Any], list[dict[str, Any]]] = {}
        for rec in records:
            by_member.setdefault(sweep.record_member(rec, config.get("seed")), []).append(rec)
        if not by_member:
            _warn(f"{run_dir}: empty {METRICS_JSONL}; skipped")
            continue
        multi = any("seed" in rec for rec in records)
        total = _finite(config.get("total_steps"))
        for (label, seed), recs in by_member.items():
            algo = names[i] + (f" {label}" if label else "")
            name = sweep.member_name(str(run_dir), label, seed) if multi else str(run_dir)
            try:
                value = paper_metric(recs) if minutes is None else best_by_minutes(recs, minutes)
            except NoEvalError as e:
                _warn(f"{name}: {e}; skipped")
                continue
            shortfall = _shortfall(recs, total, minutes)
            if shortfall:
                _warn(f"{name}: {shortfall}")
            results.setdefault(env, {}).setdefault(algo, []).append(value)
    return results


def _shortfall(records: list[dict[str, Any]], total: float | None, minutes: float | None) -> str:
    """What a run scored on less than it was meant to have: under 90% of total_steps logged
    (the paper's metric) or a wall-clock shorter than `minutes`; "" when it had all of it."""
    if minutes is not None:
        walls = [w for w in (_finite(r.get("wall_time_s")) for r in records) if w is not None]
        ran = max(walls, default=0.0)
        if ran >= 60.0 * minutes:
            return ""
        return f"ran {ran / 60:.1f} of the {minutes:g} minutes; scored on those"
    logged = max(s for s in (_finite(r.get("env_steps")) for r in records) if s is not None)
    if total is None or logged >= (1.0 - LAST_FRACTION) * total:
        return ""
    return (
        f"logged only {logged:g} of total_steps {total:g}; scored on the last 10% of the steps "
        "it logged"
    )


def mean_std(values: Sequence[float]) -> tuple[float, float | None]:
    """Mean and sample std (ddof=1) of the values; std is None for a single value."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, None
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))


def _columns(results: Results) -> list[str]:
    seen: dict[str, None] = {}
    for algos in results.values():
        for algo in algos:
            seen.setdefault(algo, None)
    first = [a for a in ORDER if a in seen]
    return first + sorted(a for a in seen if a not in ORDER)


def markdown_table(results: Results, decimals: int = 1, minutes: float | None = None) -> str:
    """Rows = env (sorted), columns = Table 1's (FP-DRL, DSAC-T, SAC, TD3, SAC-Flow, DACER)
    where present, then other algorithms (sorted).

    A cell is "mean ± std (n=K)" over the K seeds ("mean (n=1)" for one seed, "—" for none);
    the highest mean of each row is bold, as in the paper. Ends with a footnote line.
    """
    cols = _columns(results)
    lines = [
        "| Task | " + " | ".join(cols) + " |",
        "| --- |" + " --- |" * len(cols),
    ]
    for env in sorted(results):
        stats = {a: mean_std(v) for a, v in results[env].items() if v}
        best = max((m for m, _ in stats.values()), default=None)
        cells = []
        for algo in cols:
            if algo not in stats:
                cells.append("—")
                continue
            mean, std = stats[algo]
            text = f"{mean:.{decimals}f}" + ("" if std is None else f" ± {std:.{decimals}f}")
            if mean == best:
                text = f"**{text}**"
            cells.append(f"{text} (n={len(results[env][algo])})")
        lines.append(f"| {env} | " + " | ".join(cells) + " |")
    per_seed = (
        "the highest eval_return within the last 10% of its logged env steps"
        if minutes is None
        else f"the highest eval_return by {minutes:g} minutes of wall-clock, compile included"
    )
    lines.append("")
    lines.append(
        f"Per seed: {per_seed}; cells: mean ± sample std across n seeds; best mean per task in "
        "bold."
    )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the process exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m fpdrl_mjx.report",
        description="Print the paper's metric (best eval return in the last 10% of training, "
        "mean ± std over seeds) for run dirs, as a Markdown table.",
    )
    parser.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR")
    parser.add_argument("--decimals", type=int, default=1, help="digits after the point")
    parser.add_argument(
        "--at-minutes", type=float, nargs="+", metavar="M",
        help="score each seed by its best eval within M minutes of wall-clock (compile "
        "included) instead of the paper's last-10%% metric; one table per M",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if any(not (math.isfinite(m) and m > 0) for m in args.at_minutes or ()):
        print("error: --at-minutes takes positive numbers of minutes", file=sys.stderr)
        return 2
    decimals, tables, found = max(args.decimals, 0), [], False
    for minutes in args.at_minutes or [None]:
        try:
            results = collect(args.run_dirs, minutes)
        except (ReportError, OSError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        found |= bool(results)
        table = markdown_table(results, decimals, minutes) if results else "No eval yet.\n"
        tables.append(
            table if minutes is None else f"By {minutes:g} minutes of wall-clock:\n\n{table}"
        )
    if not found:
        what = "by any of those times" if args.at_minutes else "within its last 10% of training"
        print(f"error: no run has an eval {what}", file=sys.stderr)
        return 1
    sys.stdout.write("\n".join(tables))
    return 0


if __name__ == "__main__":
    sys.exit(main())
