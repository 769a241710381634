"""Batched-environment state, the VecEnv protocol, and the shared auto-reset step logic."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import flax
import jax
import jax.numpy as jnp

# A batched reset: per-env keys [N, 2] -> (physics, obs) of N fresh envs.
ResetFn = Callable[[jax.Array], tuple[Any, jax.Array]]

# Name of the vmap axis over independent seeds (the trainer's --num-seeds vmaps its programs
# over it). The auto-reset's branch decisions are taken over all seeds at once (see `anywhere`).
SEED_AXIS = "seeds"


def anywhere(flag: jax.Array) -> jax.Array:
    """jnp.any(flag), taken over every seed where a vmap over SEED_AXIS is in effect.

    A lax.cond whose predicate is batched by an outer vmap runs both branches and selects; one
    that is the same for all seeds stays a branch. That is cheaper, and MJX's Warp calls (a
    custom_vmap) can be batched inside a cond only in the second form. A branch taken for all
    seeds when one needs it is still exact here: the branches' results are selected per env.
    """
    flag = jnp.any(flag)
    try:
        return jax.lax.psum(flag.astype(jnp.int32), SEED_AXIS) > 0
    except NameError:  # no vmap over seeds around this call
        return flag


def env_keys(key: jax.Array, env_id: jax.Array) -> jax.Array:
    """[N] keys, env i's drawn from `key` and its global index alone: the same randomness
    whichever device (and in whichever slice of the batch) the env lives on."""
    return jax.vmap(jax.random.fold_in, (None, 0))(key, env_id)


def episode_keys(key: jax.Array, env_id: jax.Array, episode: jax.Array) -> jax.Array:
    """[N] keys for the start of episode `episode[i]` of env `env_id[i]`: a function of the two
    indices alone, so an initial state is the same whenever (and wherever) it is drawn."""
    per_env = env_keys(key, env_id)
    return jax.vmap(jax.random.fold_in)(per_env, episode)


@flax.struct.dataclass
class EnvState:
    """State of N environments stepped in lockstep; see field comments for semantics."""

    physics: Any  # batched simulator state, opaque to callers
    obs: jax.Array  # [N, obs_dim] observation to act on now (reset obs where the last step ended)
    next_obs: jax.Array  # [N, obs_dim] true observation reached by the last step, pre-auto-reset
    reward: jax.Array  # [N] f32
    terminated: jax.Array  # [N] bool, real termination
    truncated: jax.Array  # [N] bool, time limit hit without terminating
    nan: jax.Array  # [N] bool, physics went non-finite; transition must be masked out
    step_count: jax.Array  # [N] i32 steps in the current episode
    episode_return: jax.Array  # [N] f32 running return of the current episode
    done_return: jax.Array  # [N] f32 return of the episode that just ended (0 elsewhere)
    done_length: jax.Array  # [N] i32 length of the episode that just ended (0 elsewhere)
    env_id: jax.Array  # [N] i32 global index of each env (its randomness derives from it)
    episode: jax.Array  # [N] i32 index of each env's current episode (0 = the first)
    next_physics: Any  # [N] pre-drawn initial state of each env's next episode (the reset pool)
    next_obs_start: jax.Array  # [N, obs_dim] its observation
    next_fresh: jax.Array  # [N] bool: that state is drawn and not yet used (False: draw it)
    key: jax.Array  # constant PRNG key: episode k of env i starts from episode_keys(key, i, k)


@runtime_checkable
class VecEnv(Protocol):
    """A batched environment; reset/step are pure and jittable."""

    name: str
    obs_size: int
    action_size: int
    episode_length: int

    def reset(self, key: jax.Array, num_envs: int) -> EnvState: ...

    def step(self, state: EnvState, action: jax.Array) -> EnvState: ...


def strong(tree: Any, like: Any = None) -> Any:
    """Casts every leaf to a strongly-typed array (of `like`'s leaf dtypes if given).

    Weak types leak in from Python scalars (e.g. `reward = 1.0`) and would make a
    lax.scan carry change type between reset and step.
    """
    if like is None:
        return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.result_type(x)), tree)
    return jax.tree.map(lambda ref, x: jnp.asarray(x, dtype=ref.dtype), like, tree)


def select(mask: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Per-env jnp.where over two pytrees whose leaves all lead with the [N] batch axis."""

    def pick(a: jax.Array, b: jax.Array) -> jax.Array:
        m = mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)

    return jax.tree.map(pick, on_true, on_false)


def reset_batch(reset_fn: ResetFn, key: jax.Array, num_envs: int) -> EnvState:
    """The EnvState of `num_envs` fresh envs with global indices 0..num_envs-1, in episode 0's
    initial states. Their reset pool starts empty: the first step on which an env finishes
    draws episode 1's states (finish_step's redraw), so a reset holds one copy of the physics."""
    env_id = jnp.arange(num_envs, dtype=jnp.int32)
    zeros = jnp.zeros((num_envs,), jnp.int32)
    physics, obs = reset_fn(episode_keys(key, env_id, zeros))
    return initial_state(physics, obs, key, env_id)


