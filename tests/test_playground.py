"""MuJoCo Playground's DM Control suite as `dmc/<name>` (envs/playground.py): the registry, and
our batched env against Playground's own env driven directly (jit of its vmapped reset/step),
episode bookkeeping included (auto-reset, truncation at a short episode_length, NaN states)."""

import functools
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_envs import POOL, assert_rows_equal, leaf_specs, reset_step_specs

import envs
from envs.base import EnvState, episode_keys, initial_state, strong

playground = pytest.importorskip("mujoco_playground")
dmc = playground.dm_control_suite

N = 2
EPISODE = 20  # a short time limit: 3 episodes in the compared steps
STEPS = 60
# The bit-for-bit comparison runs on a task without contacts (cartpole: the cheapest to compile);
# the wrapper's code is the same for every task (CheetahRun and WalkerRun matched as exactly when
# checked by hand; cheetah's three programs compile for ~1.5 min on a CPU, too long for the
# suite). What differs by task is the trees' dtypes (cheetah's reset sets a weakly typed
# data.time, some rewards come out weakly typed): test_trees_are_dtype_stable traces both.
TASKS = ("CartpoleSwingup",)
SPEC_TASKS = ("CartpoleSwingup", "CheetahRun")


class Task:
    """Our env of one task at episode_length EPISODE (its step jitted), and Playground's own env
    of that task, a separate instance, driven directly: jit of its vmapped reset and step."""

    def __init__(self, own: str) -> None:
        self.env = envs.make(f"dmc/{own}", episode_length=EPISODE)
        self.step = jax.jit(self.env.step)
        ref = dmc.load(own, config_overrides={"impl": "jax"})
        # strong(): cheetah's reset sets a weakly typed data.time, and a jitted step would
        # compile again for the strongly typed state its own steps return.
        self.ref_reset = jax.jit(lambda keys: strong(jax.vmap(ref.reset)(keys)))
        self.ref_step = jax.jit(jax.vmap(ref.step))

    def ref_start(self, key: jax.Array, episode: int):
        """Playground's initial states of episode `episode` of envs 0..N-1, at the keys our
        env draws them with."""
        env_id = jnp.arange(N, dtype=jnp.int32)
        return self.ref_reset(episode_keys(key, env_id, jnp.full((N,), episode, jnp.int32)))

    def start(self, key: jax.Array) -> EnvState:
        """Our initial EnvState, from Playground's draws of episode 0 (as envs.base.reset_batch
        draws them; the reset pool is drawn at the first finish): the tasks' resets are slow to
        compile, so only test_reset_draws_playgrounds_initial_states compiles ours, for one task."""
        first = strong(self.ref_start(key, 0), self.env._single_spec)
        return initial_state(first, first.obs, key, jnp.arange(N, dtype=jnp.int32))


@functools.cache
def get_task(own: str) -> Task:
    return Task(own)  # one per task: its programs compile once for all the tests


@pytest.fixture(scope="module", params=TASKS)
def task(request) -> Task:
    return get_task(request.param)


def test_names_are_playgrounds_dm_control_suite():
    assert set(envs.DMC_NAMES) == set(dmc.ALL_ENVS)
    dmc_names = {n for n in envs.names() if envs.family(n) == "playground"}
    assert dmc_names == {f"dmc/{n}" for n in dmc.ALL_ENVS}


def test_physics_choice_and_refusals(monkeypatch):
    assert envs.resolve_physics("dmc/CheetahRun", "auto", "cpu") == "jax"
    assert envs.resolve_physics("dmc/CheetahRun", "jax", "gpu") == "jax"
    with pytest.raises(ValueError, match="worlds"):
        envs.make("dmc/CartpoleSwingup", physics="warp")
    with pytest.raises(ValueError, match="physics"):
        envs.make("dmc/CartpoleSwingup", physics="cpu")
    # Without Playground installed: one line naming the package to install.
    monkeypatch.setitem(sys.modules, "mujoco_playground", None)
    with pytest.raises(ValueError, match="pip install playground") as err:
        envs.make("dmc/CheetahRun")
    assert "\n" not in str(err.value)


