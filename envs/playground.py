"""MuJoCo Playground's DeepMind Control suite tasks (`--env dmc/CheetahRun`, ...) as a VecEnv.

Each task is Playground's own `MjxEnv`, loaded through its registry with its default config: its
observation, reward, reset distribution, control rate and physics substeps are Playground's. This
module batches it (jax.vmap over single-env reset/step) and adds the episode bookkeeping of the
Brax tasks (envs.base.finish_step: auto-reset from a pre-drawn pool, truncation at
`episode_length`, the final observation kept). Playground's training wrappers are not used: its
auto-reset overwrites the final observation (an off-policy learner bootstraps from it) and starts
every episode from one cached first state.

Termination. The suite's tasks never terminate: Playground's `done` is 1 only where the state
went NaN, which finish_step books as a non-finite transition (masked out), not a termination.
Episodes end at the time limit, 1000 steps in DMC.

Physics. Playground picks MJX's implementation with its config's `impl`; `physics` sets it:
'jax' (MJX's JAX code) or 'warp' (MuJoCo Warp kernels; needs `worlds`, the most envs one call
steps). Under Warp, MJX keeps a contact buffer shared by all worlds (`naconmax` entries) and a
few counters; as in envs.warp_pipeline, such scratch fields are rebuilt at every step and not
carried in the env state, so the state holds per-env arrays only (auto-reset, sharding and
checkpoints treat every leaf alike).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from envs.base import EnvState, all_finite, finish_step, reset_batch, strong


def suite() -> Any:
    """Playground's DM Control suite module; a one-line ValueError where it is not installed."""
    try:
        from mujoco_playground import dm_control_suite
    except ImportError:
        raise ValueError("the dmc/ tasks need MuJoCo Playground (pip install playground)") from None
    return dm_control_suite


class WarpScratch:
    """MJX-Warp's shared (not per-world) data fields of one task: removed from a state after
    each call, rebuilt inside the next one, as Playground's `make_data` builds them."""

    def __init__(self, mj_model: Any, naconmax: int, njmax: int) -> None:
        from mujoco_playground._src import mjx_env

        from envs.warp_pipeline import shared_fields

        template = mjx_env.make_data(mj_model, impl="warp", naconmax=naconmax, njmax=njmax)
        self.fields = shared_fields(template)

    def fill(self, state: Any) -> Any:
        made = {k: jnp.full(*v) if isinstance(v, tuple) else v for k, v in self.fields.items()}
        data = state.data
        return state.replace(data=data.replace(_impl=data._impl.replace(**made)))

    def strip(self, state: Any) -> Any:
        data = state.data
        impl = data._impl.replace(**dict.fromkeys(self.fields))
        return state.replace(data=data.replace(_impl=impl))


class PlaygroundVecEnv:
    """N copies of one Playground DM Control suite task, reset and stepped with jax.vmap.

    `overrides` go to Playground's config (`config_overrides`, e.g. ctrl_dt); `physics` sets its
    `impl`. Under Warp the shared contact buffer holds max(Playground's naconmax, MuJoCo Warp's
    per-world default x worlds) contacts; Warp warns if a step needs more.
    """

    def __init__(
        self,
        name: str,
        own_name: str,
        *,
        episode_length: int = 1000,
        physics: str = "jax",
        worlds: int | None = None,
        **overrides: Any,
    ) -> None:
        if physics not in ("jax", "warp"):
            raise ValueError(f"physics must be 'jax' or 'warp' here, got {physics!r}")
        if physics == "warp" and (worlds is None or worlds < 1):
            raise ValueError("physics 'warp' needs worlds (the most envs one call steps)")
        dmc = suite()
        if own_name not in dmc.ALL_ENVS:
            raise ValueError(f"{own_name!r} is not in Playground's DM Control suite")
        self.name, self.own_name = name, own_name
        self.episode_length = int(episode_length)
        self.physics, self.worlds = physics, worlds
        self.env = self._load(dmc, {**overrides, "impl": physics})
        self.scratch = None
        if physics == "warp":
            from mujoco.mjx.third_party.mujoco_warp._src import io as mjwp_io

            cfg = self.env._config
            naconmax = int(cfg.naconmax)
            if naconmax > 0:  # 0: Playground knows the task has no contacts
                wanted = mjwp_io._default_nconmax(self.env.mj_model) * int(worlds)
                if wanted > naconmax:
                    naconmax = wanted
                    self.env = self._load(dmc, {**overrides, "impl": physics, "naconmax": wanted})
            self.scratch = WarpScratch(self.env.mj_model, naconmax, int(cfg.njmax))
        repeat = int(self.env._config.action_repeat)
        if repeat != 1:
            raise ValueError(f"{name}: action_repeat {repeat} is not supported (only 1)")
        self.action_size = int(self.env.action_size)
        # Under a jit of its own, so that a program resetting more than once traces the physics
        # once (as BraxVecEnv's).
        self._reset_jit = jax.jit(self._reset_one)
        obs = self._single_spec.obs
        if not isinstance(obs, jax.ShapeDtypeStruct) or obs.ndim != 1:
            raise ValueError(f"{name}: only flat vector observations are supported")

    def _load(self, dmc: Any, overrides: dict[str, Any]) -> Any:
        return dmc.load(self.own_name, config_overrides=overrides)

    def _strip(self, state: Any) -> Any:
        return state if self.scratch is None else self.scratch.strip(state)

    def _fill(self, state: Any) -> Any:
        return state if self.scratch is None else self.scratch.fill(state)

    def _reset_one(self, key: jax.Array) -> Any:
        return self._strip(self.env.reset(key))

    def _step_one(self, state: Any, action: jax.Array) -> Any:
        return self._strip(self.env.step(self._fill(state), action))

    @functools.cached_property
    def _single_spec(self) -> Any:
        return jax.eval_shape(self._reset_jit, jax.random.PRNGKey(0))

    @property
    def obs_size(self) -> int:
        return int(self._single_spec.obs.shape[-1])

    @property
    def dt(self) -> float:
        """The control timestep (seconds per env step)."""
        return float(self.env.dt)

    def __repr__(self) -> str:
        return (
            f"PlaygroundVecEnv({self.name!r}, episode_length={self.episode_length}, "
            f"physics={self.physics!r})"
        )

    def _reset_physics(self, keys: jax.Array) -> tuple[Any, jax.Array]:
        pstate = strong(jax.vmap(self._reset_jit)(keys), self._single_spec)
        return pstate, pstate.obs

    def reset(self, key: jax.Array, num_envs: int) -> EnvState:
        return reset_batch(self._reset_physics, key, num_envs)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        action = jnp.asarray(action, jnp.float32)
        # Cast back to reset's dtypes: some tasks' rewards come out weakly typed.
        pstate = strong(jax.vmap(self._step_one)(state.physics, action), self._single_spec)
        data = pstate.data
        return finish_step(
            state,
            physics=pstate,
            obs=pstate.obs,
            reward=pstate.reward,
            terminated=pstate.done > 0.5,  # only NaN states in the suite; masked as such
            finite=all_finite(pstate.obs, pstate.reward, data.qpos, data.qvel),
            reset_fn=self._reset_physics,
            episode_length=self.episode_length,
        )
