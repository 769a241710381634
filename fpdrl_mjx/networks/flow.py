"""Flow-matching policy: a Transformer velocity field integrated by Euler steps, with log-density.

The policy (paper, Method 3.1) pushes a0 ~ N(0, I_d) through K Euler steps of a learned velocity
field v(t, a, s) and squashes the result with tanh. SAC needs log pi(a|s), so alongside the sample
we integrate the instantaneous change of variables d log p / dt = -Tr(dv/da) (paper, Eq. for
log pi_phi), with the trace either exact (low-dimensional actions) or Hutchinson-estimated (high
dimensional), or replace it with the exact log|det| of each discrete Euler step.

Everything here works on the whole batch at once: a[B, d], with a velocity field whose rows are
independent (row i of v depends on row i of a alone), so one JVP of the batched field with a
tangent per row gives every row's J_i x_i, and the network's `velocity_jvp` gives v and all the
JVPs of a step in one pass (`velocity.py`). `flow_reference.py` holds the per-sample version
that this is tested and benchmarked against.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp

from fpdrl_mjx.config import TRACES
from fpdrl_mjx.networks.base import Actor, Params, row_keys, standard_normal_logpdf, tanh_squash
from fpdrl_mjx.networks.stacked import ATTENTION_IMPLS
from fpdrl_mjx.networks.velocity import FlowVelocityNet, sinusoidal_time_features

__all__ = [
    "FlowVelocityNet", "draw_probes", "euler_folds", "euler_step_density", "flow_actor",
    "flow_integrate", "flow_sample_and_logprob", "linearized", "make_flow_actor", "resolve_trace",
    "sinusoidal_time_features", "tanh_squash",
]  # fmt: skip

# (t scalar, a[B, d]) -> v[B, d], row i of v a function of row i of a alone
VelocityFn = Callable[[jax.Array, jax.Array], jax.Array]
# (t scalar, a[B, d], tangents[P, B, d] or [P, 1, d]) -> (v[B, d], J x [P, B, d]): the velocity
# and, row by row, its JVP J_i x_i along each tangent (a [P, 1, d] tangent: the same x every row)
JvpFn = Callable[[jax.Array, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]

TRACE_MODES = TRACES  # the one list of the modes, in the (jax-free) config module

_MAX_UNROLL = 8  # flow_steps up to this are unrolled (see _unroll)


def resolve_trace(trace: str, action_dim: int, auto_exact_max_dim: int = 6) -> str:
    """Map "auto" to "exact" (d <= auto_exact_max_dim) or "hutchinson"; validate the others."""
    if trace not in TRACE_MODES:
        raise ValueError(f"trace must be one of {TRACE_MODES}, got {trace!r}")
    if trace == "auto":
        return "exact" if action_dim <= auto_exact_max_dim else "hutchinson"
    return trace


def linearized(velocity_fn: VelocityFn) -> JvpFn:
    """The JvpFn of any batched velocity_fn, by `jax.linearize` (v once, then the JVPs)."""

    def velocity_jvp(t: jax.Array, a: jax.Array, tangents: jax.Array):
        v, jvp = jax.linearize(lambda x: velocity_fn(t, x), a)
        return v, jax.vmap(jvp)(jnp.broadcast_to(tangents, (tangents.shape[0], *a.shape)))

    return velocity_jvp


def euler_step_density(
    velocity_jvp: JvpFn,
    t: jax.Array,
    a: jax.Array,
    dt: float,
    probes: jax.Array | None,
    *,
    trace: str,
) -> tuple[jax.Array, jax.Array]:
    """One Euler step's velocity v[B, d] and log-density decrease [B] at (t, a[B, d]).

    The returned `dlogp` is what gets SUBTRACTED from log p: dt * Tr(dv/da) for "exact" and
    (in expectation over the Rademacher `probes` [P, B, d]) "hutchinson", and
    log|det(I + dt * dv/da)| for "logdet". "hutchinson2" adds the second-order term of
    log det(I + A) = Tr A - Tr(A^2)/2 + ..., A = dt * dv/da, with ||A||_F^2 >= |Tr(A^2)| in place
    of Tr(A^2): E = Tr A - ||A||_F^2 / 2, from the same JVPs. The trace alone credits an
    expansion in full (x where log(1 + x) is due), which an actor that maximises entropy can run
    away with; this never credits more than 1/2 per direction and step, and its mean is below
    log|det(I + A)| wherever no eigenvalue of I + A has modulus below 1. Strong contractions are
    still undercharged (3/2 per direction where I + A is singular and log|det| is -inf).
    """
    d = a.shape[-1]
    # Rows are independent, so a tangent [B, d] gives row i's J_i x_i, and one call gives v and
    # every direction's JVP (for "exact" and "logdet" the d basis vectors, the same each row).
    if trace in ("exact", "logdet"):
        eye = jnp.eye(d, dtype=a.dtype)
        v, cols = velocity_jvp(t, a, eye[:, None, :])  # cols[k, i, j] = (J_i)_jk
        if trace == "exact":  # the diagonal k = j, summed
            dlogp = dt * jnp.einsum("kik->i", cols)
        else:
            # The Euler map a -> a + dt v(t, a) has Jacobian I + dt J; its log|det| makes
            # log_prob the true density of the discrete sampler's output (no ODE
            # discretisation error). det(I + dt J^T) = det(I + dt J).
            _, dlogp = jnp.linalg.slogdet(eye + dt * jnp.moveaxis(cols, 0, -2))  # [B, k, j]
    elif trace in ("hutchinson", "hutchinson2"):
        if probes is None:
            raise ValueError(f"trace={trace!r} needs probes")
        v, jeps = velocity_jvp(t, a, probes)  # [P, B, d]
        # E[eps^T J eps] = Tr(J) for Rademacher eps (E[eps eps^T] = I), one JVP per probe.
        dlogp = dt * jnp.mean(jnp.sum(probes * jeps, axis=-1), axis=0)
        if trace == "hutchinson2":  # and E[|J eps|^2] = ||J||_F^2
            dlogp = dlogp - 0.5 * dt**2 * jnp.mean(jnp.sum(jeps * jeps, axis=-1), axis=0)
    else:
        raise ValueError(f"unresolved trace mode {trace!r} (call resolve_trace first)")
    return v, dlogp


def draw_probes(keys: jax.Array, flow_steps: int, probes: int, d: int, dtype: Any) -> jax.Array:
    """Rademacher probes [K, P, B, d] from per-row probe keys [B]: row i's probes of step k are
    rademacher(split(keys[i], K)[k], (P, d)), whatever the other rows are (what the per-sample
    reference draws)."""
    step_keys = jax.vmap(lambda k: jax.random.split(k, flow_steps))(keys)  # [B, K]
    draw = lambda k: jax.random.rademacher(k, (probes, d), dtype=dtype)
    eps = jax.vmap(jax.vmap(draw))(step_keys)  # [B, K, P, d]
    return jnp.transpose(eps, (1, 2, 0, 3))


def _time_grid(flow_steps: int, dtype: Any) -> tuple[jax.Array, float]:
    """Uniform grid t_i = i / K for i = 0..K-1 ([K]) and dt = 1 / K."""
    if flow_steps < 1:
        raise ValueError(f"flow_steps must be >= 1, got {flow_steps}")
    return jnp.arange(flow_steps, dtype=dtype) / flow_steps, 1.0 / flow_steps


def _unroll(flow_steps: int) -> int:
    """Scan unroll factor: fully unrolled for small K, a rolled loop beyond that.

    A while loop blocks fusion across steps; for large K a rolled loop bounds the program size
    and compile time. On XLA:CPU at K = 4 the two now run and compile within ~10% of each other
    (the target sample and actor gradient at ant's and the smoke shapes, BENCHMARKS.md); on a
    GPU the choice is unmeasured.
    """
    return flow_steps if flow_steps <= _MAX_UNROLL else 1


def flow_sample_and_logprob(
    velocity_jvp: JvpFn,
    a0: jax.Array,
    keys: jax.Array | None,
    *,
    flow_steps: int,
    trace: str,
    hutchinson_probes: int = 1,
) -> tuple[jax.Array, jax.Array]:
    """Integrate a0[B, d] with K Euler steps -> (u[B, d] pre-tanh, log p(u) [B]).

    log p(u) = log N(a0; 0, I) - sum_i dlogp_i, with dlogp_i from `euler_step_density`. `keys`
    (per-row keys [B], or one key split into them) only feed Hutchinson probes (a0 is given),
    `hutchinson_probes` independent draws per row and step (`draw_probes`). "auto" is resolved
    on a0's dimension with the default threshold (`resolve_trace`).
    """
    d = a0.shape[-1]
    trace = resolve_trace(trace, d) if trace == "auto" else trace
    ts, dt = _time_grid(flow_steps, a0.dtype)
    probes = None
    if trace in ("hutchinson", "hutchinson2"):
        if keys is None:
            raise ValueError(f"trace={trace!r} needs keys for the probes")
        keys = row_keys(keys, a0.shape[0])
        probes = draw_probes(keys, flow_steps, hutchinson_probes, d, a0.dtype)

    def body(carry, xs):
        a, logp = carry
        t, eps = xs
        v, dlogp = euler_step_density(velocity_jvp, t, a, dt, eps, trace=trace)
        return (a + dt * v, logp - dlogp), None

    (u, logp_u), _ = jax.lax.scan(
        body, (a0, standard_normal_logpdf(a0)), (ts, probes), unroll=_unroll(flow_steps)
    )
    return u, logp_u


def euler_folds(velocity_jvp: JvpFn, a0: jax.Array, *, flow_steps: int) -> jax.Array:
    """[B]: the fraction of a0's K Euler maps a -> a + dt v(t, a) with det(I + dt J) <= 0 at a:
    singular or orientation-reversing there. A map whose det changes sign folds (is not
    one-to-one), and there the "logdet" density, which assumes it is, is wrong; one that
    reverses orientation everywhere (a reflection) need not."""
    ts, dt = _time_grid(flow_steps, a0.dtype)
    eye = jnp.eye(a0.shape[-1], dtype=a0.dtype)

    def step(a, t):
        v, cols = velocity_jvp(t, a, eye[:, None, :])
        sign, _ = jnp.linalg.slogdet(eye + dt * jnp.moveaxis(cols, 0, -2))
        return a + dt * v, sign <= 0

    _, folded = jax.lax.scan(step, a0, ts, unroll=_unroll(flow_steps))  # [K, B]
    return jnp.mean(folded.astype(a0.dtype), axis=0)


def flow_integrate(velocity_fn: VelocityFn, a0: jax.Array, *, flow_steps: int) -> jax.Array:
    """Euler-integrate a0[B, d] through the flow without density bookkeeping -> u[B, d]."""
    ts, dt = _time_grid(flow_steps, a0.dtype)
    step = lambda a, t: (a + dt * velocity_fn(t, a), None)
    u, _ = jax.lax.scan(step, a0, ts, unroll=_unroll(flow_steps))
    return u


def check_flow_args(
    action_dim: int, flow_steps: int, trace: str, hutchinson_probes: int,
    auto_exact_max_dim: int, d_model: int, num_heads: int,
) -> str:  # fmt: skip
    """The checks of a flow actor's arguments (for callers that skip `validate`); returns the
    resolved trace mode."""
    if flow_steps < 1:
        raise ValueError(f"flow_steps must be >= 1, got {flow_steps}")
    trace = resolve_trace(trace, action_dim, auto_exact_max_dim)
    if hutchinson_probes < 1:
        raise ValueError(f"hutchinson_probes must be >= 1, got {hutchinson_probes}")
    if d_model % num_heads:
        raise ValueError(f"d_model={d_model} must be divisible by num_heads={num_heads}")
    return trace


def make_flow_actor(
    action_dim: int,
    *,
    flow_steps: int = 4,
    d_model: int = 64,
    num_layers: int = 2,
    num_heads: int = 4,
    trace: str = "auto",
    hutchinson_probes: int = 1,
    auto_exact_max_dim: int = 6,
    obs_hidden: Sequence[int] = (256,),
    dtype: Any = jnp.float32,
    attention: str = "auto",
    out_init_scale: float = 1e-4,
) -> Actor:
    """Flow-matching actor: tanh(Euler-integrated Transformer flow from N(0, I_d)), with log_prob.

    trace: "exact" (d JVPs per step), "hutchinson" (`hutchinson_probes` JVPs per step, unbiased),
    "hutchinson2" (the same JVPs, with the second-order term: `euler_step_density`), "logdet"
    (exact log|det| of each Euler step: d JVPs + a d x d slogdet), or "auto" ("exact" if
    action_dim <= auto_exact_max_dim else "hutchinson"). Resolved here, once. dtype: of the
    velocity field's matmuls (see `FlowVelocityNet.dtype`); attention: how its attention core
    runs, the same function either way (`FlowVelocityNet.attention`); "auto": "einsum" on a
    CPU (XLA:CPU's quicker form, and jaxlib 0.10.2's XLA:CPU crashes with SIGSEGV running the
    vmapped gradient of the "reduce" form on some AMD EPYC hosts), "reduce" on a GPU.
    out_init_scale: the variance scale of the velocity heads' initial weights
    (`FlowVelocityNet.out_init_scale`).
    """
    trace = check_flow_args(
        action_dim, flow_steps, trace, hutchinson_probes, auto_exact_max_dim, d_model, num_heads
    )
    if attention == "auto":
        attention = "einsum" if jax.default_backend() == "cpu" else "reduce"
    if attention not in ATTENTION_IMPLS:
        raise ValueError(f"attention must be one of {ATTENTION_IMPLS} or auto, got {attention!r}")
    net = FlowVelocityNet(
        action_dim=action_dim,
        d_model=d_model,
        num_layers=num_layers,
        num_heads=num_heads,
        obs_hidden=tuple(obs_hidden),
        dtype=dtype,
        attention=attention,
        out_init_scale=out_init_scale,
    )
    return flow_actor(net, flow_steps=flow_steps, trace=trace, hutchinson_probes=hutchinson_probes)


def flow_actor(
    net: FlowVelocityNet, *, flow_steps: int, trace: str, hutchinson_probes: int = 1
) -> Actor:
    """The Actor around a velocity network `net` (any FlowVelocityNet, subclasses included: its
    own `velocity` and `encode_state` are the ones called, on the whole batch); `trace` already
    resolved."""
    action_dim = net.action_dim

    def init(key: jax.Array, obs: jax.Array) -> Params:
        # Parameter shapes do not depend on the batch, so initialise on one sample.
        t = jnp.zeros((), obs.dtype)
        a = jnp.zeros((action_dim,), obs.dtype)
        return net.init(key, t, a, obs[0])

    def velocity_fn(params: Params, s_tok: jax.Array) -> VelocityFn:
        return lambda t, a: net.apply(params, t, a, s_tok, method="velocity")

    def velocity_jvp(params: Params, s_tok: jax.Array) -> JvpFn:
        return lambda t, a, x: net.apply(params, t, a, s_tok, x, method="velocity_jvp")

    def start(params: Params, obs: jax.Array, key: jax.Array):
        # Row i's noise comes from its own key alone: the base noise from the first half of
        # split(key_i), the probes from the second (unused unless hutchinson*).
        halves = jax.vmap(jax.random.split)(row_keys(key, obs.shape[0]))  # [B, 2]
        draw = lambda k: jax.random.normal(k, (action_dim,), obs.dtype)
        a0 = jax.vmap(draw)(halves[:, 0])  # [B, d]
        s_tok = net.apply(params, obs, method="encode_state")  # [B, d_model], once
        return a0, halves[:, 1], velocity_jvp(params, s_tok)

    def sampler(trace: str) -> Callable[[Params, jax.Array, jax.Array], Any]:
        def sample(params: Params, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
            a0, probe_keys, jvp = start(params, obs, key)
            u, logp_u = flow_sample_and_logprob(
                jvp,
                a0,
                probe_keys,
                flow_steps=flow_steps,
                trace=trace,
                hutchinson_probes=hutchinson_probes,
            )
            return tanh_squash(u, logp_u)  # ([B, d], [B])

        return sample

    def fold_fraction(params: Params, obs: jax.Array, key: jax.Array) -> jax.Array:
        a0, _, jvp = start(params, obs, key)  # the paths of `sample`'s actions
        return euler_folds(jvp, a0, flow_steps=flow_steps)

    def mode(params: Params, obs: jax.Array) -> jax.Array:
        s_tok = net.apply(params, obs, method="encode_state")  # [B, d_model]
        a0 = jnp.zeros((obs.shape[0], action_dim), obs.dtype)  # the base distribution's mode
        return jnp.tanh(flow_integrate(velocity_fn(params, s_tok), a0, flow_steps=flow_steps))

    # init is jitted: eager Flax init dispatches op by op and takes seconds on CPU.
    return Actor(
        init=jax.jit(init),
        sample=sampler(trace),
        mode=mode,
        sample_exact=sampler("logdet"),
        exact_log_prob=trace == "logdet",
        fold_fraction=fold_fraction,
    )