def initial_state(physics: Any, obs: jax.Array, key: jax.Array, env_id: jax.Array) -> EnvState:
    """Wraps a freshly reset batch into an EnvState with step-compatible dtypes, its reset pool
    empty (every entry marked used, holding a copy of the current state), drawn when needed."""
    n = obs.shape[0]
    obs = jnp.asarray(obs, jnp.float32)
    zf = jnp.zeros((n,), jnp.float32)
    zb = jnp.zeros((n,), jnp.bool_)
    zi = jnp.zeros((n,), jnp.int32)
    return EnvState(
        physics=physics,
        obs=obs,
        next_obs=obs,
        reward=zf,
        terminated=zb,
        truncated=zb,
        nan=zb,
        step_count=zi,
        episode_return=zf,
        done_return=zf,
        done_length=zi,
        env_id=env_id.astype(jnp.int32),
        episode=zi,
        next_physics=physics,
        next_obs_start=obs,
        next_fresh=zb,
        key=key,
    )


def finish_step(
    state: EnvState,
    physics: Any,
    obs: jax.Array,
    reward: jax.Array,
    terminated: jax.Array,
    finite: jax.Array,
    reset_fn: ResetFn,
    episode_length: int,
) -> EnvState:
    """Books episode statistics and auto-resets finished envs after a raw batched step.

    `physics/obs/reward/terminated` are the raw post-step values, `finite` is [N] bool
    (False where the simulation blew up). The pre-reset observation survives as next_obs.

    Auto-reset from a pool: each env holds its next episode's initial state, drawn in advance.
    A finished env takes it; the pool is (re)drawn (one batched reset, for the used entries)
    only when an env finishes whose entry is used (at the first finish, then rarely), so a
    batched reset runs once per "wave" of finishing envs instead of at every step on which any
    env finishes. Every episode still starts from its own fresh draw: episode k of env i from
    episode_keys(key, i, k), whenever it is drawn.
    """
    nan = ~finite
    obs = jnp.asarray(obs, jnp.float32)
    # jnp.where does not propagate NaN from the unselected branch, so zeroing is safe.
    next_obs = jnp.where(nan[:, None], 0.0, obs).astype(jnp.float32)
    reward = jnp.where(nan, 0.0, reward).astype(jnp.float32)
    terminated = jnp.asarray(terminated, jnp.bool_) & ~nan
    step_count = state.step_count + 1
    truncated = (step_count >= episode_length) & ~terminated & ~nan
    ended = terminated | truncated
    done = ended | nan
    episode_return = state.episode_return + reward
    done_return = jnp.where(ended, episode_return, 0.0).astype(jnp.float32)
    done_length = jnp.where(ended, step_count, 0).astype(jnp.int32)

    pool = (state.next_physics, state.next_obs_start, state.next_fresh)

    def redraw() -> tuple[Any, jax.Array, jax.Array]:
        used = ~state.next_fresh
        drawn_physics, drawn_obs = reset_fn(
            episode_keys(state.key, state.env_id, state.episode + 1)
        )
        drawn_obs = jnp.asarray(drawn_obs, jnp.float32)
        return (
            select(used, drawn_physics, state.next_physics),
            jnp.where(used[:, None], drawn_obs, state.next_obs_start),
            jnp.ones_like(state.next_fresh),
        )

    # Redraw only when a finishing env would find its entry used, take entries only
    # when some env finished (of any seed: see `anywhere`).
    pool = jax.lax.cond(anywhere(done & ~state.next_fresh), redraw, lambda: pool)
    pool_physics, pool_obs, fresh = pool

    def take() -> tuple[Any, jax.Array]:
        return select(done, pool_physics, physics), jnp.where(done[:, None], pool_obs, next_obs)

    physics, obs_now = jax.lax.cond(anywhere(done), take, lambda: (physics, next_obs))

    return EnvState(
        physics=physics,
        obs=obs_now,
        next_obs=next_obs,
        reward=reward,
        terminated=terminated,
        truncated=truncated,
        nan=nan,
        step_count=jnp.where(done, 0, step_count).astype(jnp.int32),
        episode_return=jnp.where(done, 0.0, episode_return).astype(jnp.float32),
        done_return=done_return,
        done_length=done_length,
        env_id=state.env_id,
        episode=state.episode + done.astype(jnp.int32),
        next_physics=pool_physics,
        next_obs_start=pool_obs,
        next_fresh=fresh & ~done,
        key=state.key,
    )


def all_finite(*arrays: jax.Array) -> jax.Array:
    """[N] bool: every element of each [N, ...] array is finite for that env."""
    out = None
    for a in arrays:
        ok = jnp.isfinite(a).reshape(a.shape[0], -1).all(axis=1)
        out = ok if out is None else out & ok
    return out
