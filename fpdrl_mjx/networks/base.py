"""What every actor shares: the `Actor` interface, `Params`, per-row keys and the tanh squash."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

Params = Any  # a Flax variable dict ({"params": ...}); any pytree of arrays works for the API.

_LOG_2PI = math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)


class Actor(NamedTuple):
    """Common actor interface used by the trainer; every actor module returns one of these."""

    # (key, obs[B, obs_dim]) -> params
    init: Callable[[jax.Array, jax.Array], Params]
    # (params, obs[B, obs_dim], key) -> (action[B, d] in (-1, 1), log_prob[B]); reparameterised,
    # so both outputs are differentiable w.r.t. params. `key` is one key or per-row keys [B, 2]:
    # row i's noise comes from its own key alone (see `row_keys`).
    sample: Callable[[Params, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]
    # (params, obs[B, obs_dim]) -> deterministic action[B, d] for evaluation
    mode: Callable[[Params, jax.Array], jax.Array]
    # Like `sample` (the same actions for the same key), but log_prob is always the exact density
    # of the sampler, whatever estimate `sample` uses: the flow's per-step log|det(I + dt J)|.
    # A diagnostic (the trainer logs its entropy as `entropy_true`), not used by the losses.
    sample_exact: Callable[[Params, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]
    # Whether `sample`'s log_prob already is that exact density (Gaussian; flow with "logdet"),
    # not an estimate of it (the flow's trace modes).
    exact_log_prob: bool
    # (params, obs[B, obs_dim], key) -> `sample_exact`'s (action, log_prob) and [K, B] bool: for
    # each of the K steps of that path, whether its map may not be one-to-one there (the flow's
    # Euler steps with det(I + dt J) <= 0, from the same determinants); None: none can fold.
    sample_exact_folds: (
        Callable[[Params, jax.Array, jax.Array], tuple[jax.Array, jax.Array, jax.Array]] | None
    ) = None
    # Whether the policy has a density at all (False: a deterministic or diffusion actor, whose
    # log_prob outputs are zeros that no loss reads; no `entropy_true` is logged for it).
    has_density: bool = True


def row_keys(key: jax.Array, batch: int) -> jax.Array:
    """Per-row keys [batch, 2]: `key` itself if it already is that, else split from it.

    Drawing each row's noise from its own key makes a sample independent of how the batch is
    laid out: rows split across devices draw exactly what the whole batch would.
    """
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    if key.ndim == (1 if typed else 2):
        if key.shape[0] != batch:
            raise ValueError(f"got {key.shape[0]} row keys for a batch of {batch}")
        return key
    return jax.random.split(key, batch)


def standard_normal_logpdf(x: jax.Array) -> jax.Array:
    """log N(x; 0, I) summed over the last axis: x[..., d] -> [...]."""
    d = x.shape[-1]
    return -0.5 * jnp.sum(jnp.square(x), axis=-1) - 0.5 * d * _LOG_2PI


def tanh_log_det(u: jax.Array) -> jax.Array:
    """sum_j log(1 - tanh(u_j)^2) over the last axis, stably: u[..., d] -> [...].

    Uses log(1 - tanh(x)^2) = 2 * (log 2 - x - softplus(-2x)); the naive form is -inf once
    tanh(u) rounds to 1 in float32 (|u| > ~9), which would poison SAC's entropy term.
    """
    return jnp.sum(2.0 * (_LOG_2 - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def tanh_squash(u: jax.Array, logp_u: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Squash pre-tanh u[..., d] with density logp_u[...] -> (action[..., d], log_prob[...])."""
    return jnp.tanh(u), logp_u - tanh_log_det(u)
