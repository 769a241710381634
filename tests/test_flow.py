"""Flow actor: Euler sampler densities vs closed forms, Hutchinson unbiasedness, actor contract,
the stacked LayerNorm's hand-written backward pass against JAX's (the velocity's JVPs and the
whole actor against the per-sample reference: tests/test_flow_reference.py)."""

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fpdrl_mjx.networks import stacked
from fpdrl_mjx.networks.base import tanh_squash
from fpdrl_mjx.networks.euler import (
    euler_step_density,
    flow_integrate,
    flow_sample_and_logprob,
    flow_sample_logdet_folds,
    linearized,
    mixed_orientation,
    resolve_trace,
)
from fpdrl_mjx.networks.flow import FlowVelocityNet, make_flow_actor
from fpdrl_mjx.networks.velocity import _TransformerBlock

# Small network: keeps every compile in this file short on 2 CPU cores.
SMALL = dict(d_model=16, num_layers=1, num_heads=2, obs_hidden=(32,))
OBS_DIM = 5
KEY0 = jax.random.key(0)  # probe key; unused by the deterministic trace modes


def _probes(key, shape):
    return jax.random.rademacher(key, shape, dtype=jnp.float32)


def _affine_field(d: int, seed: int):
    """v(t, a) = A a + b + t c row by row (a[..., d]), fixed random small A; returns
    (v, A, b, c), the latter float64."""
    rng = np.random.default_rng(seed)
    A = 0.4 * rng.standard_normal((d, d))
    b = 0.3 * rng.standard_normal(d)
    c = 0.3 * rng.standard_normal(d)
    Aj, bj, cj = (jnp.asarray(x, jnp.float32) for x in (A, b, c))
    return (lambda t, a: a @ Aj.T + bj + t * cj), A, b, c


def _np_gauss_logpdf(x, mean, cov):
    diff = x - mean
    _, logdet = np.linalg.slogdet(2 * np.pi * cov)
    return -0.5 * diff @ np.linalg.solve(cov, diff) - 0.5 * logdet


@pytest.mark.parametrize("d,K", [(2, 4), (3, 3)])
def test_affine_logdet_is_exact_gaussian_density(d, K):
    """Affine field => Euler map u = M a0 + c, u ~ N(c, M M^T); 'logdet' must give that density."""
    v, A, b, c = _affine_field(d, seed=d)
    dt = 1.0 / K
    # Closed form in float64: each step is a -> (I + dt A) a + dt (b + t_i c).
    M, off = np.eye(d), np.zeros(d)
    for i in range(K):
        step = np.eye(d) + dt * A
        M, off = step @ M, step @ off + dt * (b + (i / K) * c)
    cov = M @ M.T
    a0 = np.random.default_rng(1).standard_normal((5, d))  # a batch of 5 rows
    u, logp = jax.jit(
        lambda a0: flow_sample_and_logprob(linearized(v), a0, None, flow_steps=K, trace="logdet")
    )(jnp.asarray(a0, jnp.float32))
    for i, row in enumerate(a0):
        np.testing.assert_allclose(np.asarray(u[i]), M @ row + off, rtol=1e-5, atol=1e-5)
        want = _np_gauss_logpdf(M @ row + off, off, cov)
        np.testing.assert_allclose(float(logp[i]), want, atol=1e-5)


@pytest.mark.parametrize("d,K", [(2, 4), (3, 3)])
def test_affine_exact_trace_matches_numpy(d, K):
    """'exact' integrates the continuous-time trace: log N(a0) - sum_i dt Tr(A) = ... - Tr(A)."""
    v, A, _, _ = _affine_field(d, seed=d)
    a0 = np.random.default_rng(2).standard_normal((4, d))
    _, logp = flow_sample_and_logprob(
        linearized(v), jnp.asarray(a0, jnp.float32), None, flow_steps=K, trace="exact"
    )
    expected = -0.5 * np.sum(a0**2, -1) - 0.5 * d * math.log(2 * math.pi) - np.trace(A)
    np.testing.assert_allclose(np.asarray(logp), expected, atol=1e-5)


