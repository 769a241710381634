"""gymnasium's MuJoCo v4 tasks on MJX, as Brax `PipelineEnv`s (so `BraxVecEnv` batches them):
the XML files gymnasium's package ships, with gymnasium's v4 definitions of the observation,
reward, termination, reset noise and frame skip (gymnasium/envs/mujoco/*_v4.py).

The XML is compiled as MuJoCo compiles it for gymnasium: Brax's `mjcf.load` would fuse
jointless bodies into their parents (Ant's legs' roots, Reacher's fingertip), changing the
per-body arrays (cinert, cvel, cfrc_ext) and the bodies the rewards read; and the initial qpos
is MuJoCo's qpos0 (gymnasium's init_qpos), not the XML's custom init_qpos that Brax would use
(Ant's). Actions come in [-1, 1] and are mapped linearly onto the XML's ctrlrange (gymnasium's
action space is that range). Episodes are 1000 steps (the trainer's time limit, as gymnasium's
TimeLimit), Reacher's 50 (its preset). Ant-v4 and Humanoid-v4, whose observations hold contact
forces, are in envs/gym_v4_contact.py. Checked against gymnasium's CPU envs in
tests/test_gym_v4.py.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import PipelineEnv, State
from brax.io import mjcf


def asset(name: str) -> str:
    """The path of gymnasium's XML `name` (gymnasium must be installed: pip install gymnasium)."""
    try:
        import gymnasium.envs.mujoco as gm
    except ImportError as e:
        raise ValueError("the gymnasium v4 tasks need gymnasium (pip install gymnasium)") from e
    return os.path.join(os.path.dirname(gm.__file__), "assets", name)