@pytest.mark.bitwise  # Playground's own programs, bit for bit
def test_matches_playground_with_auto_reset_and_truncation(task):
    """STEPS steps of random actions: every next_obs and reward is Playground's own (bitwise),
    each env truncates at EPISODE steps, and its next episode starts from Playground's reset at
    that episode's key (episode_keys(key, env, k)), the final observation kept in next_obs."""
    env = task.env
    assert env.episode_length == EPISODE
    key = jax.random.PRNGKey(7)
    state, ref = task.start(key), task.ref_start(key, 0)
    assert state.obs.shape == ref.obs.shape == (N, env.obs_size)
    actions = jax.random.uniform(jax.random.PRNGKey(8), (STEPS, N, env.action_size), minval=-1.0)
    ret = np.zeros(N, np.float32)
    for t in range(1, STEPS + 1):
        state = task.step(state, actions[t - 1])
        ref = task.ref_step(ref, actions[t - 1])
        np.testing.assert_array_equal(state.next_obs, ref.obs, err_msg=f"step {t}")
        np.testing.assert_array_equal(state.reward, ref.reward, err_msg=f"step {t}")
        ret += np.asarray(ref.reward, np.float32)
        assert not state.terminated.any() and not state.nan.any()
        end = t % EPISODE == 0
        np.testing.assert_array_equal(state.truncated, end)
        if not end:
            np.testing.assert_array_equal(state.obs, state.next_obs)
            np.testing.assert_array_equal(state.step_count, t % EPISODE)
            np.testing.assert_array_equal(state.done_length, 0)
            continue
        np.testing.assert_array_equal(state.done_length, EPISODE)
        np.testing.assert_allclose(state.done_return, ret, rtol=1e-6)
        np.testing.assert_array_equal(state.step_count, 0)
        np.testing.assert_array_equal(state.episode_return, 0.0)
        np.testing.assert_array_equal(state.episode, t // EPISODE)
        # Each episode from the pool, drawn inside the step when the envs finish.
        ref = task.ref_start(key, t // EPISODE)
        np.testing.assert_array_equal(state.obs, ref.obs)
        np.testing.assert_array_equal(state.physics.obs, ref.obs)
        assert not np.allclose(state.obs, state.next_obs)
        ret[:] = 0.0


@pytest.mark.bitwise  # Playground's own programs, bit for bit
def test_reset_draws_playgrounds_initial_states():
    """Our compiled reset: episode 0 of each env drawn by Playground's reset at its key, every
    leaf of the state as Task.start builds it (cartpole: the cheapest reset)."""
    task = get_task("CartpoleSwingup")
    key = jax.random.PRNGKey(3)
    ours = jax.jit(task.env.reset, static_argnums=1)(key, N)
    want = task.start(key)
    assert len({tuple(o) for o in np.asarray(ours.obs).tolist()}) == N  # independent draws
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(a, b)
    assert jax.tree.structure(ours) == jax.tree.structure(want)


@pytest.mark.parametrize("own", SPEC_TASKS)
def test_trees_are_dtype_stable(own):
    """Reset and step give the same tree, strongly typed (traced, not compiled)."""
    env = envs.make(f"dmc/{own}", episode_length=EPISODE)
    r, s = reset_step_specs(env, N)
    assert leaf_specs(r) == leaf_specs(s)
    assert not any(weak for _, _, weak in leaf_specs(r)[1])
    # Per-env leaves only (the trainer shards and checkpoints the state along this axis).
    assert all(leaf.shape[:1] == (N,) for leaf in jax.tree.leaves(r.physics))
    assert r.obs.shape == (N, env.obs_size) and r.obs.dtype == jnp.float32


def test_cartpole_sizes_and_time_limit():
    env = get_task("CartpoleSwingup").env
    assert env.obs_size == 5 and env.action_size == 1
    assert envs.make("dmc/CartpoleSwingup").episode_length == 1000  # DMC's time limit
    assert env.dt == pytest.approx(0.01)


def test_nan_env_is_reset_and_isolated(task):
    action = jnp.full((N, task.env.action_size), 0.1, jnp.float32)
    key = jax.random.PRNGKey(4)
    state = task.step(task.start(key), action)
    data = state.physics.data
    bad = state.replace(
        physics=state.physics.replace(data=data.replace(qpos=data.qpos.at[1, 0].set(jnp.nan)))
    )
    clean_out, bad_out = task.step(state, action), task.step(bad, action)
    np.testing.assert_array_equal(bad_out.nan, [False, True])
    assert not clean_out.nan.any()
    assert not bad_out.terminated[1] and not bad_out.truncated[1]
    assert bad_out.reward[1] == 0.0 and bad_out.step_count[1] == 0
    np.testing.assert_array_equal(bad_out.next_obs[1], 0.0)
    np.testing.assert_array_equal(bad_out.obs[1], task.ref_start(key, 1).obs[1])  # episode 1's
    assert np.isfinite(np.asarray(bad_out.physics.data.qpos[1])).all()
    assert_rows_equal(bad_out, clean_out, 0, skip=POOL)  # the pool: drawn by env 1's finish
    np.testing.assert_array_equal(bad_out.next_obs_start[0], task.ref_start(key, 1).obs[0])
