"""Data parallelism over a device mesh: which parts of the TrainState are split, and how.

One axis, `AXIS`, over `num_devices` devices. The envs' states and the replay buffer's data are
split along their env axis (each device steps and stores a contiguous block of envs); everything
else (networks, optimiser states, normaliser, keys, counters) is replicated, and stays identical
on every device because every update all-reduces its inputs (`loop.py`). On one device the mesh
has one entry and the collectives are no-ops: there is one trainer, not a single-GPU copy.

Several hosts: `initialize_distributed()` calls `jax.distributed.initialize()` when the
coordinator is configured (JAX_COORDINATOR_ADDRESS, or a cluster JAX detects such as SLURM);
`jax.devices()` then lists every host's devices and the same mesh spans them.
"""

from __future__ import annotations

import os
from typing import Any

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from fpdrl_mjx.types import path_name

AXIS = "devices"

# Leaves split over the devices: every leaf under these TrainState fields has the env axis
# first (after the seed axis, with several seeds), except the env's shared reset key.
_SPLIT_FIELDS = ("buffer.data", "env")
_REPLICATED_EXCEPTIONS = ("env.key",)


def initialize_distributed() -> bool:
    """Joins a multi-host run if a coordinator is configured; True if it did."""
    if not os.environ.get("JAX_COORDINATOR_ADDRESS") and "SLURM_JOB_ID" not in os.environ:
        return False
    jax.distributed.initialize()
    return True


def resolve_num_devices(requested: int | None) -> int:
    return len(jax.devices()) if requested is None else int(requested)


def make_mesh(num_devices: int) -> Mesh:
    devices = jax.devices()
    if num_devices > len(devices):
        raise ValueError(f"asked for {num_devices} devices, {len(devices)} visible")
    return Mesh(devices[:num_devices], (AXIS,))


def is_split(name: str) -> bool:
    if any(name == e or name.startswith(e + ".") for e in _REPLICATED_EXCEPTIONS):
        return False
    return any(name == f or name.startswith(f + ".") for f in _SPLIT_FIELDS)


def state_specs(abstract_state: Any, num_envs: int, seed_axis: bool) -> Any:
    """PartitionSpecs for a TrainState (or its eval_shape): env-axis leaves split, rest replicated.

    Checks that every split leaf really has `num_envs` along its env axis, so that a new state
    field cannot be split along the wrong axis unnoticed.
    """
    env_axis = 1 if seed_axis else 0

    def spec(path: tuple[Any, ...], leaf: Any) -> PartitionSpec:
        name = path_name(path)
        if not is_split(name):
            return PartitionSpec()
        if leaf.ndim <= env_axis or leaf.shape[env_axis] != num_envs:
            raise ValueError(
                f"state leaf {name} {tuple(leaf.shape)} should have {num_envs} envs on axis "
                f"{env_axis} to be split over devices"
            )
        return PartitionSpec(*([None] * env_axis), AXIS)

    return jax.tree_util.tree_map_with_path(spec, abstract_state)


def shardings(mesh: Mesh, specs: Any) -> Any:
    return jax.tree.map(
        lambda s: NamedSharding(mesh, s), specs, is_leaf=lambda x: isinstance(x, PartitionSpec)
    )


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())
