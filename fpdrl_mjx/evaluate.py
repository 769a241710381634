"""Evaluation episodes on fresh envs (one compiled scan), and the paper's reporting protocol."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fpdrl_mjx.types import NormState


def make_evaluate(
    env: Any,
    num_episodes: int,
    policy: Callable[[Any, NormState, jax.Array, jax.Array], jax.Array],
) -> Callable[[Any, NormState, jax.Array], tuple[jax.Array, jax.Array]]:
    """A jitted fn (actor_params, obs_norm, key) -> (returns [E], lengths [E]) of E episodes.

    `policy(actor_params, obs_norm, obs, key) -> action`. All E episodes run in parallel for
    `env.episode_length` steps; each env's first finished episode is the one reported (every env
    finishes one, since the time limit truncates at episode_length).
    """

    def run(actor_params: Any, ns: NormState, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        k_reset, k_act = jax.random.split(key)
        state = env.reset(k_reset, num_episodes)
        zeros = jnp.zeros((num_episodes,), jnp.float32)
        carry0 = (state, jnp.zeros((num_episodes,), bool), zeros, zeros)

        def step(carry, k):
            state, *record = carry
            state = env.step(state, policy(actor_params, ns, state.obs, k))
            return (state, *first_episode(state, *record)), None

        keys = jax.random.split(k_act, env.episode_length)
        (_, _, ret, length), _ = jax.lax.scan(step, carry0, keys)
        return ret, length

    return jax.jit(run)


def first_episode(
    state: Any, finished: jax.Array, ret: jax.Array, length: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(finished, return, length) of each env's first episode, after the step that gave `state`:
    an episode that ends now is recorded, the later ones are not."""
    done = (state.terminated | state.truncated | state.nan) & ~finished
    ret = jnp.where(done, state.done_return, ret)
    length = jnp.where(done, state.done_length.astype(jnp.float32), length)
    return finished | done, ret, length


def summarize_returns(returns: np.ndarray, lengths: np.ndarray) -> dict[str, float]:
    r, n = np.asarray(returns, np.float64), np.asarray(lengths, np.float64)
    return {
        "eval_return": float(r.mean()),
        "eval_return_std": float(r.std()),
        "eval_return_min": float(r.min()),
        "eval_return_max": float(r.max()),
        "eval_length": float(n.mean()),
        "eval_episodes": int(r.size),
    }
