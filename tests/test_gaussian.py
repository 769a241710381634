"""Tanh-Gaussian actor: log_prob vs the numpy closed form, mode, shapes, log_std bounds."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from fpdrl_mjx.networks.gaussian import GaussianPolicyNet, make_gaussian_actor

D, OBS_DIM, B = 3, 5, 16
HIDDEN = (32, 32)


def _setup():
    actor = make_gaussian_actor(D, hidden=HIDDEN)
    obs = jax.random.normal(jax.random.key(0), (B, OBS_DIM))
    params = actor.init(jax.random.key(1), obs)
    return actor, obs, params


def test_log_prob_matches_closed_form_and_mode():
    actor, obs, params = _setup()
    # Perturb the weights so means / stds vary across samples and dimensions.
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(7), len(leaves))
    params = jax.tree_util.tree_unflatten(
        tree, [x + 0.05 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    )
    act, logp = jax.jit(actor.sample)(params, obs, jax.random.key(2))
    assert act.shape == (B, D) and logp.shape == (B,)
    assert bool(jnp.all(jnp.abs(act) < 1.0))

    net = GaussianPolicyNet(action_dim=D, hidden=HIDDEN)
    mean, log_std = (np.asarray(x, np.float64) for x in net.apply(params, obs))
    x = np.asarray(act, np.float64)
    assert np.max(np.abs(x)) < 0.999  # keeps atanh of the float32 actions well conditioned
    u = np.arctanh(x)
    std = np.exp(log_std)
    normal = -0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * math.log(2 * math.pi)
    expected = np.sum(normal - np.log(1.0 - x**2), axis=-1)
    np.testing.assert_allclose(np.asarray(logp), expected, rtol=1e-4, atol=1e-3)

    m = jax.jit(actor.mode)(params, obs)
    assert m.shape == (B, D)
    np.testing.assert_allclose(np.asarray(m), np.tanh(mean), rtol=1e-5, atol=1e-6)


def test_log_std_bounds_and_reparameterised_grad():
    actor, obs, params = _setup()
    net = GaussianPolicyNet(action_dim=D, hidden=HIDDEN, min_log_std=-5.0, max_log_std=2.0)
    _, log_std = net.apply(params, 1e4 * obs)  # extreme inputs saturate the squash
    assert bool(jnp.all(log_std >= -5.0)) and bool(jnp.all(log_std <= 2.0))
    assert float(jnp.max(log_std) - jnp.min(log_std)) > 1.0  # both ends are actually reached

    def objective(p):
        act, logp = actor.sample(p, obs, jax.random.key(3))
        return jnp.mean(act) + jnp.mean(logp)

    g = jax.jit(jax.grad(objective))(params)
    leaves = jax.tree_util.tree_leaves(g)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)
    assert sum(float(jnp.sum(x**2)) for x in leaves) > 0
