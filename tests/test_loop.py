"""The compiled loop: one trace per run, stable carry types, determinism, learning on a toy task."""

import dataclasses

import jax
import numpy as np
import pytest

import envs
from fpdrl_mjx import loop, parallel
from fpdrl_mjx.config import Config

# Small networks keep CPU compile and step times low; the maths is the same.
TINY = dict(
    env="point", num_envs=4, batch_size=32, buffer_size=2048, learning_starts=64,
    updates_per_step=2, log_every=64, total_steps=512, episode_length=50, d_model=16,
    num_layers=1, num_heads=2, num_quantiles=8, critic_hidden=(32, 32), actor_hidden=(32,),
    eval_episodes=2, init_alpha=0.1,
)  # fmt: skip
# init_alpha 0.1 (the default is 1.0): the float-rounding tolerances of the equivalence tests
# (4 devices vs 1, 3 vmapped seeds vs 3 runs) were set at it; at 1.0 the larger entropy term
# grows the same rounding differences to 2-4e-4 in the parameters over these runs, not a bug.


def tiny(**kw) -> Config:
    return dataclasses.replace(Config(), **{**TINY, **kw})


class CountingEnv:
    """The env with a count of how often its reset and step were called: they run in Python
    only while a program is traced, so the counts are the traces."""

    def __init__(self, env):
        self._env, self.resets, self.steps = env, 0, 0

    def __getattr__(self, name):
        return getattr(self._env, name)

    def reset(self, key, num_envs):
        self.resets += 1
        return self._env.reset(key, num_envs)

    def step(self, state, action):
        self.steps += 1
        return self._env.step(state, action)


class Run:
    """A config's programs with the run's Hyper: init(key) and chunk(state) as a run calls them."""

    def __init__(self, cfg, env):
        self.cfg, self.env = cfg, env
        self.progs = loop.build(cfg, env)
        self.replicated = parallel.replicated(self.progs.mesh)  # as `Setup` places them
        self.hyper = jax.device_put(loop.hyper_for(cfg, env.action_size), self.replicated)

    def init(self, key):
        return self.progs.init(jax.device_put(key, self.replicated), self.hyper)

    def chunk(self, state, iters=None):
        return self.progs.train_chunk(state, self.hyper, iters or self.cfg.iters_per_chunk())


def leaves_equal(a, b) -> bool:
    return all(
        np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


@pytest.fixture(scope="module")
def point_programs():
    cfg = tiny()
    env = CountingEnv(envs.make(cfg.env, episode_length=cfg.episode_length))
    return cfg, env, Run(cfg, env)


def test_state_types_stable_and_one_trace(point_programs):
    cfg, env, progs = point_programs
    state = progs.init(jax.random.PRNGKey(0))
    spec0 = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=x.weak_type), state
    )
    metrics = None
    for _ in range(3):
        state, metrics = progs.chunk(state)
    spec1 = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=x.weak_type), state
    )
    assert spec0 == spec1
    # One program each (init traced reset once, the chunk's scan traced step once), nothing
    # traced or compiled again for the next chunks.
    assert progs.progs.train_chunk._cache_size() == 1 and progs.progs.init._cache_size() == 1
    assert (env.resets, env.steps) == (1, 1)
    assert int(state.env_steps) == 3 * cfg.steps_per_chunk()
    m = jax.device_get(metrics)
    assert m["finite"] == 1.0 and m["learning_iters"] == cfg.iters_per_chunk()
    for k in ("critic_loss", "actor_loss", "alpha_loss", "q_mean"):
        assert np.isfinite(m[k])
    # The once-a-chunk exact-density entropy, at other states than the updates' batches: near
    # the losses' estimate this early (a 2-D action near the initial near-identity flow).
    assert abs(m["entropy_true"] - m["entropy"]) < 0.5
    # the trace's estimate (the critic target's) on the diagnostic's own samples, as near
    assert abs(m["entropy_estimate"] - m["entropy_true"]) < 0.5
    assert 0.0 <= m["euler_folds"] <= 1.0  # the flow's: a Gaussian logs none
    assert 0.0 <= m["euler_fold_states"] <= 1.0
    # Learning actually changed the actor and alpha moved away from its initial value.
    assert not np.isclose(float(np.exp(state.learner.log_alpha)), cfg.init_alpha)
    assert (
        int(state.learner.num_updates)
        == (3 * cfg.iters_per_chunk() - cfg.learning_starts_iters() + 1) * cfg.updates_per_step
    )


