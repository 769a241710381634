"""The soft actor-critic steps of FP-DRL, SAC and SAC-Flow: a critic towards the soft target
r + gamma (1 - done) (Z'(s', a') - alpha log pi(a'|s')), a' from the current actor; the actor
on E[alpha log pi - min_k Q_k] through its reparameterised sample; the temperature towards the
target entropy. FP-DRL's critic is the quantile one (quantile Huber loss), SAC's and SAC-Flow's
the scalar twin Q (squared error); they differ in their actors only."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from fpdrl_mjx import losses
from fpdrl_mjx.types import LearnerState, Transition
from fpdrl_mjx.update import Hyper, Learner, Metrics, adam, apply_gradient, critic_metrics


def critic_step(
    lr: Learner, h: Hyper, ls: LearnerState, obs: jax.Array, next_obs: jax.Array,
    batch: Transition, count: jax.Array, key: jax.Array,
) -> tuple[LearnerState, Metrics]:  # fmt: skip
    """Quantile Huber (or MSE) towards r + gamma (1 - done) (Z'(s', a') - alpha log pi(a'|s'))."""
    alpha = jnp.exp(ls.log_alpha)
    # (The named scopes only label the ops, for bench/profile_loop.py's account of time.)
    with jax.named_scope("critic_target"):
        next_action, next_logp = lr.actor.sample(ls.actor, next_obs, lr.batch_keys(key))
        next_values = losses.combine_target_critics(
            lr.critic.apply(ls.target_critic, next_obs, next_action), lr.distributional
        )
        y = losses.soft_target(
            batch.reward * h.reward_scale, batch.terminated, next_values, next_logp, alpha, h.gamma
        )

    def objective(params: Any) -> tuple[jax.Array, jax.Array]:
        pred = lr.critic.apply(params, obs, batch.action)  # [2, B, N]
        loss = losses.critic_loss(pred, y, lr.distributional, h.kappa, batch.valid, count)
        return loss, pred

    with jax.named_scope("critic_update"):
        tx = adam(h.critic_lr, lr.max_grad_norm)
        params, opt, loss, pred, grad = apply_gradient(
            objective, ls.critic, ls.critic_opt, tx, lr.all_reduce
        )
    spread = pred[..., -1] - pred[..., 0] if lr.distributional else None
    m = critic_metrics(lr, loss, alpha, jnp.mean(pred, axis=-1), spread, grad, batch.valid, count)
    return ls.replace(critic=params, critic_opt=opt), m


def policy_step(
    lr: Learner, h: Hyper, ls: LearnerState, obs: jax.Array, valid: jax.Array, count: jax.Array,
    key: jax.Array, q_of: Any = None,
) -> tuple[LearnerState, Metrics]:  # fmt: skip
    """Actor: E[alpha log pi(a|s) - min_k Q_k(s, a)] through the reparameterised sample (against
    the critics just updated; Q_k the mean of critic k's outputs, or `q_of` of them); the
    temperature towards the target entropy."""
    alpha = jnp.exp(ls.log_alpha)
    keys = lr.batch_keys(key)[:: lr.actor_stride]  # of this device's rows of the actor batch
    sample = lr.actor.sample_exact if lr.exact_policy_log_prob else lr.actor.sample

    def objective(params: Any) -> tuple[jax.Array, jax.Array]:
        action, logp = sample(params, obs, keys)
        out = lr.critic.apply(ls.critic, obs, action)
        return losses.actor_loss(
            out if q_of is None else q_of(out), logp, alpha, valid, count
        ), logp

    with jax.named_scope("actor_update"):
        tx = adam(h.actor_lr, lr.max_grad_norm)
        actor_params, actor_opt, a_loss, logp, a_grad = apply_gradient(
            objective, ls.actor, ls.actor_opt, tx, lr.all_reduce
        )
    log_alpha, alpha_opt, al_loss = temperature_step(lr, h, ls, -logp, valid, count)
    total = lr.all_reduce
    m = {
        "actor_loss": total(a_loss),
        "alpha_loss": al_loss,
        "entropy": -total(losses.masked_mean(logp, valid, count)),
        "actor_grad_norm": optax.tree.norm(a_grad),
    }
    new = ls.replace(actor=actor_params, actor_opt=actor_opt, log_alpha=log_alpha,
                     alpha_opt=alpha_opt)  # fmt: skip
    return new, m


def temperature_step(
    lr: Learner, h: Hyper, ls: LearnerState, entropy: jax.Array, valid: jax.Array,
    count: jax.Array,
) -> tuple[jax.Array, Any, jax.Array]:  # fmt: skip
    """SAC's temperature: Adam on J(alpha) = E[alpha (H(s) - H_target)] in log-alpha, H(s) the
    rows' entropy estimate (-log pi, or an algorithm's own). Returns (log_alpha, opt, loss)."""
    with jax.named_scope("alpha_update"):
        objective = lambda la: (
            losses.alpha_loss(la, -entropy, h.target_entropy, valid, count),
            None,
        )
        log_alpha, opt, loss, _, _ = apply_gradient(
            objective, ls.log_alpha, ls.alpha_opt, optax.adam(h.alpha_lr), lr.all_reduce
        )
    return log_alpha, opt, lr.all_reduce(loss)
