"""A train state as the flat dict Orbax writes: leaves by dotted path, the empty ones left out.

Orbax cannot write zero-size arrays (MJX data has some, e.g. `act` of a model without
activations), so `pack` drops them and `unpack` puts zeros back on the target's structure. A
restore first compares the saved leaves' shapes with the wanted ones (`describe_mismatch`: one
line), and gives every abstract leaf a sharding so a checkpoint written on a GPU restores on a CPU.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from fpdrl_mjx.types import path_name

MAX_DIFFS_SHOWN = 3


def flat_shapes(tree: Any) -> dict[str, tuple[tuple[int, ...], str]]:
    """'a.b.0' -> (shape, dtype name) for every leaf; works on arrays, ShapeDtypeStructs and on
    Orbax's metadata tree (nested dicts/lists of ArrayMetadata, with None for empty nodes)."""

    def describe(leaf: Any) -> tuple[tuple[int, ...], str]:
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.eval_shape(jax.random.key_data, leaf)  # Orbax stores a key's raw data
        return tuple(leaf.shape), str(leaf.dtype)

    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {path_name(path): describe(leaf) for path, leaf in flat}


def describe_mismatch(saved: dict, wanted: dict) -> str | None:
    """One-line summary of how the saved leaves differ from the target's, or None if they agree."""
    diffs = []
    for name in sorted(wanted.keys() - saved.keys()):
        diffs.append(f"{name} is missing from the checkpoint")
    for name in sorted(saved.keys() - wanted.keys()):
        diffs.append(f"the checkpoint has {name}, which this config lacks")
    for name in sorted(wanted.keys() & saved.keys()):
        (s_shape, s_dtype), (w_shape, w_dtype) = saved[name], wanted[name]
        if s_shape != w_shape:
            diffs.append(f"{name} has shape {s_shape}, this config needs {w_shape}")
        elif s_dtype != w_dtype:
            diffs.append(f"{name} has dtype {s_dtype}, this config needs {w_dtype}")
    if not diffs:
        return None
    more = len(diffs) - MAX_DIFFS_SHOWN
    text = "; ".join(diffs[:MAX_DIFFS_SHOWN])
    return text + (f" (and {more} more differences)" if more > 0 else "")


def with_default_sharding(abstract: Any) -> Any:
    """Gives every ShapeDtypeStruct without a sharding the default device.

    jax.eval_shape leaves sharding=None, and then Orbax falls back to the sharding recorded in the
    checkpoint: a checkpoint written on cuda:0 would fail to restore on a CPU-only machine.
    """
    default = jax.sharding.SingleDeviceSharding(jax.devices()[0])

    def fill(x: Any) -> Any:
        if getattr(x, "sharding", None) is not None:
            return x
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=default)

    return jax.tree.map(fill, abstract)


def _zeros(spec: Any) -> jax.Array:
    return jax.device_put(jnp.zeros(spec.shape, spec.dtype), spec.sharding)


def empty_like(abstract: Any) -> Any:
    """Zeros of every leaf's shape and dtype, on its sharding: an empty buffer (size = ptr = 0)."""
    return jax.tree.map(_zeros, abstract)


def pack(tree: Any) -> dict[str, Any]:
    """Flat {'a.b.0': leaf} of the non-empty leaves: Orbax cannot write zero-size arrays, and MJX
    data has some (e.g. `act` of a model without activations)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {path_name(path): leaf for path, leaf in flat if not _is_empty(leaf)}


def _is_empty(leaf: Any) -> bool:
    return 0 in tuple(leaf.shape)


def unpack(flat: dict[str, Any], abstract: Any) -> Any:
    """Inverse of `pack` onto the structure of `abstract`; empty leaves become zeros."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    leaves = [_zeros(spec) if _is_empty(spec) else flat[path_name(p)] for p, spec in paths]
    return jax.tree_util.tree_unflatten(treedef, leaves)
