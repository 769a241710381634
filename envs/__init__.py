"""Env registry: `make(name)` returns a batched VecEnv (Brax MJX tasks or pure-JAX toys)."""

from __future__ import annotations

from typing import Any

from envs.base import EnvState, VecEnv

# Kept here rather than imported from envs.brax_tasks so that toy-only users (fast trainer
# tests) never pay for importing brax/mujoco.
_BRAX_TASKS: tuple[str, ...] = (
    "ant",
    "halfcheetah",
    "hopper",
    "humanoid",
    "inverted_pendulum",
    "reacher",
    "walker2d",
)
_TOY_TASKS: tuple[str, ...] = ("multimodal", "point")


def names() -> tuple[str, ...]:
    """All env names `make` accepts."""
    return _BRAX_TASKS + _TOY_TASKS


def resolve_physics(name: str, physics: str, platform: str) -> str:
    """The MJX implementation a run of task `name` uses: 'auto' is 'warp' on a GPU where the
    warp-lang package is installed and finds CUDA, else 'jax'; the toy tasks are pure JAX.
    'warp' without warp-lang is refused here (ValueError), before anything is built."""
    if physics not in ("auto", "jax", "warp"):
        raise ValueError(f"unknown physics {physics!r}; valid: auto, jax, warp")
    if name not in _BRAX_TASKS:
        if physics == "warp":
            raise ValueError(f"physics 'warp' is for the MuJoCo tasks; {name!r} is pure JAX")
        return "jax"
    from envs.warp_pipeline import warp_has_cuda, warp_installed

    if physics == "warp" and not warp_installed():
        raise ValueError("warp needs warp-lang (pip install -e '.[warp]')")
    if physics != "auto":
        return physics
    return "warp" if platform == "gpu" and warp_has_cuda() else "jax"


def make(name: str, *, episode_length: int = 1000, **kwargs: Any) -> VecEnv:
    """Builds the named batched env.

    kwargs go to the task: Brax tasks take `physics` ('jax' or 'warp') and `worlds` (warp: the
    most envs one call steps) and forward the rest to `brax.envs.get_environment`,
    `multimodal` takes `action_dim` (its episodes are always 1 step, so episode_length is
    ignored), `point` takes `dt`, `damping`, `radius`.
    """
    if name in _BRAX_TASKS:
        from envs.brax_tasks import BraxVecEnv

        return BraxVecEnv(name, episode_length=episode_length, **kwargs)
    if name == "multimodal":
        from envs.toy import Multimodal

        return Multimodal(**kwargs)
    if name == "point":
        from envs.toy import PointMass

        return PointMass(episode_length=episode_length, **kwargs)
    raise ValueError(f"unknown env {name!r}; valid: {', '.join(names())}")


__all__ = ["EnvState", "VecEnv", "make", "names", "resolve_physics"]
