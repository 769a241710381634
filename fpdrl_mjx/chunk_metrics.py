"""What one chunk of the training loop reports: the envs' sums per vectorised step, their
reduction over the chunk beside the updates' metrics, and the actor's density diagnostics.

All of it runs inside the compiled chunk; `total` is the sum over the devices (a psum in the
shard_map body), so every figure is the global one.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from fpdrl_mjx.networks import Actor
from fpdrl_mjx.networks.base import row_keys
from fpdrl_mjx.networks.euler import mixed_orientation
from fpdrl_mjx.types import TrainState
from fpdrl_mjx.update import UPDATE_KEYS

Metrics = dict[str, jax.Array]
Total = Callable[[Any], Any]

DIAGNOSTIC_ROWS = 256  # states per device for the once-a-chunk `entropy_true`
DIAGNOSTIC_SALT = 0xD1A6  # folded into the state's key: the training stream is untouched
# `euler_fold_states`: the first FOLD_STATES of those states, FOLD_SAMPLES paths from each
FOLD_STATES, FOLD_SAMPLES = 16, 16


def env_sums(env_state: Any, num_envs: int, total: Total) -> Metrics:
    """One vectorised step's finished episodes (count, return and length sums), terminations,
    NaN resets and mean reward, over all devices' envs."""
    done = (env_state.terminated | env_state.truncated).astype(jnp.float32)
    return total(
        {
            "episodes": jnp.sum(done),
            "return_sum": jnp.sum(done * env_state.done_return),
            "length_sum": jnp.sum(done * env_state.done_length.astype(jnp.float32)),
            "terminations": jnp.sum(env_state.terminated.astype(jnp.float32)),
            "nan_resets": jnp.sum(env_state.nan.astype(jnp.float32)),
            "reward_mean": jnp.sum(env_state.reward) / num_envs,
        }
    )


def summarize(ms: Metrics) -> Metrics:
    """Reduce per-iteration metrics [T] to one value each for the chunk."""
    learned = ms["learned"]
    n_learn = jnp.sum(learned)
    # NaN, not 0, for a chunk without updates (before learning_starts): nothing was measured.
    out = {
        k: jnp.where(n_learn > 0, jnp.sum(ms[k] * learned) / jnp.maximum(n_learn, 1.0), jnp.nan)
        for k in UPDATE_KEYS
    }
    # A chunk is finite only if every update in it was (no averaging away of a NaN).
    out["finite"] = jnp.all(jnp.where(learned > 0, ms["finite"] > 0, True)).astype(jnp.float32)
    episodes = jnp.sum(ms["episodes"])
    out["episodes"] = episodes
    out["train_return"] = jnp.where(episodes > 0, jnp.sum(ms["return_sum"]) / episodes, jnp.nan)
    out["train_length"] = jnp.where(episodes > 0, jnp.sum(ms["length_sum"]) / episodes, jnp.nan)
    out["terminations"] = jnp.sum(ms["terminations"])
    out["nan_resets"] = jnp.sum(ms["nan_resets"])
    out["reward_mean"] = jnp.mean(ms["reward_mean"])
    out["learning_iters"] = n_learn
    return out


def density_diagnostics(
    actor: Actor, state: TrainState, normalize: Callable[[Any, jax.Array], jax.Array], total: Total
) -> Metrics:
    """At (up to) DIAGNOSTIC_ROWS of this device's envs' current states, normalised by
    `normalize(obs_norm, obs)`: `entropy_true`, -E log pi by the sampler's exact density (what
    `entropy`, the losses' estimate such as the flow's trace, would be if it were exact); where
    `sample`'s log-prob is an estimate, `entropy_estimate`, that estimate (`--trace`'s, which
    the critic's target takes even under `--actor-log-prob exact`) on the same samples; and for
    the flow `euler_folds`, the fraction of Euler steps with det(I + dt J) <= 0 (where a map
    folds, that density, which assumes a one-to-one map, is wrong), and `euler_fold_states`,
    the fraction of FOLD_STATES states whose FOLD_SAMPLES paths disagree in that sign at some
    step (`mixed_orientation`: that state's map folds; a map reversing orientation everywhere,
    a reflection, is one-to-one and flags all of its paths or none). From a key folded off the
    state's: the training stream is untouched. Empty for an actor without a density."""
    if not actor.has_density:
        return {}
    params = state.learner.actor
    obs = normalize(state.obs_norm, state.env.obs[:DIAGNOSTIC_ROWS])
    key = jax.random.fold_in(state.key, DIAGNOSTIC_SALT)
    folds: Metrics = {}
    n = obs.shape[0]
    rows = total(jnp.float32(n))
    if actor.sample_exact_folds is None:
        _, logp = actor.sample_exact(params, obs, key)
    else:
        states = obs[: min(FOLD_STATES, n)]
        repeated = jnp.repeat(states, FOLD_SAMPLES, axis=0)  # each state's rows consecutive
        # one call for both: the first n rows are entropy_true's samples (the row keys
        # sample_exact(params, obs, key) takes), the rest FOLD_SAMPLES fresh paths from each of
        # the first states
        keys = jnp.concatenate(
            [row_keys(key, n), row_keys(jax.random.fold_in(key, 1), repeated.shape[0])]
        )
        _, logp, folded = actor.sample_exact_folds(params, jnp.concatenate([obs, repeated]), keys)
        logp = logp[:n]
        folds["euler_folds"] = total(jnp.sum(jnp.mean(folded[:, :n], axis=0))) / rows
        mixed = mixed_orientation(folded[:, n:], FOLD_SAMPLES)
        folds["euler_fold_states"] = total(jnp.sum(mixed)) / total(jnp.float32(states.shape[0]))
    out = {"entropy_true": total(jnp.sum(logp)) / -rows}
    if not actor.exact_log_prob:
        _, est = actor.sample(params, obs, key)
        out["entropy_estimate"] = total(jnp.sum(est)) / -rows
    return {**out, **folds}
