"""Running observation normalisation (parallel Welford update of mean and variance)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fpdrl_mjx.types import NormState

CLIP = 10.0  # normalised observations beyond +-10 std are clipped, as Brax and SB3 do


def init(obs_dim: int) -> NormState:
    return NormState(
        mean=jnp.zeros((obs_dim,), jnp.float32),
        var=jnp.ones((obs_dim,), jnp.float32),
        count=jnp.zeros((), jnp.float32),
    )


def update(
    ns: NormState,
    obs: jax.Array,
    weight: jax.Array | None = None,
    axis_name: str | None = None,
) -> NormState:
    """Fold a batch obs [N, obs_dim] (rows weighted 0/1 by `weight` [N]) into the statistics.

    With `axis_name` (inside shard_map), the batch is the union of every device's rows along
    that axis: the sums are all-reduced, so every device folds in the same global moments.
    """
    total = (lambda x: x) if axis_name is None else (lambda x: jax.lax.psum(x, axis_name))
    w = jnp.ones(obs.shape[:1], jnp.float32) if weight is None else weight.astype(jnp.float32)
    n_b = total(jnp.sum(w))
    safe_n = jnp.maximum(n_b, 1.0)
    mean_b = total(jnp.sum(w[:, None] * obs, axis=0)) / safe_n
    var_b = total(jnp.sum(w[:, None] * jnp.square(obs - mean_b), axis=0)) / safe_n
    n = ns.count + n_b
    safe_tot = jnp.maximum(n, 1.0)
    delta = mean_b - ns.mean
    mean = ns.mean + delta * n_b / safe_tot
    # Chan et al.: M2 = M2_a + M2_b + delta^2 n_a n_b / n; var starts at 1 but has weight 0.
    m2 = ns.var * ns.count + var_b * n_b + jnp.square(delta) * ns.count * n_b / safe_tot
    var = jnp.where(n > 0, m2 / safe_tot, ns.var)
    return NormState(mean=mean, var=var, count=n)


def normalize(ns: NormState, obs: jax.Array, enabled: bool = True) -> jax.Array:
    if not enabled:
        return obs
    std = jnp.sqrt(jnp.maximum(ns.var, 1e-6))
    return jnp.clip((obs - ns.mean) / std, -CLIP, CLIP)
