"""Build everything, run compiled chunks, and between them log, evaluate and checkpoint."""

from __future__ import annotations

import dataclasses
import json
import signal
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import numpy as np

import envs
from envs.base import SEED_AXIS
from fpdrl_mjx import __version__, evaluate, loop, parallel
from fpdrl_mjx.checkpoint import Checkpointer
from fpdrl_mjx.config import Config, ConfigError, validate
from fpdrl_mjx.logger import MetricsWriter, Progress, log_line

# Metrics that measure time, not learning: they differ between otherwise identical runs.
TIMING_KEYS = (
    "wall_time_s", "env_steps_per_s", "updates_per_s", "eval_time_s", "compile_s", "peak_memory_gb",
)  # fmt: skip


class Diverged(RuntimeError):
    """Training produced a non-finite loss or gradient (exit status 3)."""


@dataclass
class Result:
    """What a finished run hands back (for tests, benchmarks and the CLI)."""

    state: Any
    run_dir: Path
    records: list[dict[str, Any]] = field(default_factory=list)
    compile_s: float = 0.0
    last_eval: dict[str, float] | None = None
    interrupted: bool = False


def default_run_dir(cfg: Config) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{cfg.env}-{cfg.actor}-{cfg.critic}-{cfg.seed}-{stamp}"


def describe_devices(used: int | None = None) -> str:
    devs = jax.devices()
    names = ", ".join(sorted({d.device_kind for d in devs}))
    n = f"{len(devs)}" if used in (None, len(devs)) else f"{used} of {len(devs)}"
    hosts = f", {jax.process_count()} hosts" if jax.process_count() > 1 else ""
    return f"JAX {jax.__version__} backend={jax.default_backend()} devices={n} ({names}{hosts})"


def peak_memory_gb() -> float | None:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**30


def resolved(cfg: Config) -> Config:
    """cfg with 'auto' choices made for this machine (what config.json records)."""
    try:
        physics = envs.resolve_physics(cfg.env, cfg.physics, jax.default_backend())
    except ValueError as e:
        raise ConfigError(f"--physics: {e}") from None
    return dataclasses.replace(cfg, physics=physics)


def make_env(cfg: Config) -> Any:
    physics = resolved(cfg).physics
    if physics == "jax":
        return envs.make(cfg.env, episode_length=cfg.episode_length)
    # Warp sizes its shared contact buffer for the most envs one call steps: a device's share
    # of the training envs, or the eval envs, times the seeds vmapped together.
    per_device = cfg.num_envs // parallel.resolve_num_devices(cfg.num_devices)
    worlds = max(per_device, cfg.eval_episodes, 1) * cfg.num_seeds
    return envs.make(cfg.env, episode_length=cfg.episode_length, physics=physics, worlds=worlds)


def check(cfg: Config) -> Config:
    """Refuses a bad config with a ConfigError; returns it with its 'auto' choices made."""
    visible = len(jax.devices())
    requested = cfg.num_devices
    # An impossible count is refused by validate itself; check the rest against 1 device then.
    n = visible if requested is None else (requested if 1 <= requested <= visible else 1)
    validate(cfg, envs.names(), num_devices=n, visible_devices=visible)
    return resolved(cfg)


def seeds(cfg: Config) -> list[int]:
    return [cfg.seed + i for i in range(cfg.num_seeds)]


def init_key(cfg: Config) -> jax.Array:
    """The init key [2] (or [S, 2] with several seeds: seed i's equals its single-seed run's)."""
    keys = [jax.random.split(jax.random.PRNGKey(s))[0] for s in seeds(cfg)]
    return keys[0] if cfg.num_seeds == 1 else jax.numpy.stack(keys)


def eval_key(cfg: Config, env_steps: int) -> jax.Array:
    """The evaluation key at `env_steps`: the same in a run, its resume and --eval-only."""
    keys = [
        jax.random.fold_in(jax.random.split(jax.random.PRNGKey(s))[1], env_steps)
        for s in seeds(cfg)
    ]
    return keys[0] if cfg.num_seeds == 1 else jax.numpy.stack(keys)


