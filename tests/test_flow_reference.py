"""The batched flow actor (networks/flow.py) against the per-sample reference (flow_reference.py):
the same parameters, velocities, JVPs, actions, log-probs, exact log-probs, modes and parameter
gradients, with the same params and keys; rows independent of the batch.

Compiles dominate the cost (2 paths, K Euler steps, 2nd-order autodiff), so the checks are split:
the network (2 blocks: the full kind and the last, token-0-only kind) at the velocity level, with
its JVPs and gradients, in float32 and float64; the sampler and density of every trace mode and
K on a network without blocks (v is still nonlinear in a, through final_ln), whose compiles are
short; and one actor with both blocks end to end.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fpdrl_mjx.networks import euler, flow, flow_reference

NET = dict(d_model=16, num_layers=2, num_heads=2, obs_hidden=(32,))
D, OBS_DIM, BATCH = 3, 5, 6
TRACES = ("exact", "hutchinson", "hutchinson2", "logdet")
KEY = jax.random.key(2)


def _obs(dtype=jnp.float32):
    return jax.random.normal(jax.random.key(0), (BATCH, OBS_DIM), dtype)


@functools.cache
def _params(num_layers: int):
    # x2: a clearly curved flow (the initial one is ~identity), short of where float32 rounding
    # in one matmul moves a log-prob visibly (the unnormalised residual stream gets steep).
    actor = flow.make_flow_actor(D, **{**NET, "num_layers": num_layers})
    return jax.tree_util.tree_map(lambda x: 2.0 * x, actor.init(jax.random.key(1), _obs()))


def _actors(trace, K, num_layers, dtype=jnp.float32):
    kw = dict(flow_steps=K, trace=trace, dtype=dtype, **{**NET, "num_layers": num_layers})
    return flow.make_flow_actor(D, **kw), flow_reference.make_flow_actor(D, **kw)


def _grad(actor, params, obs):
    """(action, log_prob) and the gradient of a scalar function of them, as the SAC losses."""
    w = jnp.linspace(-1.0, 1.0, BATCH * D, dtype=obs.dtype).reshape(BATCH, D)

    def objective(p):
        act, logp = actor.sample(p, obs, KEY)
        return jnp.sum(w * act) + jnp.mean(jnp.sin(logp)), (act, logp)

    (_, sample), grads = jax.value_and_grad(objective, has_aux=True)(params)
    return sample, grads


def _close(new, ref, rtol, atol):
    """Leaf by leaf within rtol, or atol times the largest entry of all of ref's leaves (a
    gradient's key bias is 0 but for rounding: the softmax cancels a shift of all of a query's
    scores, so its entries are noise in both paths)."""
    scale = max(float(np.max(np.abs(x))) for x in jax.tree_util.tree_leaves(ref))
    assert scale > 0
    flat_new = dict(jax.tree_util.tree_flatten_with_path(new)[0])
    for path, y in jax.tree_util.tree_flatten_with_path(ref)[0]:
        np.testing.assert_allclose(
            flat_new[path], y, rtol=rtol, atol=atol * scale, err_msg=jax.tree_util.keystr(path)
        )


def test_same_parameters():
    """One init: the same tree, shapes and values (checkpoints of either load in the other)."""
    new = flow.make_flow_actor(D, **NET).init(jax.random.key(1), _obs())
    ref = flow_reference.make_flow_actor(D, **NET).init(jax.random.key(1), _obs())
    assert jax.tree_util.tree_structure(new) == jax.tree_util.tree_structure(ref)
    for x, y in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(ref), strict=True):
        assert x.shape == y.shape and x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_velocity_and_jvps_equal_reference(dtype):
    """velocity_jvp's v and J x (per-row tangents and the basis, shared by all rows) are the
    reference net's per-sample velocity and jax.jvp, vmapped; in float64 to ~1e-12, i.e. the
    same function, not one close to it. (Gradients through them, whose compile is slow here:
    test_two_block_actor_equals_reference.)"""
    tol = {jnp.float32: (1e-4, 1e-5), jnp.float64: (1e-9, 1e-11)}[dtype]
    kw = dict(action_dim=D, out_init_scale=1.0, dtype=dtype, **NET)
    new, ref = flow.FlowVelocityNet(**kw), flow_reference.FlowVelocityNet(**kw)
    with jax.enable_x64(dtype == jnp.float64):
        k1, k2, k3 = jax.random.split(jax.random.key(3), 3)
        obs, a = _obs(dtype), jax.random.normal(k1, (BATCH, D), dtype)
        params = jax.tree_util.tree_map(
            lambda x: x.astype(dtype), jax.jit(new.init)(k2, jnp.zeros(()), a[0], obs[0])
        )
        tangents = jax.random.normal(k3, (2, BATCH, D), dtype)
        basis = jnp.eye(D, dtype=dtype)[:, None, :]  # [d, 1, d]: every row's e_k
        t = jnp.asarray(0.25, dtype)

        def by_new(p, x):
            s_tok = new.apply(p, obs, method="encode_state")
            return new.apply(p, t, a, s_tok, x, method="velocity_jvp")

        def by_ref(p, x):
            s_tok = ref.apply(p, obs, method="encode_state")
            vel = lambda a, s: ref.apply(p, t, a, s, method="velocity")
            x = jnp.broadcast_to(x, (x.shape[0], BATCH, D))
            jvp = lambda a, s, x: jax.jvp(lambda a: vel(a, s), (a,), (x,))[1]
            return jax.vmap(vel)(a, s_tok), jax.vmap(jax.vmap(jvp), (None, None, 0))(a, s_tok, x)

        run = jax.jit(lambda p: [(f(p, tangents), f(p, basis)) for f in (by_new, by_ref)])
        new_out, ref_out = jax.tree_util.tree_map(np.asarray, run(params))
    _close(new_out, ref_out, *tol)
    assert new_out[0][0].dtype == dtype
    assert np.max(np.abs(ref_out[0][1])) > 0.1  # JVPs that are not ~0


@pytest.mark.parametrize("K", [1, 2, 9])  # 9 > euler.MAX_UNROLL: the rolled loop
@pytest.mark.parametrize("trace", TRACES)
def test_sample_equals_reference(trace, K):
    """Actions and log-probs of every trace mode and K (probes from the same per-row keys)."""
    assert (K > euler.MAX_UNROLL) == (K == 9)
    new, ref = _actors(trace, K, num_layers=0)
    obs, params = _obs(), _params(0)
    (act, logp), (act_r, logp_r) = jax.jit(lambda p: [a.sample(p, obs, KEY) for a in (new, ref)])(
        params
    )
    np.testing.assert_allclose(act, act_r, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(logp, logp_r, rtol=1e-5, atol=1e-5)
    assert float(jnp.std(logp_r)) > 0.1  # a curved flow, log-probs that differ row to row


@pytest.mark.parametrize("K", [1, 2, 9])
def test_sample_exact_and_mode_equal_reference(K):
    new, ref = _actors("hutchinson", K, num_layers=0)
    obs, params = _obs(), _params(0)
    out = jax.jit(lambda p: [(a.sample_exact(p, obs, KEY), a.mode(p, obs)) for a in (new, ref)])
    ((act_x, logp_x), mode), ((act_xr, logp_xr), mode_r) = out(params)
    np.testing.assert_allclose(act_x, act_xr, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(logp_x, logp_xr, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(mode, mode_r, rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(mode_r))) > 0.03  # not the base's mode, tanh(0) = 0


@pytest.mark.parametrize("trace,K", [(tr, 2) for tr in TRACES] + [("hutchinson2", 9)])
def test_gradients_equal_reference(trace, K):
    """Gradients w.r.t. every parameter of a function of (action, log-prob), through the JVPs
    of each trace mode: the hand-written forward mode and LayerNorm backward included."""
    new, ref = _actors(trace, K, num_layers=0)
    obs, params = _obs(), _params(0)
    out = jax.jit(lambda p: [_grad(a, p, obs) for a in (new, ref)])
    (sample, grads), (sample_r, grads_r) = out(params)
    _close(sample, sample_r, 1e-5, 1e-5)
    _close(grads, grads_r, 1e-4, 1e-5)
    assert float(jnp.max(jnp.abs(grads_r["params"]["final_ln"]["scale"]))) > 1e-3


def test_two_block_actor_equals_reference():
    """The real architecture end to end: 2 blocks, hutchinson2, one step (a compile of the
    gradient through both nets' blocks is the slowest in this file); sample and gradients."""
    new, ref = _actors("hutchinson2", 1, num_layers=2)
    obs, params = _obs(), _params(2)
    new_out, ref_out = jax.jit(lambda p: [_grad(a, p, obs) for a in (new, ref)])(params)
    _close(new_out, ref_out, 1e-4, 1e-5)
    assert float(jnp.max(jnp.abs(ref_out[1]["params"]["blocks_0"]["Dense_0"]["kernel"]))) > 1e-3


def test_rows_independent_of_the_batch():
    """Row i's action and log-prob depend on row i's obs and key alone: a reordered subset of
    the rows, sampled as its own batch, gives those rows of the whole batch's sample; changing
    one row's key changes that row only."""
    actor = flow.make_flow_actor(D, flow_steps=1, trace="hutchinson2", **{**NET, "num_layers": 1})
    obs, params = _obs(), _params(1)
    keys = jax.random.split(jax.random.key(3), BATCH)
    rows = jnp.array([4, 1, 5])
    other = keys.at[1].set(jax.random.key(99))
    sample = jax.jit(actor.sample)
    (act, logp), (act_s, logp_s) = sample(params, obs, keys), sample(params, obs[rows], keys[rows])
    np.testing.assert_allclose(act_s, act[rows], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(logp_s, logp[rows], rtol=1e-5, atol=1e-5)
    act_o, logp_o = sample(params, obs, other)
    assert not np.allclose(act_o[1], act[1]) and not np.allclose(logp_o[1], logp[1])
    keep = np.arange(BATCH) != 1
    np.testing.assert_array_equal(np.asarray(act_o)[keep], np.asarray(act)[keep])
    np.testing.assert_array_equal(np.asarray(logp_o)[keep], np.asarray(logp)[keep])