def test_logdet_density_matches_histogram_1d():
    """Nonlinear monotone 1-D flow: the 'logdet' density predicts the samples' histogram.

    Model side: exp(logp) along the sampler's own outputs for a fine a0 grid (u is monotone in a0)
    gives the density curve, integrated per histogram bin (no binning bias). Data side: 10^5
    samples. The continuous-time 'exact' trace is NOT the density of the K=4 Euler sampler, and
    the test checks it is visibly off, so it really discriminates.
    """
    K = 4
    v = lambda t, a: 0.8 * jnp.sin(2.0 * a) + t * a  # step slope >= 1 - 1.6 dt > 0: invertible
    run = {
        tr: jax.jit(
            lambda x, tr=tr: flow_sample_and_logprob(linearized(v), x, None, flow_steps=K, trace=tr)
        )
        for tr in ("logdet", "exact")
    }
    n = 100_000
    u, _ = run["logdet"](jax.random.normal(jax.random.key(0), (n, 1), jnp.float32))
    counts, edges = np.histogram(np.asarray(u[:, 0], np.float64), bins=60)
    freq = counts / n
    keep = counts >= 400  # ~5% relative noise or better per kept bin
    assert keep.sum() >= 20

    grid = jnp.linspace(-6.0, 6.0, 40001, dtype=jnp.float32)[:, None]  # a0 grid
    errors = {}
    for tr, f in run.items():
        ug, lg = f(grid)
        ug, pg = np.asarray(ug[:, 0], np.float64), np.exp(np.asarray(lg, np.float64))
        assert np.all(np.diff(ug) > 0)
        cdf = np.concatenate([[0.0], np.cumsum(0.5 * (pg[1:] + pg[:-1]) * np.diff(ug))])
        mass = np.diff(np.interp(edges, ug, cdf))  # model probability of each bin
        errors[tr] = (np.abs(mass[keep] - freq[keep]) / freq[keep]).mean()
        if tr == "logdet":
            assert abs(cdf[-1] - 1.0) < 1e-3  # a proper density of u
    assert errors["logdet"] < 0.05, errors  # measured ~0.02 (sampling noise)
    assert errors["exact"] > 0.08, errors  # measured ~0.16 (Euler vs continuous-time trace)


def _nonlinear_field_6d():
    rng = np.random.default_rng(3)
    W = jnp.asarray(rng.standard_normal((6, 6)), jnp.float32)
    D = jnp.asarray(rng.uniform(0.5, 1.5, 6), jnp.float32)
    # Sizeable off-diagonal Jacobian (W) so single probes really are noisy. Row by row.
    return lambda t, a: D * a + jnp.tanh(a @ W.T + t) + 0.3 * jnp.sin(a) * (1 + t)


def test_hutchinson_mean_matches_exact_trace():
    """Many rows of the same a, each with its own probe: the row estimates average to the
    trace (rows are independent, so this also checks each row sees its own probe)."""
    v = linearized(_nonlinear_field_6d())
    a = jax.random.normal(jax.random.key(4), (6,))
    t, dt = jnp.float32(0.25), 0.25
    rows = jnp.broadcast_to(a, (4000, 6))
    est = jax.jit(lambda eps: euler_step_density(v, t, rows[: eps.shape[1]], dt, eps,
                                                 trace="hutchinson")[1])  # fmt: skip
    samples = np.asarray(est(_probes(jax.random.key(5), (1, 4000, 6))))
    _, exact = euler_step_density(v, t, a[None], dt, None, trace="exact")
    exact = float(exact[0])
    jac = jax.jacfwd(_nonlinear_field_6d(), 1)(t, a)
    np.testing.assert_allclose(float(np.asarray(jac).trace()) * dt, exact, rtol=1e-5)
    assert samples.std() > 0.05 * abs(exact)  # genuinely stochastic, not the exact trace
    assert abs(samples.mean() - exact) < 0.03 * abs(exact)
    # P probes average P single-probe estimates: same mean, and variance divided by ~P.
    s8 = np.asarray(est(_probes(jax.random.key(6), (8, 1000, 6))))
    assert abs(s8.mean() - exact) < 0.03 * abs(exact)
    assert s8.var() < samples.var() / 4


