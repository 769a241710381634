"""Set up once: the checked config, its env, programs, Hyper and keys, for every command.

Training, `--compile-only` and `--eval-only` all start from `setup(cfg, control)`: the one
call of `config.validate` and the one resolution of the machine-dependent choices ('auto'
physics), so the three commands build the very same programs for the same config.
"""

from __future__ import annotations

import contextlib
import dataclasses
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

import envs
from envs.base import SEED_AXIS
from fpdrl_mjx import evaluate, loop, parallel, sweep
from fpdrl_mjx.config import Config, ConfigError, RunControl
from fpdrl_mjx.update import Hyper
from fpdrl_mjx.validate import validate

INIT_COMPILER_OPTIONS = {"xla_gpu_autotune_level": 0}


@dataclass(frozen=True)
class Setup:
    """What a command needs, made once. `cfg` has its 'auto' choices made (what config.json
    records); `auto_warp` says that 'auto' physics chose MuJoCo Warp on this machine."""

    cfg: Config
    env: Any
    programs: loop.Programs
    hyper: Hyper  # on the mesh, replicated
    auto_warp: bool

    def init_args(self) -> tuple[jax.Array, Any]:
        """The init program's arguments: the init key, replicated on the mesh, and the hyper."""
        key = jax.device_put(init_key(self.cfg), parallel.replicated(self.programs.mesh))
        return key, self.hyper

    def compile_init(self) -> Any:
        """The init program, compiled without XLA's GPU autotuning: it runs once, so its kernels
        are not worth timing, and a fresh run compiles train_chunk beside it (`compiling`), whose
        own autotuning would share the device with init's (no effect off GPUs)."""
        lowered = self.programs.init.lower(*self.init_args())
        return lowered.compile(compiler_options=INIT_COMPILER_OPTIONS)

    def init_state(self) -> Any:
        """A fresh state, laid out on the mesh like a restored one, so that a fresh run and its
        resume compile the very same train_chunk (and eval) programs."""
        return self.compile_init()(*self.init_args())


def setup(cfg: Config, control: RunControl | None = None) -> Setup:
    """Refuse a bad config (ConfigError), make its 'auto' choices, build its env and programs."""
    visible = len(jax.devices())
    requested = cfg.num_devices
    # An impossible count is refused by validate itself; check the rest against 1 device then.
    n = visible if requested is None else (requested if 1 <= requested <= visible else 1)
    validate(cfg, envs.names(), num_devices=n, visible_devices=visible, control=control)
    try:
        physics = envs.resolve_physics(cfg.env, cfg.physics, jax.default_backend())
    except ValueError as e:
        raise ConfigError(f"--physics: {e}") from None
    auto_warp = cfg.physics == "auto" and physics == "warp"
    cfg = dataclasses.replace(cfg, physics=physics)
    with auto_warp_note(auto_warp):
        env = make_env(cfg)
        programs = loop.build(cfg, env)
    hyper = jax.device_put(loop.hyper_for(cfg, env.action_size), parallel.replicated(programs.mesh))
    s = Setup(cfg=cfg, env=env, programs=programs, hyper=hyper, auto_warp=auto_warp)
    check_memory(s)
    return s


def check_memory(s: Setup) -> None:
    """Refuse, before anything is allocated, a run whose training state alone cannot fit in a
    device's memory (the state grows with the members: sweep variants x seeds). Only where the
    backend reports its memory (GPUs)."""
    limit = (jax.devices()[0].memory_stats() or {}).get("bytes_limit")
    if not limit:
        return
    devices = s.programs.mesh.size
    per_device = 0.0
    for spec, leaf in zip(
        jax.tree.leaves(s.programs.state_sharding),
        jax.tree.leaves(s.programs.abstract_state),
        strict=True,
    ):
        split = any(p is not None for p in spec.spec)
        per_device += leaf.size * leaf.dtype.itemsize / (devices if split else 1)
    if per_device > 0.9 * limit:
        m = s.cfg.num_members()
        raise ConfigError(
            f"--num-envs: the training state of {m} member(s) (sweep variants x seeds) needs "
            f"{per_device / 2**30:.1f} GiB a device, more than the {limit / 2**30:.1f} GiB it has; "
            "sweep fewer variants or seeds, or lower --buffer-size or --num-envs"
        )


@contextlib.contextmanager
def auto_warp_note(active: bool) -> Iterator[None]:
    """Where 'auto' physics took the Warp kernels, an error escaping this block says how to run
    without them."""
    try:
        yield
    except Exception as e:
        if active:
            e.add_note(
                "note: --physics auto chose MuJoCo Warp on this GPU; "
                "--physics jax runs MJX's JAX code instead"
            )
        raise


