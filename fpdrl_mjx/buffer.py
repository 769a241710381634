"""On-device circular replay buffer laid out [num_envs, capacity_per_env, ...].

Each vectorised env step writes one column (no scatter); sampling draws an env index and a time
index per batch element, so its cost depends on the batch size, never on the capacity.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from fpdrl_mjx.types import Transition


@flax.struct.dataclass
class Buffer:
    data: Transition  # every leaf [num_envs, capacity, ...]
    ptr: jax.Array  # [] int32 column written next
    size: jax.Array  # [] int32 columns filled so far (<= capacity)

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[1]


def init(num_envs: int, capacity: int, obs_dim: int, act_dim: int) -> Buffer:
    """An empty buffer holding `capacity` steps of each of `num_envs` envs."""

    def z(*shape: int) -> jax.Array:
        return jnp.zeros((num_envs, capacity, *shape), jnp.float32)

    data = Transition(
        obs=z(obs_dim),
        action=z(act_dim),
        reward=z(),
        next_obs=z(obs_dim),
        terminated=z(),
        valid=z(),
    )
    return Buffer(data=data, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def insert(buf: Buffer, tr: Transition) -> Buffer:
    """Write one step of all envs (leaves [num_envs, ...]) at column `ptr` (the oldest)."""
    data = jax.tree.map(
        lambda store, x: jax.lax.dynamic_update_index_in_dim(
            store, x.astype(store.dtype), buf.ptr, 1
        ),
        buf.data,
        tr,
    )
    cap = buf.capacity
    return Buffer(data=data, ptr=(buf.ptr + 1) % cap, size=jnp.minimum(buf.size + 1, cap))


def sample(buf: Buffer, key: jax.Array, batch_size: int) -> Transition:
    """Uniform sample of `batch_size` stored transitions (leaves [batch_size, ...]).

    Undefined on an empty buffer (the loop samples only after learning_starts > 0 steps).
    """
    k_env, k_t = jax.random.split(key)
    num_envs = buf.data.reward.shape[0]
    env_idx = jax.random.randint(k_env, (batch_size,), 0, num_envs)
    t_idx = jax.random.randint(k_t, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return jax.tree.map(lambda x: x[env_idx, t_idx], buf.data)