class _V4(PipelineEnv):
    """A v4 task: its XML and frame skip; subclasses define reset noise, obs and reward."""

    xml: str
    frame_skip: int
    reset_noise: float  # gymnasium's reset_noise_scale c: qpos + U(-c, c), qvel + U(-c, c)
    normal_qvel = False  # qvel + c N(0, 1) instead (HalfCheetah-v4, Ant-v4)

    def __init__(self, backend: str = "mjx", **kwargs: Any) -> None:
        mj = mujoco.MjModel.from_xml_path(asset(self.xml))  # unfused, as gymnasium's
        self.adapt(mj)
        sys = mjcf.load_model(mj)
        super().__init__(sys=sys, backend=backend, n_frames=self.frame_skip, **kwargs)
        lo, hi = mj.actuator_ctrlrange.T
        self._ctrl_lo, self._ctrl_hi = jnp.asarray(lo), jnp.asarray(hi)
        self.q0 = jnp.asarray(mj.qpos0)  # gymnasium's init_qpos

    def adapt(self, mj: mujoco.MjModel) -> None:
        """Change what MJX cannot run (in place); nothing by default."""

    def body(self, name: str) -> int:
        return mujoco.mj_name2id(self.sys.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)

    def ctrl(self, action: jax.Array) -> jax.Array:
        """[-1, 1] -> the actuators' ctrlrange."""
        return self._ctrl_lo + 0.5 * (jnp.clip(action, -1.0, 1.0) + 1.0) * (
            self._ctrl_hi - self._ctrl_lo
        )

    def reset_state(self, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        """gymnasium's reset noise around init_qpos and a zero init_qvel."""
        k1, k2 = jax.random.split(rng)
        nq, nv = self.sys.q_size(), self.sys.qd_size()
        c = self.reset_noise
        q = self.q0 + jax.random.uniform(k1, (nq,), minval=-c, maxval=c)
        if self.normal_qvel:
            return q, c * jax.random.normal(k2, (nv,))
        return q, jax.random.uniform(k2, (nv,), minval=-c, maxval=c)

    def reset(self, rng: jax.Array) -> State:
        ps = self.init(*self.reset_state(rng))
        zero = jnp.zeros((), jnp.float32)
        return State(ps, self.reset_obs(ps), zero, zero, {})

    def init(self, q: jax.Array, qd: jax.Array) -> Any:
        """pipeline_init, qpos kept as given: MJX's forward normalizes free joints' quaternions
        in qpos, MuJoCo's leaves qpos alone, so gymnasium's reset obs shows them as drawn (the
        next step normalizes them in both, with the same result)."""
        return self.pipeline_init(q, qd).replace(qpos=q, q=q)

    def reset_obs(self, ps: Any) -> jax.Array:
        return self.obs(ps)

    def step(self, state: State, action: jax.Array) -> State:
        ps0 = state.pipeline_state
        ps = self.pipeline_step(ps0, self.ctrl(action))
        obs = self.obs(ps)
        reward, done = self.reward_done(ps0, ps, obs, action)
        return state.replace(pipeline_state=ps, obs=obs, reward=reward, done=done)


class InvertedPendulumV4(_V4):
    """obs [qpos, qvel] (4); reward 1 a step; terminated when |qpos[1]| > 0.2 or the obs is not
    finite; reset qpos, qvel + U(-0.01, 0.01); frame skip 2."""

    xml, frame_skip, reset_noise = "inverted_pendulum.xml", 2, 0.01

    def obs(self, ps: Any) -> jax.Array:
        return jnp.concatenate([ps.q, ps.qd])

    def reward_done(self, ps0: Any, ps: Any, obs: jax.Array, action: jax.Array):
        bad = ~jnp.all(jnp.isfinite(obs)) | (jnp.abs(obs[1]) > 0.2)
        return jnp.ones((), jnp.float32), bad.astype(jnp.float32)


class HalfCheetahV4(_V4):
    """obs [qpos[1:], qvel] (17); reward dx/dt - 0.1 |a|^2 (a the action in ctrlrange, here
    [-1, 1]); never terminates; reset qpos + U(-0.1, 0.1), qvel + 0.1 N(0, 1); frame skip 5."""

    xml, frame_skip, reset_noise, normal_qvel = "half_cheetah.xml", 5, 0.1, True

    def obs(self, ps: Any) -> jax.Array:
        return jnp.concatenate([ps.q[1:], ps.qd])

    def reward_done(self, ps0: Any, ps: Any, obs: jax.Array, action: jax.Array):
        forward = (ps.q[0] - ps0.q[0]) / self.dt
        ctrl_cost = 0.1 * jnp.sum(jnp.square(self.ctrl(action)))
        return (forward - ctrl_cost).astype(jnp.float32), jnp.zeros((), jnp.float32)


class _Walker(_V4):
    """Hopper-v4 and Walker2d-v4: obs [qpos[1:], clip(qvel, -10, 10)]; reward dx/dt + 1 (the
    healthy reward: always paid, as the episode ends when unhealthy) - 1e-3 |a|^2; terminated
    when unhealthy (z = qpos[1], angle = qpos[2] outside their ranges; Hopper also any of
    [qpos, qvel][2:] outside (-100, 100)); reset qpos, qvel + U(-5e-3, 5e-3); frame skip 4."""

    frame_skip, reset_noise = 4, 5e-3
    z_range: tuple[float, float]
    angle_range: tuple[float, float]
    state_range: tuple[float, float] | None = None

    def obs(self, ps: Any) -> jax.Array:
        return jnp.concatenate([ps.q[1:], jnp.clip(ps.qd, -10.0, 10.0)])

    def reward_done(self, ps0: Any, ps: Any, obs: jax.Array, action: jax.Array):
        forward = (ps.q[0] - ps0.q[0]) / self.dt
        reward = forward + 1.0 - 1e-3 * jnp.sum(jnp.square(self.ctrl(action)))
        z, angle = ps.q[1], ps.q[2]
        healthy = (self.z_range[0] < z) & (z < self.z_range[1])
        healthy &= (self.angle_range[0] < angle) & (angle < self.angle_range[1])
        if self.state_range is not None:
            state = jnp.concatenate([ps.q, ps.qd])[2:]
            healthy &= jnp.all((self.state_range[0] < state) & (state < self.state_range[1]))
        return reward.astype(jnp.float32), (~healthy).astype(jnp.float32)


class HopperV4(_Walker):
    xml, z_range, angle_range, state_range = (
        "hopper.xml",
        (0.7, jnp.inf),
        (-0.2, 0.2),
        (-100.0, 100.0),
    )


class Walker2dV4(_Walker):
    xml, z_range, angle_range = "walker2d.xml", (0.8, 2.0), (-1.0, 1.0)


class ReacherV4(_V4):
    """obs [cos, sin of the two arm angles, the target's xy (qpos[2:]), the arm's qvel,
    fingertip - target body com] (11); reward -|fingertip - target| (read BEFORE the step, as
    v4 does) - |a|^2; never terminates; frame skip 2; gymnasium's TimeLimit is 50 steps (the
    Reacher-v4 preset's episode_length). Reset: qpos + U(-0.1, 0.1), qvel + U(-5e-3, 5e-3),
    then the target's qpos := goal, its qvel := 0.

    gymnasium draws the goal by rejection: U(-0.2, 0.2)^2 until |goal| < 0.2, i.e. uniform on
    the open disc of radius 0.2. Here it is drawn from that law directly: radius 0.2 sqrt(u)
    (so P(r <= x) = (x / 0.2)^2, the area fraction of the disc of radius x), angle 2 pi v, u
    and v uniform in [0, 1); r < 0.2 always, as u < 1."""

    xml, frame_skip = "reacher.xml", 2

    def reset_state(self, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        k1, k2, k3, k4 = jax.random.split(rng, 4)
        nq, nv = self.sys.q_size(), self.sys.qd_size()
        q = self.q0 + jax.random.uniform(k1, (nq,), minval=-0.1, maxval=0.1)
        r = 0.2 * jnp.sqrt(jax.random.uniform(k3))
        angle = 2 * jnp.pi * jax.random.uniform(k4)
        q = q.at[-2:].set(r * jnp.stack([jnp.cos(angle), jnp.sin(angle)]))
        qd = jax.random.uniform(k2, (nv,), minval=-5e-3, maxval=5e-3)
        return q, qd.at[-2:].set(0.0)

    def tip_to_target(self, ps: Any) -> jax.Array:
        return ps.xipos[self.body("fingertip")] - ps.xipos[self.body("target")]

    def obs(self, ps: Any) -> jax.Array:
        theta = ps.q[:2]
        return jnp.concatenate(
            [jnp.cos(theta), jnp.sin(theta), ps.q[2:], ps.qd[:2], self.tip_to_target(ps)]
        )

    def reward_done(self, ps0: Any, ps: Any, obs: jax.Array, action: jax.Array):
        dist = jnp.linalg.norm(self.tip_to_target(ps0))
        reward = -dist - jnp.sum(jnp.square(self.ctrl(action)))
        return reward.astype(jnp.float32), jnp.zeros((), jnp.float32)


TASKS_V4 = {
    "InvertedPendulum-v4": InvertedPendulumV4,
    "HalfCheetah-v4": HalfCheetahV4,
    "Hopper-v4": HopperV4,
    "Walker2d-v4": Walker2dV4,
    "Reacher-v4": ReacherV4,
}  # gym_v4_contact adds Ant-v4 and Humanoid-v4 on import (below)


def register() -> None:
    """Make the v4 tasks known to brax.envs.get_environment under their gymnasium names."""
    from brax import envs as brax_envs

    for name, cls in TASKS_V4.items():
        brax_envs.register_environment(name, cls)


from envs import gym_v4_contact  # noqa: E402,F401  (fills in TASKS_V4; imports _V4 from here)
