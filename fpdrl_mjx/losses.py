"""Losses of FP-DRL and SAC: quantile Huber, soft critic targets, actor and temperature.

All losses take a 0/1 `valid` mask [B] so transitions from non-finite physics never count, and
an optional `count`: the number of valid rows of the whole batch. With the batch split over
devices, each device passes the global count and gets its share of the loss (its rows' sum over
the global count); the shares, and their gradients, sum to the loss of the whole batch.

How the two target critics are combined:
- quantile critic: per sample, the target critic whose quantiles have the lower mean supplies
  all N target quantiles (the distributional analogue of SAC's clipped double-Q);
- mean critic: the per-sample minimum of the two target Q values, as in SAC.
The actor maximises the per-sample minimum over the two critics of the mean quantile (or Q).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def quantile_taus(n: int) -> jax.Array:
    """Quantile midpoints tau_i = (i + 0.5) / N, i = 0..N-1."""
    return (jnp.arange(n, dtype=jnp.float32) + 0.5) / n


def huber(x: jax.Array, kappa: float) -> jax.Array:
    ax = jnp.abs(x)
    return jnp.where(ax <= kappa, 0.5 * x * x, kappa * (ax - 0.5 * kappa))


def quantile_huber_loss(
    pred: jax.Array,
    target: jax.Array,
    kappa: float,
    valid: jax.Array | None = None,
    count: jax.Array | None = None,
) -> jax.Array:
    """The paper's (1/N) sum_i sum_j rho^kappa_{tau_i}(y_j - theta_i), averaged over the batch.

    pred: [B, N] predicted quantiles theta_i; target: [B, N'] target samples y_j.
    """
    taus = quantile_taus(pred.shape[-1])
    delta = target[:, None, :] - pred[:, :, None]  # [B, N, N'] y_j - theta_i
    weight = jnp.abs(taus[None, :, None] - (delta < 0).astype(jnp.float32))
    per_sample = jnp.sum(weight * huber(delta, kappa), axis=(1, 2)) / pred.shape[-1]  # [B]
    return masked_mean(per_sample, valid, count)


def masked_mean(x: jax.Array, valid: jax.Array | None, count: jax.Array | None = None) -> jax.Array:
    """sum(x * valid) / count, count defaulting to sum(valid) (and to len(x) without a mask)."""
    if valid is None:
        valid = jnp.ones_like(x)
    n = jnp.sum(valid) if count is None else count
    return jnp.sum(x * valid) / jnp.maximum(n, 1.0)


def combine_target_critics(target_out: jax.Array, distributional: bool) -> jax.Array:
    """target_out [2, B, N] -> [B, N]: the twin with the lower mean (quantile) or the min (mean)."""
    if distributional:
        means = jnp.mean(target_out, axis=-1)  # [2, B]
        pick = jnp.argmin(means, axis=0)  # [B]
        return jnp.take_along_axis(target_out, pick[None, :, None], axis=0)[0]
    return jnp.min(target_out, axis=0)


def soft_target(
    reward: jax.Array,
    terminated: jax.Array,
    next_values: jax.Array,
    next_log_prob: jax.Array,
    alpha: jax.Array,
    gamma: float,
) -> jax.Array:
    """y_j = r + gamma * (1 - terminated) * (theta'_j(s', a') - alpha * log pi(a'|s')).

    reward, terminated, next_log_prob: [B]; next_values: [B, N] -> [B, N].
    """
    soft = next_values - alpha * next_log_prob[:, None]
    return reward[:, None] + gamma * (1.0 - terminated)[:, None] * soft


def critic_loss(
    pred: jax.Array,
    target: jax.Array,
    distributional: bool,
    kappa: float,
    valid: jax.Array,
    count: jax.Array | None = None,
) -> jax.Array:
    """pred [2, B, N] of both critics against the shared target [B, N]; summed over the twins."""
    target = jax.lax.stop_gradient(target)
    if distributional:
        per = jax.vmap(lambda p: quantile_huber_loss(p, target, kappa, valid, count))(pred)
    else:
        sq = lambda p: masked_mean(jnp.square(p[:, 0] - target[:, 0]), valid, count)
        per = jax.vmap(sq)(pred)
    return jnp.sum(per)


def actor_loss(
    q_out: jax.Array,
    log_prob: jax.Array,
    alpha: jax.Array,
    valid: jax.Array,
    count: jax.Array | None = None,
) -> jax.Array:
    """E[alpha * log pi(a|s) - min_k mean_i theta_{k,i}(s, a)]; q_out [2, B, N], log_prob [B]."""
    q = jnp.min(jnp.mean(q_out, axis=-1), axis=0)  # [B]
    return masked_mean(jax.lax.stop_gradient(alpha) * log_prob - q, valid, count)


def alpha_loss(
    log_alpha: jax.Array,
    log_prob: jax.Array,
    target_entropy: float,
    valid: jax.Array,
    count: jax.Array | None = None,
) -> jax.Array:
    """J(alpha) = E[-alpha * (log pi + H_target)], differentiated w.r.t. log-alpha only."""
    return masked_mean(
        -jnp.exp(log_alpha) * jax.lax.stop_gradient(log_prob + target_entropy), valid, count
    )
