"""MuJoCo locomotion/control tasks: unwrapped Brax MJX envs, vmapped, with our own auto-reset."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from brax import envs as brax_envs

from envs.base import EnvState, all_finite, finish_step, reset_batch, strong


def fused_pipeline_step(brax_env: Any) -> Any:
    """Brax's MJX `pipeline_step` with its conversions done once per env step, not per substep.

    Brax's MJX pipeline step runs `mjx.step` and then derives its own fields (q, qd, link
    transforms x, link velocities xd, contacts in Brax's format) after every one of the
    `n_frames` physics substeps, though no substep reads them: `mjx.step` works on the MJX data
    alone, and the task reads them once, after the last. This scans the `n_frames` plain
    `mjx.step`s (one copy of the physics in the compiled program) and derives Brax's fields
    once, as `brax.mjx.pipeline.step` does after its `mjx.step`.
    """
    from brax.base import Motion, Transform
    from brax.mjx import pipeline as mjx_pipeline
    from mujoco import mjx

    sys_, n_frames = brax_env.sys, int(brax_env._n_frames)

    def step(pipeline_state: Any, action: jax.Array) -> Any:
        data = pipeline_state.replace(ctrl=action)
        data = jax.lax.scan(lambda d, _: (mjx.step(sys_, d), None), data, None, n_frames)[0]
        # brax.mjx.pipeline.step's fields, from the last substep's data
        x = Transform(pos=data.xpos[1:], rot=data.xquat[1:])
        cvel = Motion(vel=data.cvel[1:, 3:], ang=data.cvel[1:, :3])
        offset = Transform.create(pos=data.xpos[1:, :] - data.subtree_com[sys_.body_rootid[1:]])
        xd = offset.vmap().do(cvel)
        if data.ncon > 0:
            contact = data._impl.contact if hasattr(data, "_impl") else data.contact
            data = data.replace(contact=mjx_pipeline._reformat_contact(sys_, contact))
        return data.replace(q=data.qpos, qd=data.qvel, x=x, xd=xd)

    return step


class BraxVecEnv:
    """N copies of one Brax MJX task, reset and stepped with jax.vmap.

    Brax's own wrappers are deliberately not used: its AutoResetWrapper overwrites the
    final observation of an episode, which an off-policy learner needs for bootstrapping.
    With `fused_substeps` (default), Brax's per-substep conversions are done once per env step
    (`fused_pipeline_step`); the observations and rewards are Brax's.

    `physics` picks MJX's implementation: "jax" (Brax's own pipeline) or "warp" (MuJoCo Warp
    kernels, `envs.warp_pipeline`; needs the `warp-lang` package and `worlds`, the most envs
    one call steps, which sizes Warp's shared contact buffer).
    """

    def __init__(
        self,
        name: str,
        brax_name: str,
        *,
        episode_length: int = 1000,
        fused_substeps: bool = True,
        physics: str = "jax",
        worlds: int | None = None,
        **brax_kwargs: Any,
    ) -> None:
        self.name = name
        self.episode_length = int(episode_length)
        self.brax_env = brax_envs.get_environment(brax_name, backend="mjx", **brax_kwargs)
        # The task's reset()/step() call self.pipeline_init/pipeline_step: replace them on the
        # instance.
        if physics == "warp":
            from envs.warp_pipeline import WarpPipeline

            if worlds is None:
                raise ValueError("physics 'warp' needs worlds (the most envs one call steps)")
            pipeline = WarpPipeline(self.brax_env, worlds)
            self.brax_env.pipeline_init = pipeline.init
            self.brax_env.pipeline_step = pipeline.step
        elif fused_substeps:
            self.brax_env.pipeline_step = fused_pipeline_step(self.brax_env)
        self.physics = physics
        self.fused_substeps = fused_substeps
        self.action_size = int(self.brax_env.action_size)
        # One env's reset under a jit of its own: where a program resets more than once (init:
        # its envs, then the eval slots) JAX traces the physics' forward pass once, and a
        # program's trace of the reset is kept for the next program traced in the same context.
        self._reset_jit = jax.jit(self.brax_env.reset)

    @functools.cached_property
    def _single_spec(self) -> brax_envs.State:
        # Traced, never run: brax's observation_size property would execute reset eagerly.
        return jax.eval_shape(self._reset_jit, jax.random.PRNGKey(0))

    @property
    def obs_size(self) -> int:
        return int(self._single_spec.obs.shape[-1])

    def __repr__(self) -> str:
        return (
            f"BraxVecEnv({self.name!r}, episode_length={self.episode_length}, "
            f"physics={self.physics!r})"
        )

    def _reset_physics(self, keys: jax.Array) -> tuple[brax_envs.State, jax.Array]:
        bstate = strong(jax.vmap(self._reset_jit)(keys), self._single_spec)
        return bstate, bstate.obs

    def reset(self, key: jax.Array, num_envs: int) -> EnvState:
        return reset_batch(self._reset_physics, key, num_envs)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        action = jnp.asarray(action, jnp.float32)
        # Brax's step functions mutate state.metrics in place; vmap hands them copies.
        bstate = jax.vmap(self.brax_env.step)(state.physics, action)
        # Cast back to reset's dtypes: brax steps return weak-typed Python-float rewards/dones.
        bstate = strong(bstate, self._single_spec)
        ps = bstate.pipeline_state
        finite = all_finite(bstate.obs, bstate.reward, ps.qpos, ps.qvel)
        return finish_step(
            state,
            physics=bstate,
            obs=bstate.obs,
            reward=bstate.reward,
            terminated=bstate.done > 0.5,
            finite=finite,
            reset_fn=self._reset_physics,
            episode_length=self.episode_length,
        )
