"""Losses against brute-force numpy loops and hand-worked values."""

import jax.numpy as jnp
import numpy as np

from fpdrl_mjx import losses


def brute_quantile_huber(pred, target, kappa):
    B, N = pred.shape
    total = 0.0
    for b in range(B):
        acc = 0.0
        for i in range(N):
            tau = (i + 0.5) / N
            for j in range(target.shape[1]):
                d = target[b, j] - pred[b, i]
                h = 0.5 * d * d if abs(d) <= kappa else kappa * (abs(d) - 0.5 * kappa)
                acc += abs(tau - (1.0 if d < 0 else 0.0)) * h
        total += acc / N
    return total / B


def test_quantile_huber_matches_double_loop():
    rng = np.random.default_rng(0)
    for kappa in (1.0, 0.3):
        pred = rng.normal(size=(5, 8)).astype(np.float32) * 2
        target = rng.normal(size=(5, 6)).astype(np.float32) * 2
        got = float(losses.quantile_huber_loss(jnp.asarray(pred), jnp.asarray(target), kappa))
        np.testing.assert_allclose(got, brute_quantile_huber(pred, target, kappa), rtol=1e-5)


def test_quantile_huber_mask_drops_rows():
    rng = np.random.default_rng(1)
    pred, target = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    valid = np.array([1, 0, 1, 0], np.float32)
    got = float(
        losses.quantile_huber_loss(jnp.asarray(pred), jnp.asarray(target), 1.0, jnp.asarray(valid))
    )
    want = brute_quantile_huber(pred[[0, 2]], target[[0, 2]], 1.0)
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_quantile_loss_minimiser_is_the_quantiles():
    # For a fixed target sample set, the loss is minimised by theta_i at the tau_i quantiles.
    rng = np.random.default_rng(2)
    y = np.sort(rng.normal(size=400)).astype(np.float32)
    N = 4
    taus = (np.arange(N) + 0.5) / N
    best = np.quantile(y, taus)
    loss = lambda th: float(
        losses.quantile_huber_loss(jnp.asarray(th)[None], jnp.asarray(y)[None], 0.01)
    )
    base = loss(best)
    for i in range(N):
        for eps in (-0.05, 0.05):
            th = best.copy()
            th[i] += eps
            assert loss(th) > base


def test_taus():
    np.testing.assert_allclose(np.asarray(losses.quantile_taus(4)), [0.125, 0.375, 0.625, 0.875])


def test_combine_target_critics():
    out = np.array(
        [[[1.0, 5.0], [0.0, 0.0]], [[2.0, 2.0], [-1.0, 3.0]]], np.float32
    )  # [2, B=2, N=2]
    q = np.asarray(losses.combine_target_critics(jnp.asarray(out), True))
    # sample 0: means 3 vs 2 -> critic 1; sample 1: means 0 vs 1 -> critic 0
    np.testing.assert_array_equal(q, [[2.0, 2.0], [0.0, 0.0]])
    m = np.asarray(losses.combine_target_critics(jnp.asarray(out[..., :1]), False))
    np.testing.assert_array_equal(m, [[1.0], [-1.0]])


def test_soft_target_by_hand():
    y = losses.soft_target(
        reward=jnp.array([1.0, 2.0]),
        terminated=jnp.array([0.0, 1.0]),
        next_values=jnp.array([[10.0, 20.0], [10.0, 20.0]]),
        next_log_prob=jnp.array([-2.0, -2.0]),
        alpha=jnp.asarray(0.5),
        gamma=0.9,
    )
    # row 0: 1 + 0.9 * (z + 1); row 1 terminated: reward only
    np.testing.assert_allclose(np.asarray(y), [[1 + 0.9 * 11, 1 + 0.9 * 21], [2.0, 2.0]], rtol=1e-6)


def test_actor_and_alpha_losses_by_hand():
    q_out = jnp.array([[[1.0, 3.0]], [[0.0, 2.0]]])  # [2, B=1, N=2]: means 2 and 1 -> min 1
    a = losses.actor_loss(q_out, jnp.array([-3.0]), jnp.asarray(0.5), jnp.ones(1))
    np.testing.assert_allclose(float(a), 0.5 * -3.0 - 1.0)
    al = losses.alpha_loss(jnp.log(jnp.asarray(0.5)), jnp.array([-3.0]), -2.0, jnp.ones(1))
    np.testing.assert_allclose(float(al), -0.5 * (-3.0 - 2.0), rtol=1e-6)


def test_critic_loss_mean_mode_is_summed_mse():
    pred = jnp.array([[[1.0], [2.0]], [[0.0], [4.0]]])  # [2, B=2, 1]
    y = jnp.array([[1.5], [2.0]])
    got = float(losses.critic_loss(pred, y, False, 1.0, jnp.ones(2)))
    np.testing.assert_allclose(got, (0.25 + 0) / 2 + (2.25 + 4) / 2)