def test_hutchinson2_mean_is_the_trace_less_half_the_squared_frobenius_norm():
    """hutchinson2's mean is dt Tr J - dt^2 ||J||_F^2 / 2 (numpy from the full Jacobian); on an
    expanding linear field it credits less than the true log|det(I + dt J)|, the trace more."""
    v = _nonlinear_field_6d()
    a = jax.random.normal(jax.random.key(4), (6,))
    t, dt = jnp.float32(0.25), 0.25
    jac = np.asarray(jax.jacfwd(v, 1)(t, a), np.float64)
    want = dt * np.trace(jac) - 0.5 * dt**2 * np.sum(jac**2)
    rows = jnp.broadcast_to(a, (4000, 6))
    eps = _probes(jax.random.key(5), (1, 4000, 6))
    est = jax.jit(lambda eps: euler_step_density(linearized(v), t, rows, dt, eps,
                                                 trace="hutchinson2")[1])  # fmt: skip
    samples = np.asarray(est(eps))
    assert samples.std() > 0.05 * abs(want)
    assert abs(samples.mean() - want) < 4 * samples.std() / math.sqrt(len(samples))
    for scale in (0.5, 4.0, 40.0):  # J = scale * I: log(1 + dt scale) per dimension
        lin = linearized(lambda t, a, c=scale: c * a)
        step = lambda tr, f=lin: euler_step_density(f, t, a[None], dt, eps[:, :1], trace=tr)[1]
        got = {tr: float(step(tr)[0]) for tr in ("hutchinson", "hutchinson2", "logdet")}
        assert got["hutchinson2"] < got["logdet"] < got["hutchinson"], (scale, got)
        np.testing.assert_allclose(got["logdet"], 6 * math.log1p(dt * scale), rtol=1e-5)


def test_hutchinson_logprob_unbiased_along_flow():
    """With a0 fixed, the Hutchinson log p(u) averaged over probe keys equals the exact one."""
    v = linearized(_nonlinear_field_6d())
    a0 = jnp.broadcast_to(jax.random.normal(jax.random.key(6), (6,)), (2000, 6))
    run = lambda k, tr: flow_sample_and_logprob(v, a0, k, flow_steps=4, trace=tr)
    u_ex, lp_ex = run(None, "exact")
    keys = jax.random.split(jax.random.key(7), 2000)  # one probe key per row
    u_h, lp_h = jax.jit(lambda k: run(k, "hutchinson"))(keys)
    np.testing.assert_allclose(np.asarray(u_h), np.asarray(u_ex), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(lp_ex), float(lp_ex[0]), rtol=1e-6)  # rows alike
    lp_ex = lp_ex[0]
    lp_h = np.asarray(lp_h)
    sem = lp_h.std() / math.sqrt(len(lp_h))
    assert abs(lp_h.mean() - float(lp_ex)) < 4 * sem + 1e-3


def test_flow_integrate_matches_sampler_path():
    v, _, _, _ = _affine_field(3, seed=3)
    a0 = jnp.asarray([[0.3, -1.0, 0.5], [1.2, 0.1, -0.4]], jnp.float32)
    u1 = flow_integrate(v, a0, flow_steps=5)
    u2, _ = flow_sample_and_logprob(linearized(v), a0, None, flow_steps=5, trace="exact")
    np.testing.assert_allclose(np.asarray(u1), np.asarray(u2), rtol=1e-6)


