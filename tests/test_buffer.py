"""The device replay buffer against a Python list model, through wrap-around."""

import collections

import jax
import jax.numpy as jnp
import numpy as np

from fpdrl_mjx import buffer
from fpdrl_mjx.types import Transition

E, CAP, OBS, A = 3, 5, 2, 1


def step_transition(t: int) -> Transition:
    # Values encode (step, env) so every stored row is identifiable.
    base = np.array([100 * t + e for e in range(E)], np.float32)
    return Transition(
        obs=jnp.asarray(np.stack([base, base + 0.5], -1)),
        action=jnp.asarray(base[:, None] + 0.25),
        reward=jnp.asarray(base),
        next_obs=jnp.asarray(np.stack([base + 1, base + 1.5], -1)),
        terminated=jnp.asarray((base % 2).astype(np.float32)),
        valid=jnp.ones(E, jnp.float32),
    )


def test_insert_matches_list_model_through_wraparound():
    buf = buffer.init(E, CAP, OBS, A)
    model = [collections.deque(maxlen=CAP) for _ in range(E)]
    insert = jax.jit(buffer.insert)
    for t in range(2 * CAP + 2):
        tr = step_transition(t)
        buf = insert(buf, tr)
        for e in range(E):
            model[e].append(float(tr.reward[e]))
        assert int(buf.size) == min(t + 1, CAP)
        assert int(buf.ptr) == (t + 1) % CAP
        for e in range(E):
            stored = sorted(np.asarray(buf.data.reward[e, : int(buf.size)]).tolist())
            assert stored == sorted(model[e])
    # Every field of a row stays aligned with its reward.
    r = np.asarray(buf.data.reward)
    np.testing.assert_array_equal(np.asarray(buf.data.obs[..., 0]), r)
    np.testing.assert_array_equal(np.asarray(buf.data.next_obs[..., 1]), r + 1.5)
    np.testing.assert_array_equal(np.asarray(buf.data.action[..., 0]), r + 0.25)


def test_sample_draws_only_stored_rows_uniformly():
    buf = buffer.init(E, CAP, OBS, A)
    for t in range(3):  # partly filled: 3 of 5 columns
        buf = buffer.insert(buf, step_transition(t))
    batch = jax.jit(buffer.sample, static_argnums=2)(buf, jax.random.PRNGKey(0), 30_000)
    stored = {100 * t + e for t in range(3) for e in range(E)}
    rewards = np.asarray(batch.reward)
    assert set(rewards.astype(int).tolist()) == stored  # never an empty slot
    np.testing.assert_array_equal(np.asarray(batch.obs[:, 1]), rewards + 0.5)
    counts = collections.Counter(rewards.astype(int).tolist())
    freq = np.array([counts[s] for s in sorted(stored)]) / rewards.size
    np.testing.assert_allclose(freq, 1 / len(stored), atol=0.01)


def test_sample_cost_does_not_depend_on_capacity():
    # The sampled program gathers batch rows; its HLO has no op over the capacity axis.
    small = buffer.init(4, 8, OBS, A)
    large = buffer.init(4, 8192, OBS, A)
    key = jax.random.PRNGKey(0)
    cost = []
    for b in (small, large):
        lowered = jax.jit(buffer.sample, static_argnums=2).lower(b, key, 64)
        cost.append(lowered.compile().cost_analysis()["flops"] if lowered else 0)
    assert cost[0] == cost[1]


def test_sharded_sample_is_the_global_sample_sliced():
    # Four shards of 2 envs each draw exactly the rows the 8-env buffer draws, in order.
    n_env, n_sh, b = 8, 4, 16
    buf = buffer.init(n_env, CAP, OBS, A)
    rng = np.random.default_rng(0)
    for _ in range(CAP):
        v = jnp.asarray(rng.normal(size=n_env).astype(np.float32))
        o = jnp.stack([v, v], -1)
        z, one = jnp.zeros(n_env), jnp.ones(n_env)
        tr = Transition(obs=o, action=v[:, None], reward=v, next_obs=o, terminated=z, valid=one)
        buf = buffer.insert(buf, tr)
    key = jax.random.PRNGKey(3)
    whole = buffer.sample(buf, key, b).reward
    per = n_env // n_sh
    parts = []
    for s in range(n_sh):
        shard = buffer.Buffer(
            data=jax.tree.map(lambda x, s=s: x[s * per : (s + 1) * per], buf.data),
            ptr=buf.ptr,
            size=buf.size,
        )
        parts.append(buffer.sample(shard, key, b, num_shards=n_sh, shard=s).reward)
    np.testing.assert_array_equal(np.concatenate(parts), np.asarray(whole))
