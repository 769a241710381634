"""Whole-loop throughput: raw MJX stepping vs our FP-DRL and SAC modes vs Brax's own SAC.

One call measures everything on the same card, each variant in its own subprocess (clean
memory statistics, no compile cache sharing). Same env, envs count, batch size, updates per env
step and critic/actor widths for ours-SAC and Brax-SAC. Run on the GPU:

    python -m bench.throughput --env ant --num-envs 2048 --out $OUT/throughput.json
    python -m bench.throughput --env ant --num-envs 512 --variants sac sac_x4 sac_x8 fpdrl \
        fpdrl_x4 fpdrl_x8 --out $OUT/sweep_512.json    # --sweep's cost: chunk_s by variants
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time

from bench import ROOT
from fpdrl_mjx.presets import CRITIC_AT_SCALE, FLOW_AT_SCALE  # plain data: no JAX loaded


def _peak_gb() -> float | None:
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    p = stats.get("peak_bytes_in_use")
    return None if p is None else p / 2**30


def bench_schedule(num_envs: int, iters_per_chunk: int, chunks: int) -> dict:
    """The Config fields of a timed run: one chunk of random acting (learning_starts), then
    `chunks` of learning; no evals, no saves."""
    chunk = num_envs * iters_per_chunk
    return dict(
        learning_starts=chunk, log_every=chunk, total_steps=chunk * (1 + chunks), eval_every=0,
        eval_episodes=0, eval_beside=False, checkpoint_every=0, checkpoint_buffer=False,
    )  # fmt: skip


def bench_config(a: argparse.Namespace, actor: str, critic: str, *, chunks: int,
                 dtype: str = "float32"):  # fmt: skip
    """The run this script (and `bench.profile_loop`) times: Brax SAC's widths (2 x 256) on
    `bench_schedule`."""
    import dataclasses

    from fpdrl_mjx.config import Config

    return dataclasses.replace(
        Config(),
        env=a.env, actor=actor, critic=critic, num_envs=a.num_envs, batch_size=a.batch_size,
        updates_per_step=a.updates, buffer_size=a.buffer_size,
        critic_hidden=(256, 256), actor_hidden=(256, 256),
        episode_length=1000, matmul_dtype=dtype,
        **bench_schedule(a.num_envs, a.iters_per_chunk, chunks),
    )  # fmt: skip


def run_ours(
    a: argparse.Namespace,
    actor: str,
    critic: str,
    dtype: str = "float32",
    variants: int = 1,
    **regime: int | str,
) -> dict:
    """Our trainer; `variants` > 1 sweeps tau over that many values (one program, `variants`
    members): env-steps/s then counts every member's steps, chunk_s is a chunk's wall-clock.
    `regime`: Config fields that spend fewer flow passes per critic update (policy_delay,
    actor_batch_size), change the flow's work (flow_steps, num_layers, actor_log_prob) or the
    critics (critic_layer_norm)."""
    import dataclasses

    from fpdrl_mjx.train import train

    taus = ",".join(f"{0.005 * (i + 1):g}" for i in range(variants))
    cfg = dataclasses.replace(
        bench_config(a, actor, critic, chunks=a.chunks, dtype=dtype),
        run_dir=tempfile.mkdtemp(prefix=f"bench-{actor}-{critic}-"),
        sweep=(f"tau={taus}",) if variants > 1 else (),
        **regime,
    )
    r = train(cfg, quiet=True)
    first = r.records[0]["env_steps"]
    learn = [x for x in r.records if x["env_steps"] > first]  # chunk 1: random acting only
    sps = sorted({x["env_steps"]: x["env_steps_per_s"] for x in learn}.values())
    ups = sorted({x["env_steps"]: x["updates_per_s"] for x in learn}.values())
    med = sps[len(sps) // 2]
    return {
        "variant": f"ours {actor}+{critic}" + ("" if dtype == "float32" else f" {dtype}")
        + (f" x{variants} variants" if variants > 1 else "")
        + "".join(f" {k}={v}" for k, v in regime.items()),
        "env_steps_per_s": med, "updates_per_s": ups[len(ups) // 2], "compile_s": r.compile_s,
        "chunk_s": cfg.steps_per_chunk() * variants / med, "variants": variants,
        "rollout_only_env_steps_per_s": r.records[0]["env_steps_per_s"], "peak_gb": _peak_gb(),
    }  # fmt: skip


def run_brax_sac(a: argparse.Namespace) -> dict:
    import functools

    from brax import envs as benvs
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    from bench import _brax_compat  # noqa: F401  (jax.device_put_replicated for brax 0.14.2)

    env = benvs.get_environment(a.env, backend="mjx")
    chunk = a.num_envs * a.iters_per_chunk
    sps: list[float] = []
    times: list[float] = []
    t0 = time.perf_counter()

    def progress(step: int, metrics: dict) -> None:
        times.append(time.perf_counter() - t0)
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))

    sac.train(
        environment=env, num_timesteps=chunk * (1 + a.chunks), episode_length=1000,
        num_envs=a.num_envs, num_eval_envs=16, batch_size=a.batch_size, num_evals=1 + a.chunks,
        normalize_observations=True, min_replay_size=chunk, max_replay_size=a.buffer_size,
        grad_updates_per_step=a.updates, discounting=0.99, learning_rate=3e-4, seed=0,
        network_factory=functools.partial(
            sac_networks.make_sac_networks, hidden_layer_sizes=(256, 256)
        ),
        progress_fn=progress,
    )  # fmt: skip
    clean = sps[1:] if len(sps) > 1 else sps  # the first epoch's time includes its compile
    med = sorted(clean)[len(clean) // 2]
    return {
        "variant": "brax sac", "env_steps_per_s": med,
        "updates_per_s": med / a.num_envs * a.updates,
        "compile_s": None, "peak_gb": _peak_gb(), "all_sps": sps, "progress_times_s": times,
    }  # fmt: skip


def run_raw(a: argparse.Namespace) -> dict:
    from bench.env_step import child

    r = child(a.env, a.num_envs, "ours", 100)
    return {
        "variant": "raw env step (ours)", "env_steps_per_s": r["env_steps_per_s"],
        "updates_per_s": 0.0, "compile_s": r["compile_plus_first_s"], "peak_gb": _peak_gb(),
    }  # fmt: skip


# The goal runs' evals (bench/device/owed_gpu_runs.sh 23): 128 episodes every 1M env steps.
GOAL_EVALS = dict(eval_episodes=128, eval_every=1_048_576)

VARIANTS = {
    "raw": run_raw,
    "fpdrl": lambda a: run_ours(a, "flow", "quantile"),
    "sac": lambda a: run_ours(a, "gaussian", "mean"),
    "fpdrl_bf16": lambda a: run_ours(a, "flow", "quantile", "bfloat16"),
    "sac_bf16": lambda a: run_ours(a, "gaussian", "mean", "bfloat16"),
    # --sweep's cost: 4 and 8 variants in one program against one (issue: chunk wall-clock)
    "fpdrl_x4": lambda a: run_ours(a, "flow", "quantile", variants=4),
    "fpdrl_x8": lambda a: run_ours(a, "flow", "quantile", variants=8),
    "sac_x4": lambda a: run_ours(a, "gaussian", "mean", variants=4),
    "sac_x8": lambda a: run_ours(a, "gaussian", "mean", variants=8),
    # the regime: the actor every 2nd update, or on a quarter of the batch (updates/s bought)
    "fpdrl_delay2": lambda a: run_ours(a, "flow", "quantile", policy_delay=2),
    "fpdrl_actor_quarter": lambda a: run_ours(
        a, "flow", "quantile", actor_batch_size=a.batch_size // 4
    ),
    # the ant preset's flow and critic settings (presets.FLOW_AT_SCALE: K = 2, one block, the
    # exact density on 512 actor rows, hutchinson2 in the target; CRITIC_AT_SCALE: LayerNorm),
    # at this script's Brax SAC widths
    "fpdrl_ant_preset": lambda a: run_ours(
        a, "flow", "quantile", **FLOW_AT_SCALE, **CRITIC_AT_SCALE
    ),
    # --eval-beside's cost in the loop, at the goal runs' evals (GOAL_EVALS: 2 slots, 256 eval
    # rows stepped in every vectorised step, active or not), against the same evals in their
    # own program (paid between chunks, so not in a chunk's time: 1.6 s each on an H100); both
    # compile their eval programs on a thread beside the first chunks
    "fpdrl_ant_preset_evals": lambda a: run_ours(
        a, "flow", "quantile", **FLOW_AT_SCALE, **CRITIC_AT_SCALE, **GOAL_EVALS
    ),
    "fpdrl_ant_preset_beside": lambda a: run_ours(
        a, "flow", "quantile", **FLOW_AT_SCALE, **CRITIC_AT_SCALE, **GOAL_EVALS, eval_beside=True
    ),
    "brax_sac": run_brax_sac,
}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="ant")
    p.add_argument("--num-envs", type=int, default=2048)
    p.add_argument("--batch-size", type=int, default=8192)
    p.add_argument("--updates", type=int, default=8, help="gradient updates per env step")
    p.add_argument("--buffer-size", type=int, default=2**22)
    p.add_argument("--iters-per-chunk", type=int, default=64)
    p.add_argument("--chunks", type=int, default=3)
    p.add_argument(
        "--variants", nargs="+", choices=list(VARIANTS), default=["raw", "fpdrl", "sac", "brax_sac"]
    )
    p.add_argument("--out", default="throughput.json")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        print("RESULT " + json.dumps(VARIANTS[a.child](a)))
        return
    rows = []
    for v in a.variants:
        argv = [sys.executable, "-m", "bench.throughput", "--child", v] + [
            x for x in sys.argv[1:] if x not in a.variants and x != "--variants"
        ]
        t = time.perf_counter()
        r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True)
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
        if r.returncode or not lines:
            row = {"variant": v, "error": r.stderr[-600:]}
        else:
            row = json.loads(lines[-1][7:])
        row["wall_s"] = time.perf_counter() - t
        rows.append(row)
        print(json.dumps(row), flush=True)
        with open(a.out, "w") as f:
            json.dump({"args": vars(a), "rows": rows}, f, indent=1)
    brax = next((r for r in rows if r["variant"] == "brax sac" and "error" not in r), None)
    raw = next((r for r in rows if r["variant"].startswith("raw") and "error" not in r), None)
    print(f"\n{a.env}, {a.num_envs} envs, batch {a.batch_size}, {a.updates} updates/env step")
    cols = f"{'env-steps/s':>12} {'upd/s':>8} {'compile':>8} {'peak GiB':>8} {'vs brax':>8}"
    cols += f" {'chunk s':>8}"
    print(f"{'variant':30} {cols}")
    for r in rows:
        if "error" in r:
            print(f"{r['variant']:30} ERROR {r['error'][-200:]!r}")
            continue
        ratio = r["env_steps_per_s"] / brax["env_steps_per_s"] if brax else float("nan")
        comp = "-" if r.get("compile_s") is None else f"{r['compile_s']:.1f}"
        peak = "-" if r.get("peak_gb") is None else f"{r['peak_gb']:.2f}"
        print(
            f"{r['variant']:30} {r['env_steps_per_s']:>12,.0f} {r['updates_per_s']:>8,.0f} "
            f"{comp:>8} {peak:>8} {ratio:>8.2f} {r.get('chunk_s', float('nan')):>8.2f}"
        )
        if raw and "rollout_only_env_steps_per_s" in r:
            print(
                f"{'  rollout part':30} {r['rollout_only_env_steps_per_s']:>12,.0f} "
                f"(raw/rollout = {raw['env_steps_per_s'] / r['rollout_only_env_steps_per_s']:.2f})"
            )


if __name__ == "__main__":
    main()