def make_env(cfg: Config) -> Any:
    """The task, on the physics `cfg` names (already resolved: 'jax' or 'warp')."""
    if cfg.physics == "jax":
        return envs.make(cfg.env, episode_length=cfg.episode_length)
    # Warp sizes its shared contact buffer for the most envs one call steps: a device's share
    # of the training envs (with --eval-beside's eval rows), or the eval envs, times the members
    # vmapped together.
    per_device = cfg.num_envs // parallel.resolve_num_devices(cfg.num_devices)
    beside_rows = cfg.eval_slots() * cfg.eval_episodes
    worlds = max(per_device + beside_rows, cfg.eval_episodes, 1) * cfg.num_members()
    return envs.make(cfg.env, episode_length=cfg.episode_length, physics=cfg.physics, worlds=worlds)


def chunk_lengths(cfg: Config, start_iters: int) -> list[int]:
    """The distinct chunk lengths (in vectorised steps) of a run from `start_iters` on: the
    full chunk, then the last one's where the run ends inside a chunk (one program each)."""
    left = cfg.total_iters() - start_iters
    full = cfg.iters_per_chunk()
    tail = left % full
    return ([full] if left >= full else []) + ([tail] if tail else [])


def member_seeds(cfg: Config) -> list[int]:
    """Each member's seed, in the state's member order (variant-major)."""
    return [seed for _, _, seed in sweep.members(cfg)]


def init_key(cfg: Config) -> jax.Array:
    """The init key [2] (or [M, 2] with several members: member m's equals its single run's)."""
    keys = [jax.random.split(jax.random.PRNGKey(s))[0] for s in member_seeds(cfg)]
    return keys[0] if len(keys) == 1 else jax.numpy.stack(keys)


def eval_key(cfg: Config, env_steps: int) -> jax.Array:
    """The evaluation key at `env_steps`: the same in a run, its resume and --eval-only."""
    keys = [
        jax.random.fold_in(jax.random.split(jax.random.PRNGKey(s))[1], env_steps)
        for s in member_seeds(cfg)
    ]
    return keys[0] if len(keys) == 1 else jax.numpy.stack(keys)


def make_eval_fn(s: Setup) -> Any:
    """(actor params, obs norm, key) -> (returns, lengths) of cfg.eval_episodes episodes (per
    member: [M, E] with several members)."""
    cfg, programs = s.cfg, s.programs
    if cfg.eval_deterministic:
        policy = lambda params, ns, obs, key: programs.policy_mode(params, ns, obs)
    else:
        policy = programs.policy_sample
    fn = evaluate.make_evaluate(s.env, max(cfg.eval_episodes, 1), policy)
    return fn if cfg.num_members() == 1 else jax.jit(jax.vmap(fn, axis_name=SEED_AXIS))


def per_member(cfg: Config, tree: dict[str, Any]) -> list[dict[str, Any]]:
    """Host dicts of scalars, one per member (leaves [M] with several members)."""
    host = jax.device_get(tree)
    n = cfg.num_members()
    if n == 1:
        return [{k: float(v) for k, v in host.items()}]
    return [{k: float(v[i]) for k, v in host.items()} for i in range(n)]


def run_eval(cfg: Config, eval_fn: Any, policy: Any, key: jax.Array) -> list[dict[str, float]]:
    """Eval summaries, one per member, of `policy`: (the actor's params, the obs normaliser)."""
    return eval_summaries(cfg, *jax.device_get(eval_fn(*policy, key)))


def eval_summaries(cfg: Config, returns: Any, lengths: Any) -> list[dict[str, float]]:
    """Eval summaries, one per member, of an eval's episodes ([E], or [M, E] per member)."""
    if cfg.num_members() == 1:
        return [evaluate.summarize_returns(returns, lengths)]
    return [evaluate.summarize_returns(r, n) for r, n in zip(returns, lengths, strict=True)]


def mean_of(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-key mean over members (for the progress line)."""
    keys = [k for k, v in records[0].items() if isinstance(v, (int, float))]
    with warnings.catch_warnings():  # all-NaN keys (no episode ended yet) stay NaN quietly
        warnings.simplefilter("ignore", RuntimeWarning)
        return {k: float(np.nanmean([r.get(k, np.nan) for r in records])) for k in keys}


def describe_devices(used: int | None = None) -> str:
    devs = jax.devices()
    names = ", ".join(sorted({d.device_kind for d in devs}))
    n = f"{len(devs)}" if used in (None, len(devs)) else f"{used} of {len(devs)}"
    hosts = f", {jax.process_count()} hosts" if jax.process_count() > 1 else ""
    return f"JAX {jax.__version__} backend={jax.default_backend()} devices={n} ({names}{hosts})"