def per_seed(cfg: Config, tree: dict[str, Any]) -> list[dict[str, Any]]:
    """Host dicts of scalars, one per seed (leaves [S] with several seeds)."""
    host = jax.device_get(tree)
    if cfg.num_seeds == 1:
        return [{k: float(v) for k, v in host.items()}]
    return [{k: float(v[i]) for k, v in host.items()} for i in range(cfg.num_seeds)]


def make_eval_fn(cfg: Config, env: Any, programs: loop.Programs) -> Any:
    fn = evaluate.make_evaluate(env, max(cfg.eval_episodes, 1), eval_policy(cfg, programs))
    return fn if cfg.num_seeds == 1 else jax.jit(jax.vmap(fn, axis_name=SEED_AXIS))


ENTROPY_GAP_NATS = 5.0  # the gap between `entropy` and `entropy_true` that gets a note


def entropy_gap_note(record: dict[str, Any]) -> str | None:
    """A one-line note when the entropy the losses use and the sampler's true entropy (both in a
    chunk's record) differ by more than ENTROPY_GAP_NATS, else None. The temperature follows the
    former, so such a gap means it no longer holds the policy's real entropy (README: "A note on
    the flow's log-probability")."""
    h, h_true = record.get("entropy"), record.get("entropy_true")
    if h is None or h_true is None or not (np.isfinite(h) and np.isfinite(h_true)):
        return None
    if abs(h - h_true) <= ENTROPY_GAP_NATS:
        return None
    side = "above" if h > h_true else "below"
    return (
        f"note: the entropy the losses use ({h:.1f} nats) is {abs(h - h_true):.1f} nats {side} the "
        f"policy's true entropy ({h_true:.1f}); the temperature follows the former, --trace logdet "
        "makes them one (README: a note on the flow's log-probability)"
    )


