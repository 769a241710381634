"""Does a setting change what is learned? One flag, two or more values, same seeds (default:
the physics backend, `--physics jax` vs `--physics warp`; also e.g. `--flag matmul-dtype
--values float32 bfloat16`).

The same env, seeds (vmapped in one program: `--num-seeds`), steps and other flags for every
value; each a `run.py` process. Prints, per value, the paper's metric per seed (highest eval
return in the last 10% of training), its mean +- std, and the whole-loop env-steps/s (median over
chunks after the first). The values agree if the means differ by less than the seeds' spread.

    python -m bench.parity --env ant --num-envs 2048 --total-steps 3145728 --out $OUT/p.json
    python -m bench.parity --env inverted_pendulum --num-envs 8 --total-steps 4000 \
        --extra "--preset smoke"  # CPU
"""

from __future__ import annotations

import argparse
import json
import shlex
import tempfile
from pathlib import Path

from bench._trainer import Trained, steady_env_steps_per_s, train_all
from fpdrl_mjx.report import mean_std, paper_metric


def flags(a: argparse.Namespace, value: str) -> list[str]:
    return [*shlex.split(a.extra), "--num-envs", str(a.num_envs), "--total-steps",
            str(a.total_steps), "--num-seeds", str(a.seeds), f"--{a.flag}", value]  # fmt: skip


def summary(value: str, t: Trained) -> dict:
    if t.rc:
        return {"value": value, "error": t.error}
    per_seed = []
    for s in sorted({x.get("seed", 0) for x in t.records}):
        per_seed.append(paper_metric([x for x in t.records if x.get("seed", 0) == s]))
    mean, std = mean_std(per_seed)
    # The last chunk's temperature and entropies (the last seed's; the losses' estimate and the
    # true one): where the flag is the trace mode, whether the two part is half the answer.
    last = t.records[-1] if t.records else {}
    names = ("alpha", "entropy", "entropy_estimate", "entropy_true")
    final = {k: last[k] for k in names if k in last}
    return {"value": value, "per_seed": per_seed, "mean": mean, "std": std,
            "env_steps_per_s": steady_env_steps_per_s(t.records), "final": final,
            "curve": [(x["env_steps"], x["eval_return"]) for x in t.records
                      if "eval_return" in x and x.get("seed", 0) == 0]}  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant")
    p.add_argument("--num-envs", type=int, default=2048)
    p.add_argument("--total-steps", type=int, default=3_145_728)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--flag", default="physics", help="the run.py flag compared, without --")
    p.add_argument("--values", nargs="+", default=["jax", "warp"])
    p.add_argument("--extra", default="", help="flags passed to every run (before the others)")
    p.add_argument("--out", type=Path, default=Path("parity.json"))
    p.add_argument("--no-precompile", action="store_true",
                   help="let each run compile its own programs (default: the next run's compile "
                        "happens while the one before it trains; its kernels are then autotuned "
                        "beside that run, so for env-steps/s comparisons pass this)")  # fmt: skip
    a = p.parse_args()
    rows: list[dict] = []

    def record(i: int, t: Trained) -> None:  # after each value: a call cut short keeps those
        rows.append(summary(a.values[i], t))
        a.out.write_text(json.dumps({"flag": a.flag, "rows": rows}, indent=1))

    with tempfile.TemporaryDirectory() as tmp:
        jobs = [(a.env, Path(tmp) / v, flags(a, v)) for v in a.values]
        train_all(jobs, precompile_next=not a.no_precompile, done=record)
    print(f"\n{a.env}, {a.num_envs} envs, {a.total_steps} steps, {a.seeds} seeds, --{a.flag}")
    w = max(len(v) for v in a.values)
    for r in rows:
        if "error" in r:
            print(f"{r['value']:{w}} ERROR {r['error']}")
            continue
        seeds = " ".join(f"{v:.1f}" for v in r["per_seed"])
        std = f" +- {r['std']:.1f}" if r["std"] is not None else ""
        sps = f"{r['env_steps_per_s']:,.0f}" if r["env_steps_per_s"] else "-"
        fin = " ".join(f"{k} {v:.3g}" for k, v in r["final"].items())
        print(f"{r['value']:{w}} {r['mean']:.1f}{std}  (seeds {seeds})  {sps} env-steps/s  {fin}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
