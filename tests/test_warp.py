"""MJX's Warp implementation (--physics warp), on the CPU: physics against MuJoCo's C code, and
the env inside the compiled training loop (auto-reset, one trace, per-env state only).

Warp compiles its kernels for the CPU on first use (cached in ~/.cache/warp); here at -O0, for
the reason most of the suite's JAX programs compile unoptimised (tests/conftest.py): the same
kernels, their compile on a clean machine ~12 s shorter than at Warp's default -O2 (the ant
test), their run no slower at these sizes. Only this file runs Warp's kernels."""

import dataclasses

import jax
import mujoco
import numpy as np
import pytest
from test_loop import CountingEnv, Run

import envs
from envs.warp_pipeline import WARP_KEEPS, task_model, warp_has_cuda, warp_installed
from fpdrl_mjx.config import Config

pytestmark = pytest.mark.skipif(not warp_installed(), reason="warp-lang is not installed")
if warp_installed():
    import warp

    warp.config.optimization_level = 0

N = 4


def c_step(mj_model, qpos, qvel, ctrl, n_frames):
    """One env step of MuJoCo's C code: n_frames mj_step with the control held."""
    d = mujoco.MjData(mj_model)
    d.qpos[:], d.qvel[:], d.ctrl[:] = qpos, qvel, ctrl
    for _ in range(n_frames):
        mujoco.mj_step(mj_model, d)
    return d.qpos.copy(), d.qvel.copy()


def test_ant_steps_like_mujoco_c():
    """Two env steps of ant (free joint, foot contacts) from Brax's reset distribution: Warp's
    state equals that of MuJoCo's C code on the same model to float32 rounding."""
    env = envs.make("ant", physics="warp", worlds=N)
    reset = jax.jit(lambda k: env.reset(k, N))
    step = jax.jit(env.step)
    state = reset(jax.random.PRNGKey(0))
    ref = envs.make("ant")  # the JAX-physics env: same Brax task code, same reset draws
    np.testing.assert_allclose(
        state.obs, jax.jit(lambda k: ref.reset(k, N))(jax.random.PRNGKey(0)).obs, atol=1e-6
    )
    brax_env = env.brax_env
    c_model = task_model(brax_env.sys, keep=WARP_KEEPS)  # the model Warp simulates
    actions = jax.random.uniform(jax.random.PRNGKey(1), (2, N, env.action_size), minval=-1.0)
    for a in actions:
        ps = state.physics.pipeline_state
        qpos, qvel = np.asarray(ps.qpos), np.asarray(ps.qvel)
        state = step(state, a)
        new = state.physics.pipeline_state
        for i in range(N):
            want_q, want_v = c_step(
                c_model, qpos[i], qvel[i], np.asarray(new.ctrl[i]), brax_env._n_frames
            )
            np.testing.assert_allclose(new.qpos[i], want_q, atol=1e-5)
            np.testing.assert_allclose(new.qvel[i], want_v, atol=1e-3)
    # Only per-env arrays are carried: Warp's shared contact buffer is rebuilt at every step.
    for leaf in jax.tree.leaves(state.physics):
        assert leaf.shape[0] == N
    assert np.isfinite(np.asarray(state.obs)).all()


# Compiled as a user's run is: at LLVM -O0 (the tests' fast-compile mode) XLA:CPU (jaxlib 0.10.2)
# computes a NaN actor gradient for one member of this two-seed program, with JAX physics too,
# where the same program optimised, and each seed's single-seed program at -O0, give finite
# equal values. The test's subject is the Warp env in the loop, not XLA's -O0 code generation.
@pytest.mark.optimized
def test_warp_env_in_the_training_loop():
    """Two seeds (vmapped), short episodes through the auto-reset pool, learning on, 2 chunks:
    one trace, the carry's types stable, finite metrics, episodes that end and restart. (Warp's
    calls batch inside the auto-reset's conds only if their predicates hold for all seeds.)"""
    cfg = dataclasses.replace(
        Config(),
        env="inverted_pendulum",
        physics="warp",
        num_envs=N,
        batch_size=32,
        buffer_size=1024,
        learning_starts=32,
        updates_per_step=1,
        log_every=32,
        total_steps=256,
        episode_length=10,
        actor="gaussian",
        critic="mean",
        critic_hidden=(32, 32),
        actor_hidden=(32,),
        eval_episodes=2,
        num_seeds=2,
    )  # fmt: skip  (the env is what is tested: the smallest learner's compile)
    from fpdrl_mjx.setup import init_key, setup

    s = setup(cfg)
    assert s.env.physics == "warp"
    env = CountingEnv(s.env)
    progs = Run(s.cfg, env)
    state = progs.init(init_key(s.cfg))
    spec = lambda s: jax.tree.map(lambda x: (x.shape, x.dtype, x.weak_type), s)  # noqa: E731
    spec0 = spec(state)
    for _ in range(2):
        state, metrics = progs.chunk(state)
    assert spec(state) == spec0
    assert env.steps == 1 and progs.progs.train_chunk._cache_size() == 1
    m = jax.device_get(metrics)
    assert np.all(m["finite"] == 1.0)
    for k in ("critic_loss", "actor_loss", "q_mean"):
        assert np.isfinite(m[k]).all(), k
    # Every env of both seeds finished an episode and restarted; the seeds differ.
    assert state.env.episode.shape == (2, N) and int(np.min(state.env.episode)) >= 1
    assert not np.allclose(state.env.obs[0], state.env.obs[1])


def test_physics_choice():
    assert envs.resolve_physics("point", "auto", "gpu") == "jax"
    assert envs.resolve_physics("ant", "auto", "cpu") == "jax"
    # (On this CPU-only machine Warp finds no CUDA driver, so auto keeps JAX even for a "gpu".)
    assert envs.resolve_physics("ant", "auto", "gpu") == ("warp" if warp_has_cuda() else "jax")
    assert envs.resolve_physics("ant", "jax", "gpu") == "jax"
    assert envs.resolve_physics("ant", "warp", "cpu") == "warp"
    with pytest.raises(ValueError, match="pure JAX"):
        envs.resolve_physics("point", "warp", "cpu")
    # the v4 tasks with contact forces in their obs run on MJX's JAX code, even on a GPU
    for name in ("Ant-v4", "Humanoid-v4"):
        assert envs.resolve_physics(name, "auto", "gpu") == "jax"
        with pytest.raises(ValueError, match="needs physics 'jax'"):
            envs.resolve_physics(name, "warp", "gpu")
    with pytest.raises(ValueError, match="needs worlds"):
        envs.make("inverted_pendulum", physics="warp")
