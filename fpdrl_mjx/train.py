"""Build everything, run compiled chunks, and between them log, evaluate and checkpoint."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import numpy as np

import envs
from fpdrl_mjx import __version__, evaluate, loop
from fpdrl_mjx.config import Config, ConfigError, validate
from fpdrl_mjx.logger import MetricsWriter, Progress, log_line


class Diverged(RuntimeError):
    """Training produced a non-finite loss, gradient or parameter (exit status 3)."""


@dataclass
class Result:
    """What a finished run hands back (for tests, benchmarks and the CLI)."""

    state: Any
    run_dir: Path
    records: list[dict[str, Any]] = field(default_factory=list)
    compile_s: float = 0.0
    last_eval: dict[str, float] | None = None


def default_run_dir(cfg: Config) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{cfg.env}-{cfg.actor}-{cfg.critic}-{cfg.seed}-{stamp}"


def describe_devices() -> str:
    devs = jax.devices()
    kinds = sorted({d.device_kind for d in devs})
    names = ", ".join(kinds)
    return f"JAX {jax.__version__} backend={jax.default_backend()} devices={len(devs)} ({names})"


def peak_memory_gb() -> float | None:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**30


def to_host(metrics: dict[str, Any]) -> dict[str, float]:
    return {k: float(v) for k, v in jax.device_get(metrics).items()}


def make_env(cfg: Config) -> Any:
    return envs.make(cfg.env, episode_length=cfg.episode_length)


def check(cfg: Config) -> None:
    validate(cfg, envs.names(), num_devices=1)


def train(cfg: Config, *, quiet: bool = False, write: bool = True) -> Result:
    """Train according to `cfg`; returns the final state and the logged records."""
    check(cfg)
    run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
    if write:
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ConfigError(f"--run-dir: cannot create {run_dir} ({e.strerror})") from None
        (run_dir / "config.json").write_text(
            json.dumps({**cfg.to_dict(), "version": __version__}, indent=2)
        )
    say = (lambda msg: None) if quiet else log_line
    say(describe_devices())
    if jax.default_backend() == "cpu" and cfg.num_envs > 256:
        say(
            f"warning: --num-envs {cfg.num_envs} on CPU is a GPU workload; for a smoke run try "
            "--preset smoke (or --num-envs 8 --batch-size 64 --total-steps 4000); "
            "for CUDA: pip install -e '.[cuda]'"
        )

    env = make_env(cfg)
    programs = loop.build(cfg, env)
    key = jax.random.PRNGKey(cfg.seed)
    k_init, k_eval = jax.random.split(key)
    t0 = time.perf_counter()
    state = programs.init(k_init)
    chunk_fn = programs.train_chunk.lower(state).compile()
    compile_s = time.perf_counter() - t0
    policy = _eval_policy(cfg, programs)
    eval_fn = evaluate.make_evaluate(env, cfg.eval_episodes, policy)

    result = Result(state=None, run_dir=run_dir, compile_s=compile_s)
    writer = MetricsWriter(run_dir) if write else None
    progress = Progress(cfg.num_chunks() * cfg.steps_per_chunk(), enabled=not quiet)
    progress.compile_done(compile_s)
    say(
        f"{cfg.env}: obs {env.obs_size}, act {env.action_size} | {cfg.actor} actor + {cfg.critic} "
        f"critic | {cfg.num_envs} envs x {cfg.iters_per_chunk()} steps per chunk, "
        f"{cfg.num_chunks()} chunks | run dir {run_dir}"
    )
    wall0 = time.perf_counter()
    next_eval = cfg.eval_every if cfg.eval_every > 0 else None
    try:
        for chunk in range(cfg.num_chunks()):
            t = time.perf_counter()
            state, metrics = chunk_fn(state)
            m = to_host(metrics)  # the one host sync per chunk
            dt = time.perf_counter() - t
            env_steps = int(state.env_steps)
            if m["finite"] < 1.0:
                bad = [k for k in loop.UPDATE_KEYS if not np.isfinite(m.get(k, 0.0))]
                raise Diverged(
                    f"training diverged: non-finite {', '.join(bad) or 'update'} in the chunk "
                    f"ending at env step {env_steps}"
                )
            record: dict[str, Any] = {
                "env_steps": env_steps,
                "wall_time_s": time.perf_counter() - wall0,
                "env_steps_per_s": cfg.steps_per_chunk() / dt,
                "updates_per_s": m["learning_iters"] * cfg.updates_per_step / dt,
                **{k: v for k, v in m.items() if k != "learning_iters"},
            }
            last = chunk == cfg.num_chunks() - 1
            if last or (next_eval is not None and env_steps >= next_eval):
                ev = run_eval(eval_fn, state, jax.random.fold_in(k_eval, env_steps))
                record.update(ev)
                result.last_eval = ev
                while next_eval is not None and next_eval <= env_steps:
                    next_eval += cfg.eval_every
            result.records.append(record)
            if writer:
                writer.write(record)
            progress.update(
                env_steps,
                {
                    "env_steps_per_s": record["env_steps_per_s"],
                    "updates_per_s": record["updates_per_s"],
                    "eval_return": (result.last_eval or {}).get("eval_return"),
                    "train_return": record["train_return"],
                    "alpha": record["alpha"],
                },
            )
    finally:
        progress.close()
        if writer:
            writer.close()
    mem = peak_memory_gb()
    if mem is not None:
        say(f"peak device memory {mem:.2f} GiB")
    result.state = state
    return result


def _eval_policy(cfg: Config, programs: loop.Programs):
    if cfg.eval_deterministic:
        return lambda params, ns, obs, key: programs.policy_mode(params, ns, obs)
    return programs.policy_sample


def run_eval(eval_fn: Any, state: Any, key: jax.Array) -> dict[str, float]:
    returns, lengths = eval_fn(state.learner.actor, state.obs_norm, key)
    return evaluate.summarize_returns(np.asarray(returns), np.asarray(lengths))


def main_error(msg: str, code: int) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return code