def test_tanh_squash_integrates_to_one_and_is_stable():
    """Gaussian-through-tanh in 1-D: density on (-1, 1) from the actor's formula integrates to 1."""
    for m, s in [(0.0, 1.0), (0.7, 0.5), (-1.5, 0.9)]:
        u = np.linspace(m - 10 * s, m + 10 * s, 40001)
        logp_u = -0.5 * ((u - m) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi)
        _, logp = tanh_squash(
            jnp.asarray(u[:, None], jnp.float32), jnp.asarray(logp_u, jnp.float32)
        )
        x = np.tanh(u)  # quadrature over the action grid x in (-1, 1)
        mass = np.trapezoid(np.exp(np.asarray(logp, np.float64)), x)
        assert abs(mass - 1.0) < 1e-3, (m, s, mass)
    # Saturated tanh: the naive log(1 - tanh^2) is -inf here; the stable form stays finite.
    big = jnp.asarray([[20.0], [-30.0]], jnp.float32)
    _, lp = tanh_squash(big, jnp.zeros(2))
    np.testing.assert_allclose(
        np.asarray(lp), [-2 * (math.log(2) - 20), -2 * (math.log(2) - 30)], rtol=1e-6
    )


def test_resolve_trace():
    assert resolve_trace("auto", 6) == "exact"
    assert resolve_trace("auto", 7) == "hutchinson"
    assert resolve_trace("auto", 3, auto_exact_max_dim=2) == "hutchinson"
    assert resolve_trace("logdet", 17) == "logdet"
    with pytest.raises(ValueError):
        resolve_trace("bogus", 3)


def _obs(batch=8, seed=0):
    return jax.random.normal(jax.random.key(seed), (batch, OBS_DIM))


def _cfg(num_layers: int) -> dict:
    # num_layers=0 (no Transformer block) compiles ~3x faster; v is then affine in a with a full
    # Jacobian (head @ action embedding), which is all the trace-mode plumbing tests need.
    return {**SMALL, "num_layers": num_layers}


@functools.cache
def _params(d: int, num_layers: int):
    """Params depend only on the architecture (not K or trace), so tests share one init each."""
    return make_flow_actor(d, **_cfg(num_layers)).init(jax.random.key(1), _obs())


def _sq_norm(tree) -> float:
    return float(sum(jnp.sum(x**2) for x in jax.tree_util.tree_leaves(tree)))


@pytest.mark.parametrize(
    "d,trace,K,num_layers", [(3, "exact", 4, 1), (8, "hutchinson", 2, 0), (2, "logdet", 1, 0)]
)
def test_flow_actor_contract(d, trace, K, num_layers):
    actor = make_flow_actor(d, flow_steps=K, trace=trace, **_cfg(num_layers))
    obs = _obs()
    params = _params(d, num_layers)
    sample = jax.jit(actor.sample)
    act, logp = sample(params, obs, jax.random.key(2))
    assert act.shape == (8, d) and logp.shape == (8,)
    assert act.dtype == jnp.float32 and logp.dtype == jnp.float32
    assert bool(jnp.all(jnp.abs(act) < 1.0)) and bool(jnp.all(jnp.isfinite(logp)))
    act2, _ = sample(params, obs, jax.random.key(3))
    assert not np.allclose(np.asarray(act), np.asarray(act2))  # stochastic in the key
    # Near-identity init: u ~ a0, so (action, log_prob) are close to those of tanh(N(0, I)).
    # Row i's base noise comes from its own key: the first half of split(row key i).
    row = jax.random.split(jax.random.key(2), 8)
    a0 = jax.vmap(lambda k: jax.random.normal(jax.random.split(k)[0], (d,)))(row)
    _, lp_base = tanh_squash(a0, -0.5 * jnp.sum(a0**2, -1) - 0.5 * d * math.log(2 * math.pi))
    np.testing.assert_allclose(np.asarray(act), np.tanh(np.asarray(a0)), atol=0.1)
    np.testing.assert_allclose(np.asarray(logp), np.asarray(lp_base), atol=0.5)
    mode = jax.jit(actor.mode)
    m1, m2 = mode(params, obs), mode(params, obs)
    assert m1.shape == (8, d) and np.array_equal(np.asarray(m1), np.asarray(m2))
    assert bool(jnp.all(jnp.abs(m1) < 1.0))
    if num_layers:  # without a block the action token never attends to the state token
        assert not np.allclose(np.asarray(m1[0]), np.asarray(m1[1]))  # conditioned on the state


