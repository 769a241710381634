"""Eval return against wall-clock for a fixed time budget: ours vs Brax PPO vs Brax SAC.

Each trainer runs in its own process for `--minutes` (compile included: that is what a user
waits for; after imports, ours from its setup on, the tracing of its programs included, Brax's
from its train() on, after its env is built), logging (wall seconds, env steps, eval return)
as it goes; one still running at the budget is stopped and keeps its log.
One PNG with the three curves, a JSON of all points (rewritten after each trainer, so a call cut
short keeps what finished), and a table of the best return reached by 2, 5, 8 and 10 minutes.
The trainers can run in separate calls (`--trainers brax_sac`) and be put together after with
`--merge a/learning.json b/learning.json` (table and plot only; `--trainers ours` with it runs
ours too).

    python -m bench.learning --env ant --minutes 8 --out-dir $OUT/learn
    python -m bench.learning --env inverted_pendulum --minutes 1 --ours-flags "--preset smoke" \
        --ppo-envs 16 --sac-envs 8 --out-dir /tmp/learn   # CPU smoke

Brax settings: PPO as Brax's own per-task defaults (its training colab; ant: 4096 envs, batch
2048, 32 minibatches, 4 updates per batch, unroll 5, discount 0.97, reward scaling 10, entropy
1e-2; humanoid: 2048 envs, batch 1024, 8 updates per batch, unroll 10, reward scaling 0.1,
entropy 1e-3; another task takes ant's, and says so);
SAC as the colab's MJX SAC setting (128 envs, batch 512, 64 updates per step, lr 6e-4, discount
0.997, replay 2^20). Ours: `python run.py --env ENV` with its preset, plus `--ours-flags`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shlex
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from bench import ROOT
from bench._trainer import refuse_taken, train
from fpdrl_mjx.metrics import eval_wall_time

# Brax's training colab's PPO settings by task (those this trainer varies; all: 32
# minibatches, discount 0.97, lr 3e-4, observations normalised, action repeat 1).
PPO_SETTINGS = {
    "ant": dict(num_envs=4096, batch_size=2048, num_updates_per_batch=4, unroll_length=5,
                reward_scaling=10, entropy_cost=1e-2),
    "humanoid": dict(num_envs=2048, batch_size=1024, num_updates_per_batch=8, unroll_length=10,
                     reward_scaling=0.1, entropy_cost=1e-3),
}  # fmt: skip


def ppo_settings(env: str, num_envs: int | None) -> dict:
    """The task's PPO settings (ant's for a task Brax's colab does not list), with --ppo-envs
    in place of its envs count: the batch shrinks to at most 8 transitions per env."""
    got = dict(PPO_SETTINGS.get(env, PPO_SETTINGS["ant"]))
    if num_envs is not None:
        got["num_envs"] = num_envs
    got["batch_size"] = min(got["batch_size"], got["num_envs"] * 8)
    return got


def child_brax(algo: str, a: argparse.Namespace) -> None:
    """Run a Brax trainer, printing one POINT json line per evaluation."""
    from brax import envs as benvs

    from bench import _brax_compat  # noqa: F401  (jax.device_put_replicated for brax 0.14.2)

    env = benvs.get_environment(a.env, backend="mjx")
    t0 = time.perf_counter()

    def progress(step: int, metrics: dict) -> None:
        ret = metrics.get("eval/episode_reward")
        point = {"wall_s": time.perf_counter() - t0, "env_steps": int(step),
                 "eval_return": None if ret is None else float(ret)}  # fmt: skip
        print("POINT " + json.dumps(point), flush=True)

    if algo == "brax_ppo":
        from brax.training.agents.ppo import train as ppo

        ppo.train(
            environment=env, num_timesteps=a.ppo_steps, num_evals=a.evals, episode_length=1000,
            normalize_observations=True, action_repeat=1, num_minibatches=32, discounting=0.97,
            learning_rate=3e-4, seed=a.seed, progress_fn=progress,
            **ppo_settings(a.env, a.ppo_envs),
        )  # fmt: skip
    else:
        from brax.training.agents.sac import train as sac

        sac.train(
            environment=env, num_timesteps=a.sac_steps, num_evals=a.evals, reward_scaling=10,
            episode_length=1000, normalize_observations=True, action_repeat=1,
            discounting=0.997, learning_rate=6e-4, num_envs=a.sac_envs, batch_size=512,
            grad_updates_per_step=64, max_devices_per_host=1, max_replay_size=2**20,
            min_replay_size=8192, seed=a.seed, progress_fn=progress,
        )  # fmt: skip


def run_ours(a: argparse.Namespace) -> list[dict]:
    # --max-minutes counts setup, init and compile, like the Brax children's clock; the chunk
    # that ends past it, the final eval and the plot follow, so allow a margin.
    t = train(a.env, a.out_dir / "ours", "--seed", str(a.seed), "--max-minutes", str(a.minutes),
              *shlex.split(a.ours_flags), timeout=60 * a.minutes + 600)  # fmt: skip
    # wall_time_s counts from the start of setup, like Brax's clock from train() on;
    # an eval at the time its result was in, as Brax's report after they have run.
    return [
        {"wall_s": eval_wall_time(r), "env_steps": r["env_steps"], "eval_return": r["eval_return"]}
        for r in t.records
        if r.get("eval_return") is not None
    ]


def run_brax(algo: str, a: argparse.Namespace) -> list[dict]:
    cmd = [sys.executable, "-m", "bench.learning", "--child", algo, *sys.argv[1:]]
    try:
        out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                             timeout=60 * a.minutes).stdout  # fmt: skip
    except subprocess.TimeoutExpired as e:  # the budget is up: keep what it logged
        out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
    return [json.loads(ln[6:]) for ln in out.splitlines() if ln.startswith("POINT ")]


def load_curves(path: Path, env: str) -> dict[str, list[dict]]:
    """The curves of an earlier call's learning.json, checked: the same env, and each point a
    wall-clock time with an eval return (or None); ValueError says what is wrong."""
    try:
        saved = json.loads(path.read_text())
        curves, saved_env = saved["curves"], saved["args"]["env"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"not a learning.json ({type(e).__name__}: {e})") from None
    if saved_env != env:
        raise ValueError(f"its runs are on {saved_env!r}, this call's on {env!r}")
    num = (int, float)
    for name, pts in curves.items():
        ok = isinstance(pts, list) and all(
            isinstance(q, dict) and isinstance(q.get("wall_s"), num)
            and (q.get("eval_return") is None or isinstance(q["eval_return"], num))
            for q in pts
        )  # fmt: skip
        if not ok:
            raise ValueError(f"curve {name!r} is not a list of {{wall_s, eval_return}} points")
    return curves


def return_by(points: list[dict], minutes: float) -> float | None:
    done = [q["eval_return"] for q in points
            if q["wall_s"] <= 60 * minutes and q["eval_return"] is not None]  # fmt: skip
    return max(done) if done else None


def mean_before(points: list[dict], minutes: float) -> float | None:
    """The mean eval return over the minute before the mark (a best eval rewards one lucky eval;
    this is the curve's level there); None where no eval falls in it."""
    lo, hi = 60 * (minutes - 1), 60 * minutes
    now = [q["eval_return"] for q in points
           if lo < q["wall_s"] <= hi and q["eval_return"] is not None]  # fmt: skip
    return sum(now) / len(now) if now else None


def ended_before(points: list[dict], minutes: float) -> bool:
    """Whether the curve stops short of the mark (a run cut by --max-minutes, or a trainer whose
    steps ran out): its cell there is its best over a shorter run."""
    return bool(points) and max(q["wall_s"] for q in points) < 60 * minutes


def seed_groups(names: list[str]) -> dict[str, str]:
    """Each curve's group: its name up to ", seed N" (the seeds of one setting share a colour and
    one legend entry), or the name itself."""
    return {n: re.split(r", seed \d+", n, maxsplit=1)[0] for n in names}


def plot(curves: dict[str, list[dict]], out: Path, env: str) -> list[str]:
    """Write the curves' PNG to `out`; returns the legend's entries."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    groups = seed_groups(list(curves))
    runs = Counter(groups.values())  # curves per group
    fig = Figure(figsize=(7, 4 + 0.25 * len(runs)), dpi=100)  # the legend goes below
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    colours = {g: f"C{i % 10}" for i, g in enumerate(runs)}
    seen: set[str] = set()
    for name, pts in curves.items():
        pts = [p for p in pts if p["eval_return"] is not None]
        if pts:
            g = groups[name]
            label = None if g in seen else g if runs[g] == 1 else f"{g} ({runs[g]} runs)"
            seen.add(g)
            ax.plot([p["wall_s"] / 60 for p in pts], [p["eval_return"] for p in pts], "o-",
                    color=colours[g], markersize=3, label=label)  # fmt: skip
    ax.set_xlabel("wall-clock minutes (compile included)")
    ax.set_ylabel("eval return")
    ax.set_title(env)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.15), fontsize="small", frameon=False)
    fig.tight_layout()
    fig.savefig(out)
    return [t.get_text() for t in ax.get_legend().get_texts()]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant")
    p.add_argument("--minutes", type=float, default=8.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trainers", nargs="*", default=None, choices=["ours", "brax_ppo", "brax_sac"],
                   help="default: all three, or none with --merge")  # fmt: skip
    p.add_argument("--merge", nargs="*", type=Path, default=[],
                   help="learning.json files of earlier calls: their curves join")  # fmt: skip
    p.add_argument("--ours-flags", default="--eval-every 524288")  # an eval: ~2 s on a GPU
    p.add_argument("--ppo-envs", type=int, default=None, help="default: the task's (ant 4096)")
    p.add_argument("--ppo-steps", type=int, default=100_000_000)
    p.add_argument("--sac-envs", type=int, default=128)
    p.add_argument("--sac-steps", type=int, default=20_000_000)
    p.add_argument("--evals", type=int, default=40, help="Brax evaluations over its steps")
    p.add_argument("--marks", type=float, nargs="+", default=None,
                   help="the tables' wall-clock marks in minutes (default: 2, 5, 8, 10 below "
                   "--minutes, and --minutes)")  # fmt: skip
    p.add_argument("--out-dir", type=Path, default=Path("learning"))
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        child_brax(a.child, a)
        return 0
    if a.trainers is None:  # a merge alone never starts a training run by surprise
        a.trainers = [] if a.merge else ["ours", "brax_ppo", "brax_sac"]
    if a.marks and not all(math.isfinite(m) and m > 0 for m in a.marks):
        p.error("--marks: minutes above 0")
    if "ours" in a.trainers:
        refuse_taken(p, a.out_dir / "ours")
    if "brax_ppo" in a.trainers and a.env not in PPO_SETTINGS:
        print(f"note: Brax's colab gives no PPO settings for {a.env}; Brax PPO takes ant's")
    a.out_dir.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    curves = {}
    for f in a.merge:
        try:
            merged = load_curves(f, a.env)
        except ValueError as e:
            p.error(f"--merge {f}: {e}")
        if taken := sorted(set(merged) & (set(curves) | set(a.trainers))):
            p.error(f"--merge {f}: {', '.join(taken)} given twice (an earlier file or --trainers)")
        curves.update(merged)
    args = {**vars(a), "out_dir": str(a.out_dir), "merge": [str(f) for f in a.merge]}
    out = a.out_dir / "learning.json"
    save = lambda: out.write_text(json.dumps({"args": args, "curves": curves}, indent=1))
    if not a.trainers:
        save()  # a merge alone
    for name in a.trainers:
        t = time.perf_counter()
        curves[name] = run_ours(a) if name == "ours" else run_brax(name, a)
        pts = [p for p in curves[name] if p["eval_return"] is not None]
        last = f", last {pts[-1]['eval_return']:.1f} at {pts[-1]['wall_s']:.0f} s" if pts else ""
        print(f"{name}: {len(pts)} points in {time.perf_counter() - t:.0f} s{last}", flush=True)
        save()  # after each trainer: a call cut short keeps the ones done
    plot(curves, a.out_dir / "learning.png", a.env)
    marks = sorted(a.marks or {m for m in (2, 5, 8, 10) if m < a.minutes} | {a.minutes})
    short = False
    for what, value in (("best eval return reached by", return_by),
                        ("mean eval return over the minute before", mean_before)):  # fmt: skip
        print(f"\n{a.env}: {what} each wall-clock mark (minutes)")
        print(f"{'trainer':10} " + " ".join(f"{m:>8g}" for m in marks))
        for name, pts in curves.items():
            cells = []
            for m in marks:
                c, cut = value(pts, m), ended_before(pts, m)
                short |= cut and c is not None
                cells.append("       -" if c is None else f"{c:>7.0f}" + ("*" if cut else " "))
            print(f"{name:10} " + " ".join(cells))
    if short:
        print(
            "*: the curve ends before this mark: a best over its length, a mean over the part of "
            "the minute it reached"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
