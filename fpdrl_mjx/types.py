"""The pytrees that flow through the compiled loop: Transition and TrainState."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax

Params = Any


def path_name(path: tuple[Any, ...]) -> str:
    """'a.b.0' for a pytree key path (GetAttrKey, DictKey / FlattenedIndexKey, SequenceKey)."""
    parts = []
    for k in path:
        for attr in ("name", "key", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return ".".join(parts)


@flax.struct.dataclass
class Transition:
    """One step of experience; leading axes are [num_envs] in the rollout, [B] in a batch."""

    obs: jax.Array  # [..., obs_dim] raw (unnormalised) observation acted on
    action: jax.Array  # [..., act_dim] in [-1, 1]
    reward: jax.Array  # [...] unscaled reward
    next_obs: jax.Array  # [..., obs_dim] true next observation (before any auto-reset)
    terminated: jax.Array  # [...] float32 1.0 where the episode really ended (no bootstrap)
    valid: jax.Array  # [...] float32 0.0 for transitions from non-finite physics (masked out)


@flax.struct.dataclass
class NormState:
    """Running mean / variance of observations (parallel Welford)."""

    mean: jax.Array  # [obs_dim]
    var: jax.Array  # [obs_dim]
    count: jax.Array  # [] float32


@flax.struct.dataclass
class LearnerState:
    """Everything the gradient updates change."""

    actor: Params
    critic: Params  # every leaf has a leading axis of 2 (the twin critics)
    target_critic: Params
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    log_alpha: jax.Array  # []
    num_updates: jax.Array  # [] int32 critic updates so far
    target_actor: Params | None = None  # the EMA of the actor (TD3, DSAC-T); None without one
    critic_stats: Any = None  # an algorithm's running statistics of its critics (DSAC-T's)


@flax.struct.dataclass
class TrainState:
    """The whole training state: one pytree that is scanned, donated and checkpointed."""

    learner: LearnerState
    obs_norm: NormState
    buffer: Any  # fpdrl_mjx.buffer.Buffer
    env: Any  # envs.EnvState
    key: jax.Array
    env_steps: jax.Array  # [] int32 env steps taken (all envs)
    iteration: jax.Array  # [] int32 vectorised env steps taken
    evals: Any = None  # beside.EvalSlots with --eval-beside: the evals stepped beside training