def test_flow_actor_gradients():
    """Reparameterised gradients of mean(log_prob) and mean(action) are finite and reach the
    state encoder and the attention block (one jacrev = one compile for both objectives)."""
    # K=1 keeps this (the file's costliest compile: 2nd-order autodiff through attention) short.
    actor = make_flow_actor(3, flow_steps=1, trace="exact", **_cfg(1))
    obs, params = _obs(), _params(3, 1)

    def objectives(p):
        act, logp = actor.sample(p, obs, jax.random.key(2))
        return jnp.stack([jnp.mean(logp), jnp.mean(act)])

    jac = jax.jit(jax.jacrev(objectives))(params)  # every leaf: [2, *leaf.shape]
    for i in range(2):
        g = jax.tree_util.tree_map(lambda x, i=i: x[i], jac)
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(g))
        assert _sq_norm(g) > 0
        assert _sq_norm(g["params"]["obs_out"]) > 0 and _sq_norm(g["params"]["blocks_0"]) > 0


@pytest.mark.parametrize("d,trace", [(8, "hutchinson"), (8, "hutchinson2"), (2, "logdet")])
def test_flow_actor_gradients_other_traces(d, trace):
    actor = make_flow_actor(d, flow_steps=2, trace=trace, **_cfg(0))
    obs, params = _obs(), _params(d, 0)
    g = jax.jit(jax.grad(lambda p: jnp.mean(actor.sample(p, obs, jax.random.key(2))[1])))(params)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(g))
    assert _sq_norm(g["params"]["action_embed"]) > 0  # the trace term depends on the params


@pytest.mark.parametrize("trace", ["exact", "hutchinson"])
def test_sample_exact_is_the_logdet_density_of_the_same_actions(trace):
    """sample_exact draws what sample draws (same key) with the logdet actor's log-prob. The
    same actions up to float32 rounding, not bit for bit: the primal shares its GEMMs with the
    JVPs' tangents (1 + P rows of them for `sample`, 1 + d for `sample_exact`), and the CPU's
    GEMM may sum a row in another order at another size."""
    d = 3
    obs, key = _obs(), jax.random.key(4)
    actor = make_flow_actor(d, trace=trace, **_cfg(1))
    logdet = make_flow_actor(d, trace="logdet", **_cfg(1))
    params = jax.tree_util.tree_map(lambda x: x * 3.0, _params(d, 1))  # a clearly curved flow
    run = jax.jit(lambda p: (actor.sample(p, obs, key), actor.sample_exact(p, obs, key),
                             logdet.sample(p, obs, key),
                             actor.sample_exact_folds(p, obs, key)))  # fmt: skip
    (act, lp), (act_x, lp_x), (act_l, lp_l), (act_f, lp_f, folded) = run(params)
    # the diagnostics' call: sample_exact's actions and density, with each step's flags
    np.testing.assert_array_equal(np.asarray(act_f), np.asarray(act_x))
    np.testing.assert_array_equal(np.asarray(lp_f), np.asarray(lp_x))
    assert folded.shape == (4, obs.shape[0]) and folded.dtype == jnp.bool_  # K = 4 (the default)
    np.testing.assert_allclose(np.asarray(act_x), np.asarray(act), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(act_l), np.asarray(act), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(act_l), np.asarray(act_x))  # the same program
    np.testing.assert_allclose(np.asarray(lp_x), np.asarray(lp_l), rtol=1e-5)
    assert not np.allclose(np.asarray(lp_x), np.asarray(lp), rtol=1e-3)  # the estimate differs


