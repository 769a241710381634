"""Tests for envs/: registry, dtype-stable state trees, auto-reset semantics, toy tasks."""

import ctypes.util
import math
import os

# conftest asks for MUJOCO_GL=osmesa, but `import mujoco` crashes outright when libOSMesa is
# not installed. Nothing here renders, so fall back to EGL in that case only.
if os.environ.get("MUJOCO_GL") == "osmesa" and ctypes.util.find_library("OSMesa") is None:
    os.environ["MUJOCO_GL"] = "egl"

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.base import EnvState

N = 4
BRAX_TASKS = (
    "ant",
    "halfcheetah",
    "hopper",
    "humanoid",
    "inverted_pendulum",
    "reacher",
    "walker2d",
)
# Observation / action sizes of the Brax MJX tasks as documented by Brax
# (ant excludes contact forces by default).
BRAX_SIZES = {
    "ant": (27, 8),
    "halfcheetah": (17, 6),
    "hopper": (11, 3),
    "humanoid": (244, 17),
    "inverted_pendulum": (4, 1),
    "reacher": (11, 2),
    "walker2d": (17, 6),
}


class Jitted:
    """An env with its reset/step compiled once, shared by every test of the module."""

    def __init__(self, env):
        self.env = env
        self.reset = jax.jit(env.reset, static_argnums=1)
        self.step = jax.jit(env.step)


@pytest.fixture(scope="module")
def pendulum() -> Jitted:
    return Jitted(envs.make("inverted_pendulum"))


@pytest.fixture(scope="module")
def brax_single_step(pendulum):
    return jax.jit(pendulum.env.brax_env.step)


def leaf_specs(tree):
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, [(x.shape, x.dtype, x.weak_type) for x in leaves]


def reset_step_specs(env, n=N):
    key = jax.random.PRNGKey(0)
    r = jax.eval_shape(lambda k: env.reset(k, n), key)
    s = jax.eval_shape(env.step, r, jax.ShapeDtypeStruct((n, env.action_size), jnp.float32))
    return r, s