def test_same_seed_same_run_other_seed_differs(point_programs):
    cfg, env, progs = point_programs
    runs = []
    for seed in (3, 3, 4):
        s = progs.init(jax.random.PRNGKey(seed))
        for _ in range(2):
            s, m = progs.chunk(s)
        runs.append((s.learner, jax.device_get(m)))
    assert leaves_equal(runs[0][0], runs[1][0])
    np.testing.assert_equal(runs[0][1], runs[1][1])  # NaN == NaN here (no episodes ended)
    assert not leaves_equal(runs[0][0], runs[2][0])
    assert progs.progs.train_chunk._cache_size() == 1  # reusing the program across seeds


def test_random_actions_until_learning_starts(point_programs):
    # learning_starts is the first chunk's 16 iterations (64 env steps): all of them act at
    # random, and only the last, once its insert fills the buffer to 64, updates (the same
    # program as the other tests: no compile of its own).
    cfg, env, progs = point_programs
    assert cfg.learning_starts == cfg.steps_per_chunk()
    s0 = progs.init(jax.random.PRNGKey(0))
    s1, m = progs.chunk(s0)
    assert float(m["learning_iters"]) == 1
    assert int(s1.learner.num_updates) == cfg.updates_per_step  # none before learning_starts
    acts = np.asarray(s1.buffer.data.action[:, : int(s1.buffer.size)])
    assert acts.size == cfg.learning_starts * env.action_size
    assert acts.min() < -0.8 and acts.max() > 0.8  # uniform in [-1, 1]


@pytest.mark.parametrize(
    "actor,critic", [("gaussian", "mean"), ("flow", "mean"), ("gaussian", "quantile")]
)
def test_ablation_combinations_run(actor, critic):
    cfg = tiny(actor=actor, critic=critic, policy_delay=2)
    progs = Run(cfg, envs.make(cfg.env, episode_length=cfg.episode_length))
    s, m = progs.chunk(progs.init(jax.random.PRNGKey(0)))
    m = jax.device_get(m)
    assert m["finite"] == 1.0 and np.isfinite(m["critic_loss"])
    assert ("euler_folds" in m) == (actor == "flow")  # only a flow's steps can fold
    assert ("euler_fold_states" in m) == (actor == "flow")
    assert ("entropy_estimate" in m) == (actor == "flow")  # a Gaussian's log pi is exact


def test_evaluation_compiles_once_across_chunks(point_programs):
    from fpdrl_mjx import evaluate

    cfg, env, progs = point_programs
    policy = lambda params, ns, obs, key: progs.progs.policy_mode(params, ns, obs)  # noqa: E731
    eval_fn = evaluate.make_evaluate(env, 2, policy)
    state = progs.init(jax.random.PRNGKey(1))
    for i in range(3):
        state, _ = progs.chunk(state)
        returns, lengths = eval_fn(state.learner.actor, state.obs_norm, jax.random.PRNGKey(i))
        assert np.all(np.isfinite(np.asarray(returns))) and np.all(np.asarray(lengths) >= 1)
    assert eval_fn._cache_size() == 1


def test_actor_log_prob_exact_reaches_the_update(monkeypatch):
    seen = {}
    real = loop.Learner

    def spy(**kw):
        seen.update(kw)
        return real(**kw)

    monkeypatch.setattr(loop, "Learner", spy)
    for setting, want in (("trace", False), ("exact", True)):
        cfg = tiny(trace="hutchinson2", actor_log_prob=setting)
        loop.build(cfg, envs.make(cfg.env, episode_length=cfg.episode_length))
        assert seen["exact_policy_log_prob"] is want