@pytest.mark.parametrize("d,resolved", [(2, "exact"), (8, "hutchinson")])
def test_auto_trace_dispatch(d, resolved):
    obs = _obs()
    auto = make_flow_actor(d, trace="auto", **_cfg(0))
    explicit = make_flow_actor(d, trace=resolved, **_cfg(0))
    other = make_flow_actor(d, trace="hutchinson" if resolved == "exact" else "exact", **_cfg(0))
    # Scale the weights so the flow is clearly non-trivial and the modes' log-probs differ.
    params = jax.tree_util.tree_map(lambda x: x * 30.0, _params(d, 0))
    key = jax.random.key(1)
    run = jax.jit(lambda p: [a.sample(p, obs, key)[1] for a in (auto, explicit, other)])
    lp_auto, lp_explicit, lp_other = run(params)
    np.testing.assert_allclose(lp_auto, lp_explicit, rtol=1e-6)
    assert not np.allclose(lp_auto, lp_other, rtol=1e-4)


def test_last_block_computes_only_the_action_token_yet_gives_the_same_output():
    # The last block skips the other tokens' queries and MLP; token 0's output must be what the
    # full block gives, in value and gradient, primal and tangent slots alike.
    block = _TransformerBlock(d_model=8, num_heads=2)
    z = jax.random.normal(jax.random.key(0), (3, 5, 3, 8))  # [S, B, T, d_model]
    params = jax.jit(block.init)(jax.random.key(1), z)

    @jax.jit
    def both(p):
        out = lambda p, first: block.apply(p, z, first_only=first)
        grad = lambda first: jax.grad(lambda p: jnp.sum(jnp.sin(out(p, first)[..., 0, :])))(p)
        return out(p, True), out(p, False), grad(True), grad(False)

    first, full, g_first, g_full = both(params)
    assert first.shape == (3, 5, 1, 8)
    np.testing.assert_allclose(first, full[..., :1, :], rtol=1e-5, atol=1e-6)
    assert not np.allclose(full[..., 1:, :], full[..., :1, :])  # the other tokens differ
    # atol on the scale of all the gradients: the key bias's is 0 but for rounding (softmax is
    # blind to a shift of all of a query's scores)
    scale = max(float(jnp.max(jnp.abs(y))) for y in jax.tree.leaves(g_full))
    for x, y in zip(jax.tree.leaves(g_first), jax.tree.leaves(g_full), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5 * scale)