def next_multiple(every: int, after: int) -> int | None:
    return None if every <= 0 else (after // every + 1) * every


class StopFlag:
    """SIGINT/SIGTERM set a flag; the loop finishes its chunk, saves and exits cleanly."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> StopFlag:
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[s] = signal.signal(s, self._handle)
            except ValueError:  # not the main thread: signals stay with their owner
                pass
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.signal = signum

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def train(cfg: Config, *, quiet: bool = False, stop_after_chunks: int | None = None) -> Result:
    """Train according to `cfg` (resuming `cfg.restore` if set); returns the final state.

    `stop_after_chunks` stops (with a checkpoint) after that many chunks of this call, as a
    signal would: used by the resume tests.
    """
    cfg = check(cfg)
    resuming = cfg.restore is not None
    primary = jax.process_index() == 0  # of several hosts, one logs; all take part in the rest
    quiet = quiet or not primary
    # Absolute: Orbax refuses relative checkpoint paths (the default runs/... is relative).
    run_dir = Path(cfg.restore if resuming else (cfg.run_dir or default_run_dir(cfg))).absolute()
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        if primary:
            (run_dir / "config.json").write_text(
                json.dumps({**cfg.to_dict(), "version": __version__}, indent=2)
            )
    except OSError as e:
        raise ConfigError(f"--run-dir: cannot write to {run_dir} ({e.strerror})") from None
    say = (lambda msg: None) if quiet else log_line
    say(describe_devices(parallel.resolve_num_devices(cfg.num_devices)))
    if jax.default_backend() == "cpu" and cfg.num_envs > 256:
        say(
            f"warning: --num-envs {cfg.num_envs} on CPU is a GPU workload; for a smoke run try "
            "--preset smoke (--num-envs 8 --batch-size 64 --total-steps 4000); "
            "for CUDA: pip install -e '.[cuda]'"
        )

    env = make_env(cfg)
    programs = loop.build(cfg, env)
    k_init = init_key(cfg)
    ckpt = Checkpointer(run_dir, keep=cfg.keep_checkpoints, save_buffer=cfg.checkpoint_buffer)
    t0 = time.perf_counter()
    if resuming:
        try:
            state = ckpt.restore(abstract_state(programs, k_init), cfg.checkpoint_step)
        except BaseException:
            ckpt.close()  # else Orbax's threads outlive the failed resume
            raise
    else:
        # Laid out on the mesh like a restored state, so that a fresh run and its resume
        # compile the very same train_chunk (and eval) programs.
        state = programs.init(jax.device_put(k_init, parallel.replicated(programs.mesh)))
    chunk_fn = programs.train_chunk.lower(state).compile()
    compile_s = time.perf_counter() - t0
    eval_fn = make_eval_fn(cfg, env, programs)

    start = int(np.max(state.env_steps))
    result = Result(state=None, run_dir=run_dir, compile_s=compile_s)
    writer = (
        MetricsWriter(run_dir, resume=resuming, resume_step=start if resuming else None)
        if primary
        else _NoWriter()
    )
    total = cfg.num_chunks() * cfg.steps_per_chunk()
    progress = Progress(
        total,
        start_steps=start,
        enabled=not quiet,
        # --max-minutes counts from t0 (init + compile included); this much of it is left.
        time_limit_s=None if cfg.max_minutes is None else 60 * cfg.max_minutes - compile_s,
    )
    progress.compile_done(compile_s)
    say(
        f"{cfg.env} ({cfg.physics} physics): obs {env.obs_size}, act {env.action_size} | "
        f"{cfg.actor} actor + {cfg.critic} "
        f"critic | {cfg.num_envs} envs x {cfg.iters_per_chunk()} steps a chunk | "
        + (f"resumed at step {start} | " if resuming else "")
        + f"run dir {run_dir}"
    )
    # wall_time_s counts from the start of init/restore + compile (what a user waits for, and
    # how Brax's progress times count); a resumed run continues its clock.
    wall0 = t0 - (_last_wall_time(run_dir, start) if resuming else 0.0)
    next_eval = next_multiple(cfg.eval_every, start)
    next_ckpt = next_multiple(cfg.checkpoint_every, start)
    env_steps = start
    chunks_done = 0
    # Only an estimated log pi (the flow's trace modes) can part from the true one; an exact one
    # differs from entropy_true only by where the states come from.
    traced_logp = not programs.actor.exact_log_prob
    gap_noted = False
    try:
        with StopFlag() as stop:
            for _ in range(start // cfg.steps_per_chunk(), cfg.num_chunks()):
                t = time.perf_counter()
                state, metrics = chunk_fn(state)
                ms = per_seed(cfg, metrics)  # the one host sync of a chunk
                dt = time.perf_counter() - t
                env_steps = int(np.max(state.env_steps))
                chunks_done += 1
                for seed, m in zip(seeds(cfg), ms, strict=True):
                    if m["finite"] < 1.0:
                        bad = [k for k in loop.UPDATE_KEYS if not np.isfinite(m.get(k, 0.0))]
                        raise Diverged(
                            f"training diverged: non-finite {', '.join(bad) or 'gradient'} in "
                            f"the chunk ending at env step {env_steps}"
                            + (f" (seed {seed})" if cfg.num_seeds > 1 else "")
                            + "; the last checkpoint is kept"
                        )
                mem = peak_memory_gb()
                records: list[dict[str, Any]] = [
                    {
                        "env_steps": env_steps,
                        **({"seed": seed} if cfg.num_seeds > 1 else {}),
                        "wall_time_s": time.perf_counter() - wall0,
                        "env_steps_per_s": cfg.steps_per_chunk() * cfg.num_seeds / dt,
                        "updates_per_s": m["learning_iters"] * cfg.updates_per_step / dt,
                        "compile_s": compile_s,  # of this process's train_chunk
                        **({} if mem is None else {"peak_memory_gb": mem}),  # device 0, so far
                        **{k: v for k, v in m.items() if k != "learning_iters"},
                    }
                    for seed, m in zip(seeds(cfg), ms, strict=True)
                ]
                out_of_time = cfg.max_minutes is not None and (
                    time.perf_counter() - t0 > 60 * cfg.max_minutes
                )
                last = env_steps >= total or out_of_time
                stopping = stop.signal is not None or chunks_done == stop_after_chunks
                due = last or (next_eval is not None and env_steps >= next_eval)
                if due and cfg.eval_episodes > 0:
                    t_eval = time.perf_counter()
                    evs = run_eval(cfg, eval_fn, state, eval_key(cfg, env_steps))
                    eval_s = time.perf_counter() - t_eval  # paid between chunks, not in dt
                    for record, ev in zip(records, evs, strict=True):
                        record.update(ev, eval_time_s=eval_s)
                    result.last_eval = evs[0] if cfg.num_seeds == 1 else mean_of(evs)
                    next_eval = next_multiple(cfg.eval_every, env_steps)
                for record in records:
                    result.records.append(record)
                    writer.write(record)
                shown = records[0] if cfg.num_seeds == 1 else mean_of(records)
                progress.update(
                    env_steps,
                    {
                        "env_steps_per_s": shown["env_steps_per_s"],
                        "updates_per_s": shown["updates_per_s"],
                        "eval_return": shown.get("eval_return"),
                        "train_return": shown["train_return"],
                        "alpha": shown["alpha"],
                    },
                )
                note = entropy_gap_note(shown) if traced_logp and not gap_noted else None
                if note is not None:  # once a run: the per-chunk numbers are in metrics.jsonl
                    progress.log_line(note)
                    gap_noted = True
                if last or stopping or (next_ckpt is not None and env_steps >= next_ckpt):
                    ckpt.save(env_steps, state, config=cfg.to_dict())
                    next_ckpt = next_multiple(cfg.checkpoint_every, env_steps)
                if stopping or out_of_time:
                    result.interrupted = True
                    break
        ckpt.wait()
    finally:
        progress.close()
        writer.close()
        ckpt.close()
    if result.interrupted:
        say(f"stopped at env step {env_steps}; resume with: python run.py --restore {run_dir}")
    mem = peak_memory_gb()
    if mem is not None:
        say(f"peak device memory {mem:.2f} GiB")
    if primary and any("eval_return" in r for r in result.records):
        from fpdrl_mjx.plot import plot_runs

        plot_runs([run_dir], run_dir / "curves.png")
    result.state = state
    return result


class _NoWriter:
    """The metrics writer of a non-primary host: writes nothing."""

    def write(self, record: dict[str, Any]) -> None:
        pass

    def close(self) -> None:
        pass


def compile_only(cfg: Config) -> dict[str, Any]:
    """--compile-only: compile this config's train_chunk and eval programs (into JAX's
    persistent compilation cache, which the caller has pointed somewhere) and return their
    compile times; no run dir, and no device memory for the state (the programs are lowered for
    its shapes and layout, which a fresh run and a resume also have: the same programs)."""
    cfg = check(cfg)
    env = make_env(cfg)
    programs = loop.build(cfg, env)
    state = abstract_state(programs, init_key(cfg))
    t = time.perf_counter()
    programs.train_chunk.lower(state).compile()
    out: dict[str, Any] = {"train_chunk_s": time.perf_counter() - t}
    if cfg.eval_episodes > 0:
        t = time.perf_counter()
        eval_fn = make_eval_fn(cfg, env, programs)
        eval_fn.lower(state.learner.actor, state.obs_norm, eval_key(cfg, 0)).compile()
        out["eval_s"] = time.perf_counter() - t
    return out


def abstract_state(programs: loop.Programs, k_init: jax.Array) -> Any:
    """The TrainState's shapes with this run's mesh layout: a restore target (a checkpoint
    written on N devices restores onto this run's M)."""
    shapes = jax.eval_shape(programs.init, k_init)
    return jax.tree.map(
        lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh),
        shapes,
        programs.state_sharding,
    )


