"""gymnasium's v4 tasks on MJX (envs/gym_v4.py, envs/gym_v4_contact.py) against gymnasium's own
CPU envs: from the same state (re-synced before every step, so the comparison measures one
step's definitions and physics, not the divergence of two chaotic trajectories), the same
action; observations, rewards and terminations agree within the stated tolerances (MJX in
float32 against MuJoCo's C code in float64). Where the obs holds contact forces (cfrc_ext),
that part has its own, measured, tolerance."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.base import State

gymnasium = pytest.importorskip("gymnasium")

from envs import gym_v4  # noqa: E402

# name -> (steps, obs atol, obs rtol, reward atol, obs dim, cfrc_ext slice of the obs, its atol).
# Measured on a CPU (optimised build) over these steps, the worst gaps of obs (the cfrc_ext part
# apart) / cfrc_ext / reward: pendulum 2.8e-7 / - / 0; cheetah 2.5e-4 / - / 6.8e-6; hopper 3.8e-6 /
# - / 1.3e-5; walker 5.2e-5 / - / 2.9e-6; reacher 4.1e-6 / - / 8.7e-8; humanoid (MJX's Newton solver
# against gymnasium's PGS; 3 episodes end in these steps) 4.6e-5 / 0.15 (of forces up to ~1e3) /
# 2.0e-5. Ant as gymnasium ships it (RK4, pyramidal friction cones): 1.1 / 2.0 / 0.13, with half the
# steps above 1e-3: MuJoCo's C code and MJX orient the contact frame's tangents differently (C along
# the capsule, MJX along the plane's axes), and a pyramidal cone is not symmetric about the normal,
# so sliding contacts get other friction forces. That part of the physics MJX does not match; its
# bounds here are the measured ones (2.0: the whole range of the clipped forces), and
# test_ant_definitions_exact checks the definitions where the physics does agree.
CASES = {
    "InvertedPendulum-v4": (300, 1e-5, 1e-5, 0.0, 4, None, 0.0),
    "HalfCheetah-v4": (300, 1e-3, 1e-3, 1e-4, 17, None, 0.0),
    "Hopper-v4": (300, 1e-3, 1e-3, 1e-3, 11, None, 0.0),
    "Walker2d-v4": (300, 1e-3, 1e-3, 1e-3, 17, None, 0.0),
    "Reacher-v4": (300, 1e-5, 1e-5, 1e-6, 11, None, 0.0),
    "Humanoid-v4": (100, 1e-3, 1e-3, 1e-3, 376, slice(-84, None), 0.5),
    "Ant-v4": (300, 2.0, 0.0, 0.3, 111, slice(27, None), 2.0),
}
KWARGS = {"Ant-v4": {"use_contact_forces": True}}


def compare(name, steps, adapt=None, dtype=jnp.float32, check=None):
    """Step gymnasium's env and ours from gymnasium's state each step; `check(t, obs, obs_r,
    reward, reward_r, done, term_r)` at each step. `adapt(mj_model)` changes both models."""

    class Ours(gym_v4.TASKS_V4[name]):
        def adapt(self, mj):
            super().adapt(mj)
            if adapt is not None:
                adapt(mj)

    ours = Ours()
    ref = gymnasium.make(name, **KWARGS.get(name, {})).unwrapped
    if adapt is not None:
        adapt(ref.model)
    obs_r, _ = ref.reset(seed=0)
    rng = np.random.default_rng(0)
    lo, hi = ref.action_space.low, ref.action_space.high

    def sync_step(q, qd, a):  # our reset obs at gymnasium's state, and the step from it
        ps = ours.init(q, qd)
        zero = jnp.zeros((), jnp.float32)
        state = State(ps, ours.reset_obs(ps), zero, zero, {})
        return state.obs, ours.step(state, a)

    step = jax.jit(sync_step)  # compiling it is most of the test's time
    first = True
    for t in range(steps):
        qpos, qvel = ref.data.qpos.copy(), ref.data.qvel.copy()
        # gymnasium's pre-step body positions (xipos, read by the rewards) are those of the last
        # substep's start, not of qpos; make them qpos's, as in our re-synced state (the physics
        # is unchanged: mj_step begins with this mj_forward).
        mujoco.mj_forward(ref.model, ref.data)
        action = rng.uniform(-1, 1, size=lo.shape) * (1.0 if "Cheetah" in name else 0.3)
        obs0, new = step(jnp.asarray(qpos, dtype), jnp.asarray(qvel, dtype),
                         jnp.asarray(action, dtype))  # fmt: skip
        if first:  # the reset obs (cfrc_ext: 0 in gymnasium's, at reset)
            np.testing.assert_allclose(np.asarray(obs0, np.float64), obs_r, atol=1e-5, rtol=1e-5)
            first = False
        obs_r, rew_r, term_r, _, _ = ref.step(lo + 0.5 * (action + 1) * (hi - lo))
        check(t, np.asarray(new.obs, np.float64), obs_r, float(new.reward), rew_r,
              bool(new.done > 0.5), term_r)  # fmt: skip
        if term_r:
            obs_r, _ = ref.reset(seed=t + 1)
            first = True


@pytest.mark.parametrize("name", list(CASES))
def test_matches_gymnasium_step_by_step(name):
    steps, atol, rtol, ratol, dim, contact, catol = CASES[name]
    keep = np.ones(dim, bool)
    if contact is not None:
        keep[contact] = False
    worst = np.zeros(4)  # obs (the rest), its gap / (1 + |obs|), the cfrc_ext part, reward

    def check(t, obs, obs_r, rew, rew_r, done, term_r):
        assert obs.shape == obs_r.shape == (dim,)
        gap = np.abs(obs - obs_r)
        rel = gap[keep] / (1 + np.abs(obs_r[keep]))
        now = [gap[keep].max(), rel.max(), gap[~keep].max(initial=0.0), abs(rew - rew_r)]
        worst[:] = np.maximum(worst, now)
        assert done == term_r, (t, obs_r)
        msg = f"{name} step {t}"
        np.testing.assert_allclose(obs[keep], obs_r[keep], atol=atol, rtol=rtol, err_msg=msg)
        np.testing.assert_allclose(obs[~keep], obs_r[~keep], atol=catol, rtol=0, err_msg=msg)
        assert abs(rew - rew_r) <= ratol + 1e-6 * abs(rew_r), (t, rew, rew_r)

    compare(name, steps, check=check)
    print(f"{name}: worst |obs gap| {worst[0]:.2e} (/(1+|obs|) {worst[1]:.2e}), "
          f"cfrc_ext part {worst[2]:.2e}, reward {worst[3]:.2e}")  # fmt: skip


def test_ant_definitions_exact():
    """Ant-v4's obs, reward and termination as gymnasium defines them, where MJX's physics and
    MuJoCo's agree: elliptic friction cones (symmetric about the normal, so the tangent frames
    no longer matter) and Euler's integrator (MJX's RK4 stages and the C ones' solver runs end
    ~1e-8 apart, which contacts amplify), both models alike, in float64. Measured over these
    300 steps, the worst gaps of obs (qpos, qvel) / cfrc_ext / reward: 5.7e-5 / 2.9e-4 / 4.4e-6
    (float32 gives 0.9 / 1.5 / 5e-3 at a few contact events)."""

    def adapt(mj):
        mj.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        mj.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER

    worst = np.zeros(3)

    def check(t, obs, obs_r, rew, rew_r, done, term_r):
        assert obs.shape == obs_r.shape == (111,) and done == term_r, t
        gap = np.abs(obs - obs_r)
        worst[:] = np.maximum(worst, [gap[:27].max(), gap[27:].max(), abs(rew - rew_r)])
        np.testing.assert_allclose(obs[:27], obs_r[:27], atol=2e-4, rtol=0, err_msg=str(t))
        np.testing.assert_allclose(obs[27:], obs_r[27:], atol=1e-3, rtol=0, err_msg=str(t))
        assert abs(rew - rew_r) <= 2e-5, (t, rew, rew_r)

    with jax.enable_x64(True):
        compare("Ant-v4", 300, adapt=adapt, dtype=jnp.float64, check=check)
    print(f"Ant-v4 (elliptic, Euler, float64): worst |obs gap| {worst[0]:.2e}, "
          f"cfrc_ext part {worst[1]:.2e}, reward {worst[2]:.2e}")  # fmt: skip


def test_reacher_goal_uniform_in_disc():
    """gymnasium's rejection sampler's law, uniform on the disc of radius 0.2: |goal| < 0.2,
    E|goal|^2 = 0.2^2 / 2, P(|goal| < 0.1) = 1/4, mean 0; the target starts at rest."""
    env = gym_v4.TASKS_V4["Reacher-v4"]()
    q, qd = jax.vmap(env.reset_state)(jax.random.split(jax.random.PRNGKey(0), 20_000))
    goal = np.asarray(q[:, -2:], np.float64)
    r2 = np.sum(goal**2, axis=1)
    assert r2.max() < 0.04 and np.all(np.asarray(qd[:, -2:]) == 0)
    assert abs(r2.mean() - 0.02) < 3e-4 and abs(np.mean(r2 < 0.01) - 0.25) < 0.01
    assert np.all(np.abs(goal.mean(axis=0)) < 3e-3)