@pytest.mark.parametrize("slots", [2, 5])
def test_stacked_layer_norm_backward_is_autodiffs(slots):
    """The hand-written backward pass of the stacked LayerNorm equals JAX's of the same formula,
    with a row of (near) zero variance among the rows; and its forward is Flax's LayerNorm with
    Flax's JVP."""
    k1, k2, k3, k4 = jax.random.split(jax.random.key(slots), 4)
    z = 2.0 * jax.random.normal(k1, (slots, 4, 3, 16)) + 0.3
    z = z.at[0, 0, 0].set(0.5)  # primal row of equal entries: var clipped at 0
    scale, bias = 1.0 + 0.3 * jax.random.normal(k2, (16,)), 0.2 * jax.random.normal(k3, (16,))
    cot = jax.random.normal(k4, z.shape)
    flax_ln = lambda x: nn.LayerNorm().apply({"params": {"scale": scale, "bias": bias}}, x)

    @jax.jit
    def run(z):
        (y, vjp), (y_ad, vjp_ad) = (jax.vjp(f, z, scale, bias) for f in
                                    (stacked.layer_norm, stacked.layer_norm_autodiff))  # fmt: skip
        y_f, jv_f = jax.vmap(lambda dx: jax.jvp(flax_ln, (z[0],), (dx,)), out_axes=(None, 0))(z[1:])
        return y, y_ad, vjp(cot), vjp_ad(cot), y_f, jv_f

    y, y_ad, grads, grads_ad, y_f, jv_f = run(z)
    np.testing.assert_array_equal(y, y_ad)
    keep = np.ones(z.shape[1:3], bool)
    keep[0, 0] = False  # that row's r = 1/sqrt(eps) amplifies rounding by ~1e9: compared apart
    for g, g_ad in zip(grads, grads_ad, strict=True):
        if g.shape == z.shape:
            np.testing.assert_allclose(g[:, keep], g_ad[:, keep], rtol=1e-4, atol=1e-4)
            assert np.all(np.isfinite(g))
        else:
            np.testing.assert_allclose(g, g_ad, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(y[0], y_f, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(y[1:, keep], jv_f[:, keep], rtol=1e-4, atol=1e-4)


def test_mode_is_zero_noise_flow():
    """mode = tanh of the same Euler flow started at a0 = 0, rebuilt here from the module."""
    d, K = 3, 3
    actor = make_flow_actor(d, flow_steps=K, **_cfg(1))
    obs = _obs()
    params = jax.tree_util.tree_map(lambda x: x * 3.0, _params(d, 1))
    net = FlowVelocityNet(action_dim=d, **_cfg(1))

    @jax.jit
    def both(p):
        s_tok = net.apply(p, obs, method=FlowVelocityNet.encode_state)  # [B, d_model]
        vel = lambda t, a, s: net.apply(p, t, a, s, method=FlowVelocityNet.velocity)
        a = jnp.zeros((obs.shape[0], d))
        for i in range(K):
            a = a + jax.vmap(lambda ai, si, i=i: vel(jnp.float32(i / K), ai, si))(a, s_tok) / K
        return actor.mode(p, obs), jnp.tanh(a)

    m, by_hand = both(params)
    np.testing.assert_allclose(m, by_hand, rtol=1e-5, atol=2e-5)


def test_bfloat16_matmuls_keep_float32_density():
    """dtype=bfloat16 changes only the matmuls: same parameters (float32), float32 outputs, and
    log-probs within bfloat16 rounding of the float32 network's."""
    d = 3
    # x2: curved (log-probs 0.7-2.2 apart across rows), short of where the unnormalised residual
    # stream makes the field so steep that rounding in one matmul moves a log-prob by 10%.
    obs, params = _obs(), jax.tree_util.tree_map(lambda x: x * 2.0, _params(d, 1))
    f32, bf16 = (
        make_flow_actor(d, trace="exact", dtype=dt, **_cfg(1)) for dt in (jnp.float32, jnp.bfloat16)
    )
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(bf16.init(KEY0, obs)))
    key = jax.random.key(2)
    (a32, lp32), (a16, lp16) = jax.jit(lambda p: [a.sample(p, obs, key) for a in (f32, bf16)])(
        params
    )
    assert a16.dtype == lp16.dtype == jnp.float32
    np.testing.assert_allclose(a16, a32, atol=3e-2)
    np.testing.assert_allclose(lp16, lp32, rtol=0.1)  # bfloat16 keeps ~3 significant digits
    assert not np.array_equal(np.asarray(lp16), np.asarray(lp32))  # the matmuls did change


def test_invalid_config():
    with pytest.raises(ValueError):
        make_flow_actor(2, flow_steps=0)
    with pytest.raises(ValueError):
        make_flow_actor(2, trace="nope")
    with pytest.raises(ValueError):
        make_flow_actor(2, d_model=10, num_heads=4)
    with pytest.raises(ValueError):
        make_flow_actor(8, hutchinson_probes=0)


def euler_fold_steps(jvp, a0, flow_steps):
    """[K, B]: each Euler step's det(I + dt J) <= 0 flags along a0's paths."""
    return flow_sample_logdet_folds(jvp, a0, flow_steps=flow_steps)[2]


def test_euler_folds_counts_the_steps_that_are_not_one_to_one():
    """v = -c a row-wise (c per row, constant in t): each Euler map a -> (1 - c dt) a of a 1-D
    action folds (det <= 0) exactly when c dt >= 1; with v = -a^3 the step's Jacobian term
    -3 a^2 dt shrinks with |a| along a path, so only its first steps fold where |a| starts
    large."""

    def euler_folds(jvp, a0, flow_steps):  # the fraction of each path's steps flagged
        return np.mean(np.asarray(euler_fold_steps(jvp, a0, flow_steps=flow_steps)), axis=0)

    c = jnp.array([0.5, 4.0, 8.0])[:, None]  # dt = 1/4: 0.125, 1.0, 2.0
    linear = linearized(lambda t, a: -c * a)
    np.testing.assert_array_equal(euler_folds(linear, jnp.ones((3, 1)), flow_steps=4), [0, 1, 1])
    # in 2-D, I + dt J = -I (c dt = 2) is a half-turn: det +1, one to one, no fold
    np.testing.assert_array_equal(euler_folds(linear, jnp.ones((3, 2)), flow_steps=4), [0, 1, 0])
    # a0 = 2: J dt = -3 * 1 * 4 / 4 = -3 (folds), then a = 2 - 2 = 0: J = 0, no more folds
    cubic = linearized(lambda t, a: -(a**3))
    np.testing.assert_allclose(
        euler_folds(cubic, jnp.array([[2.0], [0.1]]), flow_steps=4), [0.25, 0.0]
    )


def test_mixed_orientation_tells_a_fold_from_a_reflection():
    """Per state, its samples' det signs at each Euler step: one state's map that flips every
    sample (v = -4a, dt = 1/4: I + dt J = 0, flagged at every point) is no evidence of a fold;
    v = -a^3 from a0 = 2 and 0.1 (two samples of one state) flags the first and not the second
    at step 1: that state's map changes orientation, so it folds."""
    flip = linearized(lambda t, a: -4.0 * a)
    cubic = linearized(lambda t, a: -(a**3))
    both = euler_fold_steps(cubic, jnp.array([[2.0], [0.1]]), flow_steps=4)  # [K=4, 2]
    assert both.shape == (4, 2) and both.dtype == jnp.bool_
    np.testing.assert_array_equal(both[:, 0], [True, False, False, False])
    assert not both[:, 1].any()
    np.testing.assert_array_equal(mixed_orientation(both, 2), [True])
    flips = euler_fold_steps(flip, jnp.array([[2.0], [0.1]]), flow_steps=4)
    assert flips.all()
    np.testing.assert_array_equal(mixed_orientation(flips, 2), [False])
    # two states of two samples each, the rows of a state consecutive: [fold, flip]
    joined = jnp.concatenate([both, flips], axis=1)
    np.testing.assert_array_equal(mixed_orientation(joined, 2), [True, False])


def test_flow_state_encoder_takes_the_first_flow_encoder_layers_of_actor_hidden():
    import dataclasses

    from fpdrl_mjx.config import Config
    from fpdrl_mjx.nets import make_actor

    for layers, want in ((1, [(5, 16)]), (2, [(5, 16), (16, 8)])):
        cfg = dataclasses.replace(Config(), actor_hidden=(16, 8), flow_encoder_layers=layers,
                                  d_model=8, num_heads=2, num_layers=1)  # fmt: skip
        p = make_actor(cfg, 2).init(jax.random.PRNGKey(0), jnp.zeros((1, 5)))["params"]
        enc = [p[f"obs_layers_{i}"]["kernel"].shape for i in range(len(want))]
        assert enc == want and f"obs_layers_{len(want)}" not in p
        assert p["obs_out"]["kernel"].shape == (want[-1][1], 8)