def _last_wall_time(run_dir: Path, step: int) -> float:
    """Wall-clock of the resumed run at `step`, so the curve against time continues."""
    from fpdrl_mjx.logger import read_metrics

    try:
        recs = [r for r in read_metrics(run_dir) if r.get("env_steps", 0) <= step]
    except OSError:
        return 0.0
    return float(recs[-1].get("wall_time_s") or 0.0) if recs else 0.0


def eval_policy(cfg: Config, programs: loop.Programs):
    if cfg.eval_deterministic:
        return lambda params, ns, obs, key: programs.policy_mode(params, ns, obs)
    return programs.policy_sample


def run_eval(cfg: Config, eval_fn: Any, state: Any, key: jax.Array) -> list[dict[str, float]]:
    """Eval summaries, one per seed."""
    returns, lengths = jax.device_get(eval_fn(state.learner.actor, state.obs_norm, key))
    if cfg.num_seeds == 1:
        return [evaluate.summarize_returns(returns, lengths)]
    return [evaluate.summarize_returns(r, n) for r, n in zip(returns, lengths, strict=True)]


def mean_of(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-key mean over seeds (for the progress line)."""
    keys = [k for k, v in records[0].items() if isinstance(v, (int, float))]
    with warnings.catch_warnings():  # all-NaN keys (no episode ended yet) stay NaN quietly
        warnings.simplefilter("ignore", RuntimeWarning)
        return {k: float(np.nanmean([r.get(k, np.nan) for r in records])) for k in keys}


def evaluate_checkpoint(cfg: Config) -> dict[str, Any]:
    """--eval-only: restore the policy of `cfg.restore` and run episodes on fresh envs.

    The restore target is built from the saved config, so a GPU checkpoint restores on a CPU.
    With the run's own episode count and seed it reproduces the eval logged at that step.
    """
    cfg = check(cfg)
    run_dir = Path(cfg.restore)
    episodes = cfg.episodes or cfg.eval_episodes or 10
    eval_cfg = dataclasses.replace(cfg, eval_episodes=episodes)
    env = make_env(eval_cfg)
    programs = loop.build(cfg, env)
    with Checkpointer(run_dir, keep=cfg.keep_checkpoints, create=False) as ckpt:
        state = ckpt.restore(abstract_state(programs, init_key(cfg)), cfg.checkpoint_step)
    steps = int(np.max(state.env_steps))
    eval_fn = make_eval_fn(eval_cfg, env, programs)
    returns, lengths = jax.device_get(
        eval_fn(state.learner.actor, state.obs_norm, eval_key(cfg, steps))
    )
    out: dict[str, Any] = {"env": cfg.env, "checkpoint_step": steps}
    out.update(evaluate.summarize_returns(returns.ravel(), lengths.ravel()))  # all episodes
    if cfg.num_seeds > 1:
        out["seeds"] = [
            {"seed": s, **evaluate.summarize_returns(r, n)}
            for s, r, n in zip(seeds(cfg), returns, lengths, strict=True)
        ]
    if cfg.video:
        from fpdrl_mjx.video import render_episode

        first = (lambda x: x) if cfg.num_seeds == 1 else (lambda x: jax.tree.map(lambda y: y[0], x))
        params, ns = first(state.learner.actor), first(state.obs_norm)
        frames = render_episode(
            env,
            lambda obs, key: programs.policy_mode(params, ns, obs),
            first(eval_key(cfg, steps)),
            out=Path(cfg.video),
        )
        out["video"] = cfg.video
        out["video_frames"] = frames
    return out