def take(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def is_reset_obs(obs) -> bool:
    # inverted_pendulum resets to q = 0 + U(-0.01, 0.01), qd = U(-0.01, 0.01); obs = [q, qd].
    return bool(np.all(np.abs(np.asarray(obs)) <= 0.01))


# ---------------------------------------------------------------------------------------------
# registry


def test_names_lists_all_tasks():
    v4 = {"InvertedPendulum-v4", "HalfCheetah-v4", "Hopper-v4", "Walker2d-v4", "Reacher-v4"}
    v4 |= {"Ant-v4", "Humanoid-v4"}  # gymnasium's
    dmc = {n for n in envs.names() if envs.family(n) == "playground"}  # envs/playground.py
    assert dmc == {f"dmc/{n}" for n in envs.DMC_NAMES} and len(dmc) == 25
    toys = {"multimodal", "point", "cartpole"}
    assert set(envs.names()) == set(BRAX_TASKS) | toys | v4 | dmc
    assert len(envs.names()) == len(set(BRAX_TASKS) | toys | v4 | dmc)


def test_unknown_name_raises_with_valid_list():
    with pytest.raises(ValueError) as err:
        envs.make("nope")
    msg = str(err.value)
    assert "'nope'" in msg and "\n" not in msg
    for name in envs.names():
        assert name in msg


def test_brax_sizes_match_brax():
    for name in BRAX_TASKS:
        env = envs.make(name)
        assert env.name == name
        assert env.episode_length == 1000
        assert env.action_size == env.brax_env.action_size == BRAX_SIZES[name][1], name
    # Tracing a reset costs ~1 s per task, so the observation size is checked on a subset.
    for name in ("ant", "hopper", "inverted_pendulum"):
        assert envs.make(name).obs_size == BRAX_SIZES[name][0], name


def test_make_returns_vecenv_and_forwards_episode_length():
    env = envs.make("inverted_pendulum", episode_length=7)
    assert isinstance(env, envs.VecEnv)
    assert env.episode_length == 7
    assert isinstance(envs.make("point", episode_length=3), envs.VecEnv)
    assert envs.make("point", episode_length=3).episode_length == 3
    assert envs.make("multimodal").episode_length == 1


# ---------------------------------------------------------------------------------------------
# pytree / dtype stability


@pytest.mark.parametrize("name", ["inverted_pendulum", "ant", "point", "cartpole", "multimodal"])
def test_reset_and_step_trees_identical(name):
    env = envs.make(name)
    r, s = reset_step_specs(env)
    r_def, r_leaves = leaf_specs(r)
    s_def, s_leaves = leaf_specs(s)
    assert r_def == s_def
    assert r_leaves == s_leaves
    assert not any(weak for _, _, weak in r_leaves)
    assert r.obs.shape == (N, env.obs_size) and r.obs.dtype == jnp.float32
    assert r.reward.dtype == jnp.float32 and r.terminated.dtype == jnp.bool_
    assert r.step_count.dtype == jnp.int32 and r.done_length.dtype == jnp.int32


# ---------------------------------------------------------------------------------------------
# brax auto-reset semantics (inverted_pendulum, the cheapest MJX task)


def test_reset_state(pendulum):
    s = pendulum.reset(jax.random.PRNGKey(1), N)
    assert s.obs.shape == (N, 4)
    np.testing.assert_array_equal(s.next_obs, s.obs)
    assert is_reset_obs(s.obs)
    assert len({tuple(np.asarray(o).tolist()) for o in s.obs}) == N  # independent draws
    assert not s.terminated.any() and not s.truncated.any() and not s.nan.any()
    np.testing.assert_array_equal(s.reward, 0.0)
    np.testing.assert_array_equal(s.step_count, 0)


def test_a_program_resetting_twice_traces_the_physics_once(monkeypatch):
    """Init resets its envs and then the eval slots: one trace of the task's reset (the physics'
    forward pass) serves both calls (the second would trace it again without reset's jit)."""
    from brax.envs.inverted_pendulum import InvertedPendulum

    traced = []
    reset = InvertedPendulum.reset
    counted = lambda self, rng: traced.append(1) or reset(self, rng)
    monkeypatch.setattr(InvertedPendulum, "reset", counted)
    env = envs.make("inverted_pendulum")
    assert env.obs_size == 4 and len(traced) == 1  # the state's shapes, traced
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    both = jax.eval_shape(jax.jit(lambda k: (env.reset(k, N), env.reset(k, 2 * N))), key)
    assert both[0].obs.shape == (N, 4) and both[1].obs.shape == (2 * N, 4)
    assert len(traced) <= 2


def test_termination_keeps_final_observation(pendulum, brax_single_step):
    # Constant pushes of different size/sign so the envs fall at different steps.
    action = jnp.array([[1.0], [-1.0], [0.3], [-0.3]], jnp.float32)
    state = pendulum.reset(jax.random.PRNGKey(2), N)
    returns = np.zeros(N)
    lengths = np.zeros(N, int)
    checked = np.zeros(N, bool)
    for _ in range(200):
        prev = state
        state = pendulum.step(prev, action)
        returns += np.asarray(state.reward)
        lengths += 1
        assert not state.nan.any() and not state.truncated.any()
        for i in range(N):
            if not state.terminated[i]:
                np.testing.assert_array_equal(state.next_obs[i], state.obs[i])
                assert state.step_count[i] == lengths[i]
                assert state.done_return[i] == 0.0 and state.done_length[i] == 0
                continue
            # Independent reference: brax's own single-env step from the same physics.
            ref = brax_single_step(take(prev.physics, i), action[i])
            assert float(ref.done) == 1.0
            np.testing.assert_allclose(state.next_obs[i], ref.obs, rtol=1e-5, atol=1e-6)
            assert abs(float(state.next_obs[i, 1])) > 0.2  # brax's fall criterion
            assert is_reset_obs(state.obs[i])
            assert not np.allclose(state.obs[i], state.next_obs[i])
            assert state.step_count[i] == 0 and state.episode_return[i] == 0.0
            assert state.done_length[i] == lengths[i]
            np.testing.assert_allclose(state.done_return[i], returns[i], rtol=1e-6)
            # The reset physics must agree with the reset observation.
            np.testing.assert_array_equal(state.physics.obs[i], state.obs[i])
            returns[i], lengths[i] = 0.0, 0
            checked[i] = True
        if checked.all():
            break
    assert checked.all(), "not every pendulum fell within 200 steps"


def test_truncation(pendulum):
    env5 = envs.make("inverted_pendulum", episode_length=5)
    assert env5.episode_length == 5
    step5 = jax.jit(env5.step)
    zero = jnp.zeros((N, 1), jnp.float32)
    # reset() does not depend on episode_length; reusing the compiled one saves a compile.
    s5 = s_long = pendulum.reset(jax.random.PRNGKey(3), N)
    for t in range(1, 6):
        s5 = step5(s5, zero)
        s_long = pendulum.step(s_long, zero)
        assert not s5.terminated.any() and not s5.nan.any()
        if t < 5:
            assert not s5.truncated.any()
            np.testing.assert_array_equal(s5.step_count, t)
            np.testing.assert_array_equal(s5.obs, s5.next_obs)
    assert s5.truncated.all()
    assert not s_long.truncated.any() and not s_long.terminated.any()
    # The 5th-step observation, as reached by the same physics without a time limit.
    np.testing.assert_allclose(s5.next_obs, s_long.obs, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(s5.done_length, 5)
    np.testing.assert_allclose(s5.done_return, 5.0)  # +1 per upright step
    np.testing.assert_array_equal(s5.step_count, 0)
    np.testing.assert_array_equal(s5.episode_return, 0.0)
    for i in range(N):
        assert is_reset_obs(s5.obs[i])
        assert not np.allclose(s5.obs[i], s5.next_obs[i])


def test_nan_env_is_reset_and_isolated(pendulum):
    state = pendulum.reset(jax.random.PRNGKey(4), N)
    action = jnp.full((N, 1), 0.1, jnp.float32)
    state = pendulum.step(state, action)  # step_count 1 everywhere
    ps = state.physics.pipeline_state
    bad = state.replace(
        physics=state.physics.replace(pipeline_state=ps.replace(qpos=ps.qpos.at[1, 1].set(jnp.nan)))
    )
    clean_out = pendulum.step(state, action)
    bad_out = pendulum.step(bad, action)

    np.testing.assert_array_equal(bad_out.nan, [False, True, False, False])
    assert not clean_out.nan.any()
    for field in ("obs", "next_obs", "reward", "episode_return", "done_return"):
        assert np.isfinite(np.asarray(getattr(bad_out, field))).all(), field
    assert not bad_out.terminated[1] and not bad_out.truncated[1]
    assert bad_out.reward[1] == 0.0
    np.testing.assert_array_equal(bad_out.next_obs[1], 0.0)
    assert bad_out.step_count[1] == 0 and bad_out.episode_return[1] == 0.0
    assert bad_out.done_return[1] == 0.0 and bad_out.done_length[1] == 0
    assert is_reset_obs(bad_out.obs[1])
    assert np.isfinite(np.asarray(bad_out.physics.pipeline_state.qpos[1])).all()

    # The other envs are untouched but for their reset pool, which the NaN env's finish drew
    # (the pool starts empty): each row's own next episode.
    rows = np.array([0, 2, 3])
    assert_rows_equal(bad_out, clean_out, rows, skip=POOL)
    assert bad_out.next_fresh[rows].all() and not clean_out.next_fresh.any()


# ---------------------------------------------------------------------------------------------
# toy tasks


def test_multimodal_reward_values():
    env = envs.make("multimodal")
    assert (env.obs_size, env.action_size, env.episode_length) == (1, 1, 1)
    s = env.reset(jax.random.PRNGKey(0), 3)
    np.testing.assert_array_equal(s.obs, 1.0)
    s = env.step(s, jnp.array([[0.6], [-0.6], [0.0]]))
    far = math.exp(-(1.2**2) / (2 * 0.1**2))  # the other bump's contribution at an optimum
    np.testing.assert_allclose(s.reward, [1.0 + far, 1.0 + far, 2 * math.exp(-18)], rtol=1e-5)
    assert s.terminated.all() and not s.truncated.any()
    np.testing.assert_array_equal(s.done_length, 1)
    np.testing.assert_array_equal(s.done_return, s.reward)
    np.testing.assert_array_equal(s.next_obs, 1.0)
    np.testing.assert_array_equal(s.obs, 1.0)


def test_multimodal_2d():
    env = envs.make("multimodal", action_dim=2)
    assert env.action_size == 2
    s = env.step(env.reset(jax.random.PRNGKey(0), 3), jnp.array([[0.6, 0], [-0.6, 0], [0, 0.6]]))
    # At (0, 0.6) both bumps are sqrt(0.72) away: 2 * exp(-0.72 / 0.02).
    np.testing.assert_allclose(s.reward, [1.0, 1.0, 2 * math.exp(-36)], rtol=1e-5)


def test_point_terminates_outside_radius():
    env = envs.make("point")
    assert (env.obs_size, env.action_size) == (4, 2)
    step = jax.jit(env.step)
    s = env.reset(jax.random.PRNGKey(0), 3)
    assert np.all(np.abs(np.asarray(s.obs[:, :2])) <= 1.0)
    np.testing.assert_array_equal(s.obs[:, 2:], 0.0)
    push = jnp.array([[1.0, 0.0], [0.0, -1.0], [0.0, 0.0]])
    fell = np.zeros(3, bool)
    for _ in range(300):
        s = step(s, push)
        pos = np.asarray(s.next_obs[:, :2])
        dist = np.linalg.norm(pos, axis=1)
        expected_r = -dist - 0.01 * np.sum(np.asarray(push) ** 2, axis=1)
        np.testing.assert_allclose(s.reward, expected_r, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(s.terminated, dist > 5.0)
        for i in np.flatnonzero(s.terminated):
            assert np.all(np.abs(np.asarray(s.obs[i, :2])) <= 1.0) and s.step_count[i] == 0
            fell[i] = True
        if fell[:2].all():
            break
    assert fell[:2].all() and not fell[2]  # the unforced point stays near the origin


def test_cartpole_steps_as_gymnasiums_cartpole():
    """CartPole's force -> state map against gymnasium's CartPole (Euler, the same equations) at
    our dt and force, for actions +-1 (gymnasium's two discrete forces), over whole episodes; the
    termination at |theta| > 0.2 rad or |x| > 2.4 m, and the next episode's start."""
    gym_cartpole = pytest.importorskip("gymnasium.envs.classic_control.cartpole")
    env = envs.make("cartpole")
    assert (env.obs_size, env.action_size) == (4, 1)
    ref = gym_cartpole.CartPoleEnv()
    ref.tau, ref.force_mag = env.dt, env.force
    ref.theta_threshold_radians, ref.x_threshold = 1e9, 1e9  # ours decides termination
    step = jax.jit(env.step)
    s = env.reset(jax.random.PRNGKey(0), 2)
    assert np.all(np.abs(np.asarray(s.obs)) <= 0.05)
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(200):
        signs = rng.choice([-1.0, 1.0], size=2)
        want = []
        for i in range(2):
            ref.state = np.asarray(s.obs[i], np.float64)[[0, 2, 1, 3]]  # gym: x, x', th, th'
            x, x_dot, th, th_dot = ref.step(int(signs[i] > 0))[0]
            want.append([x, th, x_dot, th_dot])
        s = step(s, jnp.asarray(signs[:, None], jnp.float32))
        want = np.array(want)
        np.testing.assert_allclose(s.next_obs, want, rtol=1e-4, atol=1e-5)
        fell = (np.abs(want[:, 1]) > 0.2) | (np.abs(want[:, 0]) > 2.4)
        np.testing.assert_array_equal(s.terminated, fell)
        np.testing.assert_array_equal(s.reward, 1.0)
        for i in np.flatnonzero(fell):
            assert np.all(np.abs(np.asarray(s.obs[i])) <= 0.05) and s.step_count[i] == 0
        ended += int(fell.sum())
    assert ended >= 4  # random pushes fell the pole within a few dozen steps, several times


def test_point_truncates_and_scans():
    env = envs.make("point", episode_length=3)
    s0 = env.reset(jax.random.PRNGKey(5), 2)

    def body(s, _):
        s = env.step(s, jnp.zeros((2, 2)))
        return s, (s.truncated, s.done_length)

    _, (trunc, lengths) = jax.lax.scan(body, s0, None, length=7)
    np.testing.assert_array_equal(trunc[:, 0], [0, 0, 1, 0, 0, 1, 0])
    np.testing.assert_array_equal(lengths[:, 1], [0, 0, 3, 0, 0, 3, 0])


@pytest.mark.bitwise  # two programs, every leaf bit for bit
@pytest.mark.parametrize("name", ["inverted_pendulum"])
def test_fused_substeps_give_brax_pipeline_results(name):
    # Brax's conversions once per env step instead of after each of n_frames substeps: the same
    # physics states as Brax's own pipeline step, every leaf bit for bit (checked by hand for
    # 30 steps of 4 envs of ant and hopper too; the pendulum is the cheapest to compile here).
    fused = envs.make(name, fused_substeps=True).brax_env
    plain = envs.make(name, fused_substeps=False).brax_env
    assert fused._n_frames > 1 and fused.pipeline_step is not plain.pipeline_step
    actions = jax.random.uniform(jax.random.PRNGKey(1), (12, 2, plain.action_size), minval=-1)

    def roll(benv):
        ps0 = jax.vmap(plain.reset)(jax.random.split(jax.random.PRNGKey(0), 2)).pipeline_state
        step = jax.vmap(benv.pipeline_step)
        return jax.lax.scan(lambda ps, a: (lambda n: (n, n))(step(ps, a)), ps0, actions)[1]

    a, b = jax.jit(lambda: roll(fused))(), jax.jit(lambda: roll(plain))()
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_reset_pool_starts_every_episode_from_its_own_draw():
    # Episode k of env i starts from the draw keyed by (i, k), whenever the pool drew it; no
    # two episodes share a start. Envs 0-1 truncate every 3 steps, the others are pushed out
    # of the radius at other times, so the pool is used and redrawn at different steps.
    from envs.base import episode_keys
    from envs.toy import PointMass

    env = PointMass(episode_length=3, radius=1.6)
    n = 4
    state = jax.jit(env.reset, static_argnums=1)(jax.random.PRNGKey(3), n)
    step = jax.jit(env.step)
    push = jnp.array([[0, 0], [0, 0], [20.0, 0], [0, -20.0]], jnp.float32)
    starts = {(i, 0): np.asarray(state.obs[i]) for i in range(n)}
    for _ in range(14):
        state = step(state, push)
        for i in np.flatnonzero(np.asarray(state.terminated | state.truncated)):
            k = int(state.episode[i])
            want, _ = env._reset_physics(
                episode_keys(state.key, state.env_id[i : i + 1], state.episode[i : i + 1])
            )
            np.testing.assert_allclose(np.asarray(state.obs[i]), np.asarray(want[0]), atol=1e-7)
            starts[(int(i), k)] = np.asarray(state.obs[i])
    assert max(k for _, k in starts) >= 4  # several episodes per env, some pool redraws
    flat = np.stack(list(starts.values()))
    assert len(np.unique(flat.round(6), axis=0)) == len(flat)  # every start distinct


POOL = ("next_physics", "next_obs_start", "next_fresh")


def assert_rows_equal(a, b, rows, skip=()) -> None:
    """Every EnvState field but the key (and `skip`) holds the same values in these env rows of
    a and b."""
    for field in EnvState.__dataclass_fields__:
        if field == "key" or field in skip:
            continue
        pairs = zip(jax.tree.leaves(getattr(a, field)), jax.tree.leaves(getattr(b, field)),
                    strict=True)  # fmt: skip
        for x, y in pairs:
            np.testing.assert_array_equal(np.asarray(x)[rows], np.asarray(y)[rows], field)
