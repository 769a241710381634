"""The task table: `make(name)` returns a batched VecEnv (Brax MJX tasks, MuJoCo Playground's DM
Control suite, or pure-JAX toys)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from envs.base import EnvState, VecEnv


def __getattr__(name: str) -> Any:
    # EnvState and VecEnv load JAX: only on first use, so that the task table stays cheap to
    # import (fpdrl_mjx.presets reads DMC_NAMES before any JAX is needed).
    if name in ("EnvState", "VecEnv"):
        from envs import base

        return getattr(base, name)
    raise AttributeError(f"module 'envs' has no attribute {name!r}")


# MuJoCo Playground's DM Control suite (envs/playground.py; needs `pip install playground`), as
# `dmc/<name>`: every env of its registry (dm_control_suite.ALL_ENVS), all with vector obs.
DMC_NAMES: tuple[str, ...] = (
    "AcrobotSwingup", "AcrobotSwingupSparse", "BallInCup", "CartpoleBalance",
    "CartpoleBalanceSparse", "CartpoleSwingup", "CartpoleSwingupSparse", "CheetahRun",
    "FingerSpin", "FingerTurnEasy", "FingerTurnHard", "FishSwim", "HopperHop", "HopperStand",
    "HumanoidRun", "HumanoidStand", "HumanoidWalk", "PendulumSwingup", "PointMass",
    "ReacherEasy", "ReacherHard", "SwimmerSwimmer6", "WalkerRun", "WalkerStand", "WalkerWalk",
)  # fmt: skip

# Every task: our name -> (family, the family's own name for it). Here rather than in the
# family modules, so that toy-only users (fast trainer tests) never import brax or mujoco.
TASKS: dict[str, tuple[str, str]] = {
    "ant": ("brax", "ant"),
    "halfcheetah": ("brax", "halfcheetah"),
    "hopper": ("brax", "hopper"),
    "humanoid": ("brax", "humanoid"),
    "inverted_pendulum": ("brax", "inverted_pendulum"),
    "reacher": ("brax", "reacher"),
    "walker2d": ("brax", "walker2d"),
    # gymnasium's MuJoCo v4 definitions on MJX (envs/gym_v4.py; needs gymnasium installed)
    "InvertedPendulum-v4": ("brax", "InvertedPendulum-v4"),
    "HalfCheetah-v4": ("brax", "HalfCheetah-v4"),
    "Hopper-v4": ("brax", "Hopper-v4"),
    "Walker2d-v4": ("brax", "Walker2d-v4"),
    "Reacher-v4": ("brax", "Reacher-v4"),
    "Ant-v4": ("brax", "Ant-v4"),  # with its contact forces: 111 obs
    "Humanoid-v4": ("brax", "Humanoid-v4"),
    "multimodal": ("toy", "Multimodal"),
    "point": ("toy", "PointMass"),
    "cartpole": ("toy", "CartPole"),
}
TASKS.update({f"dmc/{own}": ("playground", own) for own in DMC_NAMES})


# Tasks on MJX's JAX code only: their observations hold cfrc_ext (mjx.rne_postconstraint),
# which the Warp pipeline does not compute (envs/gym_v4_contact.py).
JAX_ONLY = ("Ant-v4", "Humanoid-v4")


def names() -> tuple[str, ...]:
    """All env names `make` accepts."""
    return tuple(TASKS)


def family(name: str) -> str:
    return TASKS[name][0]


def resolve_physics(name: str, physics: str, platform: str) -> str:
    """The MJX implementation a run of task `name` uses: 'auto' is 'warp' on a GPU where the
    warp-lang package is installed and finds CUDA, else 'jax'; the toy tasks are pure JAX, and
    the JAX_ONLY tasks take 'jax' ('warp' refused).
    'warp' without warp-lang is refused here (ValueError), before anything is built. The
    Playground tasks take the same choice (Playground's config `impl`)."""
    if physics not in ("auto", "jax", "warp"):
        raise ValueError(f"unknown physics {physics!r}; valid: auto, jax, warp")
    if family(name) == "toy":
        if physics == "warp":
            raise ValueError(f"physics 'warp' is for the MuJoCo tasks; {name!r} is pure JAX")
        return "jax"
    if name in JAX_ONLY:
        if physics == "warp":
            raise ValueError(f"{name} needs physics 'jax' (its contact forces, cfrc_ext)")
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
    most envs one call steps) and forward the rest to `brax.envs.get_environment`; the
    Playground tasks take the same two and forward the rest to Playground's config overrides;
    `multimodal` takes `action_dim` (its episodes are always 1 step, so episode_length is
    ignored), `point` takes `dt`, `damping`, `radius`.
    """
    if name not in TASKS:
        raise ValueError(f"unknown env {name!r}; valid: {', '.join(names())}")
    kind, own_name = TASKS[name]
    if kind == "brax":
        from envs.brax_tasks import BraxVecEnv

        if name.endswith("-v4"):
            from envs import gym_v4

            gym_v4.register()
        return BraxVecEnv(name, own_name, episode_length=episode_length, **kwargs)
    if kind == "playground":
        from envs.playground import PlaygroundVecEnv

        return PlaygroundVecEnv(name, own_name, episode_length=episode_length, **kwargs)
    from envs import toy

    if name == "multimodal":  # one-step episodes: no time limit to take
        return toy.Multimodal(**kwargs)
    return getattr(toy, own_name)(episode_length=episode_length, **kwargs)


__all__ = ["DMC_NAMES", "TASKS", "EnvState", "VecEnv", "family", "make", "names", "resolve_physics"]
