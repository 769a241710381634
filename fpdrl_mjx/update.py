"""One gradient update of the learner: critic, then actor and temperature, then the target EMA.

Each step is a short function through one helper, `apply_gradient` (value_and_grad -> sum over
devices -> Adam). The update's numbers (learning rates, gamma, tau, ...) come in as `Hyper`, a
pytree of traced scalars, never as constants of the trace: runs that differ only in them share
one compiled program, and a sweep vmaps them like seeds.

Data parallel (`loop.py`): inside the shard_map each device holds its rows of the global batch.
Every loss is its rows' share of the global mean (`count` is the global number of valid rows),
so the gradients summed over the devices are the whole batch's, and every device applies the
same update: the parameters stay replicated.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from fpdrl_mjx.losses import masked_mean
from fpdrl_mjx.networks import Actor, Critic
from fpdrl_mjx.types import LearnerState, Transition

Metrics = dict[str, jax.Array]

# Per-update metrics (averaged over the updates of a chunk by the loop).
UPDATE_KEYS = (
    "critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean", "quantile_spread",
    "critic_grad_norm", "actor_grad_norm", "finite",
)  # fmt: skip


@flax.struct.dataclass
class Hyper:
    """The update's settings that change no array's shape, as traced float32 scalars (int32 for
    the delay). `log_init_alpha` is read only by `init_learner`."""

    actor_lr: jax.Array
    critic_lr: jax.Array
    alpha_lr: jax.Array
    gamma: jax.Array
    tau: jax.Array
    target_entropy: jax.Array
    reward_scale: jax.Array
    kappa: jax.Array
    log_init_alpha: jax.Array
    policy_delay: jax.Array
    exploration_noise: jax.Array
    target_noise: jax.Array
    target_noise_clip: jax.Array


# Hyper's leaves that are a Config field of the same name, as float32.
FLOAT_FIELDS = tuple(
    f.name for f in dataclasses.fields(Hyper) if f.name not in ("log_init_alpha", "policy_delay")
)


def make_hyper(values: dict[str, Any]) -> Hyper:
    """Hyper from plain numbers (a Config's fields; `init_alpha` as the temperature itself)."""
    return Hyper(
        **{k: jnp.asarray(values[k], jnp.float32) for k in FLOAT_FIELDS},
        # in float64, then rounded once
        log_init_alpha=jnp.asarray(math.log(values["init_alpha"]), jnp.float32),
        policy_delay=jnp.asarray(values["policy_delay"], jnp.int32),
    )


def adam(lr: jax.Array, max_grad_norm: float | None) -> optax.GradientTransformation:
    """Adam at (traced) rate `lr`, after clipping the gradient's global norm if asked. Its state
    does not depend on `lr`, so one made with any rate initialises it."""
    tx = optax.adam(lr)
    return (
        tx if max_grad_norm is None else optax.chain(optax.clip_by_global_norm(max_grad_norm), tx)
    )


@dataclass(frozen=True)
class Learner:
    """What the update is made of: the algorithm's steps, the networks, the critic kind, and
    how the batch is split.

    `all_reduce` sums a pytree over the devices; `batch_keys` turns one key into this device's
    per-row keys of the global batch. `policy_delay` is the static delay when it is not swept
    (1: the actor steps every update, no branch), None to read `Hyper.policy_delay`.
    `actor_stride` > 1: the actor and temperature step on every `actor_stride`-th row of the
    batch (--actor-batch-size; rows spread over all of it, so over every env's stratum).
    `exact_policy_log_prob`: the actor's and temperature's losses take the sampler's exact
    density (`Actor.sample_exact`), the critic's target the actor's own `sample`."""

    algo: Any  # fpdrl_mjx.algos.Algorithm: its critic and policy steps
    actor: Actor
    critic: Critic
    distributional: bool
    max_grad_norm: float | None
    policy_delay: int | None
    all_reduce: Callable[[Any], Any]
    batch_keys: Callable[[jax.Array], jax.Array]
    actor_stride: int = 1
    exact_policy_log_prob: bool = False


def init_learner(
    lr: Learner, h: Hyper, k_actor: jax.Array, k_critic: jax.Array, obs_size: int, act_size: int
) -> LearnerState:
    """Fresh networks (from their own keys), their copies as targets, zeroed optimisers (and the
    target actor and critic statistics of the algorithms that keep them)."""
    obs0 = jnp.zeros((1, obs_size), jnp.float32)
    act0 = jnp.zeros((1, act_size), jnp.float32)
    actor_params = lr.actor.init(k_actor, obs0)
    critic_params = lr.critic.init(k_critic, obs0, act0)
    log_alpha = h.log_init_alpha
    copy = lambda tree: jax.tree.map(jnp.copy, tree)
    return LearnerState(
        actor=actor_params,
        critic=critic_params,
        target_critic=copy(critic_params),
        actor_opt=adam(h.actor_lr, lr.max_grad_norm).init(actor_params),
        critic_opt=adam(h.critic_lr, lr.max_grad_norm).init(critic_params),
        alpha_opt=optax.adam(h.alpha_lr).init(log_alpha),
        log_alpha=log_alpha,
        num_updates=jnp.zeros((), jnp.int32),
        target_actor=copy(actor_params) if lr.algo.target_actor else None,
        critic_stats=lr.algo.init_stats(),
    )


def critic_metrics(
    lr: Learner, loss: jax.Array, alpha: jax.Array, q: jax.Array, spread: jax.Array | None,
    grad: Any, valid: jax.Array, count: jax.Array,
) -> Metrics:  # fmt: skip
    """The critic step's metrics, over the global batch: q [2, B] each twin's value, spread
    [2, B] its return distribution's width (last - first quantile, or the Gaussian's std;
    None: a scalar critic, 0)."""
    total = lr.all_reduce
    row_mean = lambda x: total(masked_mean(jnp.mean(x, axis=0), valid, count))  # noqa: E731
    return {
        "critic_loss": total(loss),
        "alpha": alpha,
        "q_mean": row_mean(q),
        "quantile_spread": jnp.zeros((), jnp.float32) if spread is None else row_mean(spread),
        "critic_grad_norm": optax.tree.norm(grad),
    }


def apply_gradient(
    objective: Callable[[Any], tuple[jax.Array, Any]],
    params: Any,
    opt_state: Any,
    tx: optax.GradientTransformation,
    all_reduce: Callable[[Any], Any],
) -> tuple[Any, Any, jax.Array, Any, Any]:
    """value_and_grad of this device's share -> sum over devices -> optimiser step.
    Returns (params, opt_state, loss share, aux, gradient of the whole batch)."""
    (loss, aux), grad = jax.value_and_grad(objective, has_aux=True)(params)
    grad = all_reduce(grad)
    updates, opt_state = tx.update(grad, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss, aux, grad


def update(
    lr: Learner, h: Hyper, ls: LearnerState, batch: Transition, obs: jax.Array,
    next_obs: jax.Array, key: jax.Array,
) -> tuple[LearnerState, Metrics]:  # fmt: skip
    """One update on this device's rows of a batch (obs, next_obs already normalised): the
    algorithm's critic step, its policy step every policy_delay updates, the targets' EMA."""
    algo = lr.algo
    k_next, k_pi = jax.random.split(key)
    count = lr.all_reduce(jnp.sum(batch.valid))  # valid rows of the global batch
    ls, cm = algo.critic_step(lr, h, ls, obs, next_obs, batch, count, k_next)

    if lr.actor_stride == 1:
        obs_a, valid_a, count_a = obs, batch.valid, count
    else:
        obs_a, valid_a = obs[:: lr.actor_stride], batch.valid[:: lr.actor_stride]
        count_a = lr.all_reduce(jnp.sum(valid_a))

    def step(ls: LearnerState) -> tuple[LearnerState, Metrics]:
        ls, m = algo.policy_step(lr, h, ls, obs_a, valid_a, count_a, k_pi)
        return (target_ema(h, ls) if algo.delayed_targets else ls), m

    def skip(ls: LearnerState) -> tuple[LearnerState, Metrics]:
        zero = jnp.zeros((), jnp.float32)
        return ls, {"actor_loss": zero, "alpha_loss": zero, "entropy": zero,
                    "actor_grad_norm": zero}  # fmt: skip

    # The actor and temperature step every policy_delay critic updates.
    if lr.policy_delay == 1:
        ls, pm = step(ls)
    else:
        delay = h.policy_delay if lr.policy_delay is None else lr.policy_delay
        ls, pm = jax.lax.cond(ls.num_updates % delay == 0, step, skip, ls)
    if not algo.delayed_targets:
        ls = target_ema(h, ls)
    ls = ls.replace(num_updates=ls.num_updates + 1)
    m = {**cm, **pm}
    m["finite"] = jnp.all(jnp.stack([jnp.isfinite(v) for v in m.values()])).astype(jnp.float32)
    return ls, m


def target_ema(h: Hyper, ls: LearnerState) -> LearnerState:
    """target <- tau * online + (1 - tau) * target, for the critics (and the target actor of
    the algorithms that keep one)."""
    with jax.named_scope("target_ema"):
        ema = lambda online, target: optax.incremental_update(online, target, h.tau)
        target_actor = None if ls.target_actor is None else ema(ls.actor, ls.target_actor)
        return ls.replace(target_critic=ema(ls.critic, ls.target_critic), target_actor=target_actor)


def no_update_metrics() -> Metrics:
    """The metrics of an iteration without updates (before learning starts)."""
    m = {k: jnp.zeros((), jnp.float32) for k in UPDATE_KEYS}
    m["finite"] = jnp.ones((), jnp.float32)
    return m
