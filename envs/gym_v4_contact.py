"""gymnasium's Ant-v4 (with its contact forces) and Humanoid-v4 on MJX: the v4 tasks whose
observations hold the bodies' external contact wrenches, `cfrc_ext` (gymnasium/envs/mujoco/
ant_v4.py, humanoid_v4.py). Kept apart from envs/gym_v4.py (which imports this module and lists
these tasks in its TASKS_V4) for the contact handling they share.

mjx.step does not fill cfrc_ext; gymnasium calls mj_rnePostConstraint after every step, so here
`obs` calls mjx.rne_postconstraint on the post-step state. Its rows follow MuJoCo's bodies,
the world body's (always 0) included, as v4's observations do. At reset gymnasium's cfrc_ext is
all 0 (mj_resetData, then mj_forward, which leaves it alone), and so is the reset obs here.
The physics is MJX's, not MuJoCo's C code: for Ant, whose legs slide on pyramidal friction
cones, the two orient the contact tangents differently and so differ in the friction forces
(tests/test_gym_v4.py has the measured gaps, and checks the definitions where they agree).
Only MJX's JAX implementation is supported (`physics='jax'`): the Warp pipeline
(envs/warp_pipeline.py) does not ask MuJoCo Warp for cfrc_ext.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from envs.gym_v4 import _V4, TASKS_V4


class _Contact(_V4):
    """A v4 task whose obs holds cfrc_ext: `obs_with(ps, cfrc_ext)` builds it."""

    def obs_with(self, ps: Any, cfrc_ext: jax.Array) -> jax.Array:
        raise NotImplementedError

    def obs(self, ps: Any) -> jax.Array:
        if ps.impl != mjx.Impl.JAX:  # MuJoCo Warp fills cfrc_ext only when its model says so
            raise NotImplementedError(f"{type(self).__name__} needs physics 'jax' (cfrc_ext)")
        return self.obs_with(ps, mjx.rne_postconstraint(self.sys, ps)._impl.cfrc_ext)

    def reset_obs(self, ps: Any) -> jax.Array:
        return self.obs_with(ps, jnp.zeros_like(ps._impl.cfrc_ext))


class AntV4(_Contact):
    """Ant-v4 with use_contact_forces=True. obs [qpos[2:], qvel, clip(cfrc_ext, -1, 1).flat]
    (13 + 14 + 14 x 6 = 111). reward: the torso's x velocity (its body com, before and after
    the step) + 1 (healthy; the episode ends when not) - 0.5 |a|^2 - 5e-4 |clip(cfrc_ext)|^2
    (the same clipped forces as in the obs). Terminated when [qpos, qvel] is not finite or z =
    qpos[2] is outside [0.2, 1.0]. Reset: qpos + U(-0.1, 0.1), qvel + 0.1 N(0, 1); frame
    skip 5."""

    xml, frame_skip, reset_noise, normal_qvel = "ant.xml", 5, 0.1, True

    def obs_with(self, ps: Any, cfrc_ext: jax.Array) -> jax.Array:
        return jnp.concatenate([ps.q[2:], ps.qd, jnp.clip(cfrc_ext, -1.0, 1.0).ravel()])

    def reward_done(self, ps0: Any, ps: Any, obs: jax.Array, action: jax.Array):
        torso = self.body("torso")
        forward = (ps.xipos[torso, 0] - ps0.xipos[torso, 0]) / self.dt
        ctrl_cost = 0.5 * jnp.sum(jnp.square(self.ctrl(action)))
        contact_cost = 5e-4 * jnp.sum(jnp.square(obs[27:]))
        reward = forward + 1.0 - ctrl_cost - contact_cost
        z = ps.q[2]
        finite = jnp.all(jnp.isfinite(ps.q)) & jnp.all(jnp.isfinite(ps.qd))
        healthy = finite & (0.2 <= z) & (z <= 1.0)
        return reward.astype(jnp.float32), (~healthy).astype(jnp.float32)


class HumanoidV4(_Contact):
    """obs [qpos[2:], qvel, cinert.flat, cvel.flat, qfrc_actuator, cfrc_ext.flat], world body
    rows included (22 + 23 + 140 + 84 + 23 + 84 = 376). reward: 1.25 x the x velocity of the
    mass centre (body_mass-weighted xipos, before and after the step) + 5 (healthy) - 0.1
    |ctrl|^2; v4 subtracts no contact cost. Terminated when z = qpos[2] is outside (1.0, 2.0).
    Reset: qpos, qvel + U(-0.01, 0.01); frame skip 5.

    The XML asks for MuJoCo's PGS solver (50 iterations), which MJX lacks; it runs with
    Newton's here (same iterations), on the same constraint problem (the gaps this leaves are
    measured in tests/test_gym_v4.py)."""

    xml, frame_skip, reset_noise = "humanoid.xml", 5, 0.01

    def adapt(self, mj: mujoco.MjModel) -> None:
        mj.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON

    def obs_with(self, ps: Any, cfrc_ext: jax.Array) -> jax.Array:
        parts = [ps.q[2:], ps.qd, ps._impl.cinert.ravel(), ps.cvel.ravel(), ps.qfrc_actuator]
        return jnp.concatenate([*parts, cfrc_ext.ravel()])

    def mass_centre_x(self, ps: Any) -> jax.Array:
        mass = jnp.asarray(self.sys.mj_model.body_mass)
        return jnp.sum(mass * ps.xipos[:, 0]) / jnp.sum(mass)

    def reward_done(self, ps0: Any, ps: Any, obs: jax.Array, action: jax.Array):
        forward = (self.mass_centre_x(ps) - self.mass_centre_x(ps0)) / self.dt
        reward = 1.25 * forward + 5.0 - 0.1 * jnp.sum(jnp.square(self.ctrl(action)))
        z = ps.q[2]
        healthy = (1.0 < z) & (z < 2.0)
        return reward.astype(jnp.float32), (~healthy).astype(jnp.float32)


TASKS_V4.update({"Ant-v4": AntV4, "Humanoid-v4": HumanoidV4})
