"""The Euler path of a velocity field and its log-density, on the whole batch at once.

The flow policy (paper, Method 3.1) pushes a0 ~ N(0, I_d) through K Euler steps of a velocity
field v(t, a); its log-density follows the instantaneous change of variables
d log p / dt = -Tr(dv/da), with the trace exact (low-dimensional actions) or Hutchinson-estimated
(high-dimensional), or is replaced by the exact log|det| of each discrete Euler step.

a[B, d] with a field whose rows are independent (row i of v depends on row i of a alone), so one
JVP of the batched field with a tangent per row gives every row's J_i x_i, and a network's
`velocity_jvp` gives v and all the JVPs of a step in one pass (`velocity.py`). `flow.py` builds
the actor on these; `flow_reference.py` is the per-sample version they are tested against.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from fpdrl_mjx.config import TRACES
from fpdrl_mjx.networks.base import row_keys, standard_normal_logpdf

__all__ = [
    "JvpFn", "MAX_UNROLL", "VelocityFn", "draw_probes", "euler_step_density",
    "euler_step_slogdet", "flow_integrate", "flow_sample_and_logprob", "flow_sample_logdet_folds",
    "linearized", "mixed_orientation", "resolve_trace", "time_grid", "unroll_for",
]  # fmt: skip

# (t scalar, a[B, d]) -> v[B, d], row i of v a function of row i of a alone
VelocityFn = Callable[[jax.Array, jax.Array], jax.Array]
# (t scalar, a[B, d], tangents[P, B, d] or [P, 1, d]) -> (v[B, d], J x [P, B, d]): the velocity
# and, row by row, its JVP J_i x_i along each tangent (a [P, 1, d] tangent: the same x every row)
JvpFn = Callable[[jax.Array, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]

MAX_UNROLL = 8  # flow_steps up to this are unrolled (see unroll_for)


def resolve_trace(trace: str, action_dim: int, auto_exact_max_dim: int = 6) -> str:
    """Map "auto" to "exact" (d <= auto_exact_max_dim) or "hutchinson"; validate the others."""
    if trace not in TRACES:  # the one list of the modes, in the (jax-free) config module
        raise ValueError(f"trace must be one of {TRACES}, got {trace!r}")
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
    if trace == "exact":
        eye = jnp.eye(d, dtype=a.dtype)
        v, cols = velocity_jvp(t, a, eye[:, None, :])  # cols[k, i, j] = (J_i)_jk
        dlogp = dt * jnp.einsum("kik->i", cols)  # the diagonal k = j, summed
    elif trace == "logdet":
        v, _, dlogp = euler_step_slogdet(velocity_jvp, t, a, dt)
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


def euler_step_slogdet(
    velocity_jvp: JvpFn, t: jax.Array, a: jax.Array, dt: float
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One Euler map a -> a + dt v(t, a) at (t, a[B, d]): v[B, d] and the sign and log|det| [B]
    of its Jacobian I + dt J (d JVPs along the basis vectors, the same each row). Its log|det|
    makes log_prob the true density of the discrete sampler's output (no ODE discretisation
    error) where the map is one-to-one; det(I + dt J^T) = det(I + dt J)."""
    eye = jnp.eye(a.shape[-1], dtype=a.dtype)
    v, cols = velocity_jvp(t, a, eye[:, None, :])  # cols[k, i, j] = (J_i)_jk
    with jax.named_scope("slogdet"):  # for profiles (bench.profile_loop)
        sign, logabsdet = jnp.linalg.slogdet(eye + dt * jnp.moveaxis(cols, 0, -2))  # [B, k, j]
    return v, sign, logabsdet


def draw_probes(keys: jax.Array, flow_steps: int, probes: int, d: int, dtype: Any) -> jax.Array:
    """Rademacher probes [K, P, B, d] from per-row probe keys [B]: row i's probes of step k are
    rademacher(split(keys[i], K)[k], (P, d)), whatever the other rows are (what the per-sample
    reference draws)."""
    step_keys = jax.vmap(lambda k: jax.random.split(k, flow_steps))(keys)  # [B, K]
    draw = lambda k: jax.random.rademacher(k, (probes, d), dtype=dtype)
    eps = jax.vmap(jax.vmap(draw))(step_keys)  # [B, K, P, d]
    return jnp.transpose(eps, (1, 2, 0, 3))


def time_grid(flow_steps: int, dtype: Any) -> tuple[jax.Array, float]:
    """Uniform grid t_i = i / K for i = 0..K-1 ([K]) and dt = 1 / K."""
    if flow_steps < 1:
        raise ValueError(f"flow_steps must be >= 1, got {flow_steps}")
    return jnp.arange(flow_steps, dtype=dtype) / flow_steps, 1.0 / flow_steps


def unroll_for(flow_steps: int) -> int:
    """Scan unroll factor: fully unrolled for small K, a rolled loop beyond that.

    A while loop blocks fusion across steps; for large K a rolled loop bounds the program size
    and compile time. On XLA:CPU at K = 4 the two run and compile within ~10% of each other
    (the target sample and actor gradient at ant's and the smoke shapes, BENCHMARKS.md); on a
    GPU the choice is unmeasured.
    """
    return flow_steps if flow_steps <= MAX_UNROLL else 1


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
    if trace == "logdet":  # one integration of the exact density, its flags unused here
        return flow_sample_logdet_folds(velocity_jvp, a0, flow_steps=flow_steps)[:2]
    ts, dt = time_grid(flow_steps, a0.dtype)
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
        body, (a0, standard_normal_logpdf(a0)), (ts, probes), unroll=unroll_for(flow_steps)
    )
    return u, logp_u


def flow_sample_logdet_folds(
    velocity_jvp: JvpFn, a0: jax.Array, *, flow_steps: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`flow_sample_and_logprob` with trace="logdet" -> (u[B, d], log p(u) [B]), and [K, B]
    bool: whether each of the K Euler maps has det(I + dt J) <= 0 where the path crosses it,
    singular or orientation-reversing there (from the same slogdet). A map whose det changes
    sign folds (is not one-to-one), and there that density, which assumes it is, is wrong; one
    that reverses orientation everywhere (a reflection) need not."""
    ts, dt = time_grid(flow_steps, a0.dtype)

    def step(carry, t):
        a, logp = carry
        v, sign, logabsdet = euler_step_slogdet(velocity_jvp, t, a, dt)
        return (a + dt * v, logp - logabsdet), sign <= 0

    init = (a0, standard_normal_logpdf(a0))
    (u, logp_u), folded = jax.lax.scan(step, init, ts, unroll=unroll_for(flow_steps))
    return u, logp_u, folded


def mixed_orientation(folded: jax.Array, samples: int) -> jax.Array:
    """[S] bool from `flow_sample_logdet_folds`' [K, S * samples] flags of `samples`
    consecutive rows per state (the same state, independent a0): whether at some Euler step
    that state's samples disagree, det(I + dt J) <= 0 at some and > 0 at others. The step's
    map is one map per state, so its det changes sign between those points: it is not a local
    diffeomorphism everywhere and (generically) folds, where a reflection flags all of them or
    none."""
    per = folded.reshape(folded.shape[0], -1, samples)  # [K, S, samples]
    return jnp.any(jnp.any(per, axis=-1) & ~jnp.all(per, axis=-1), axis=0)


def flow_integrate(velocity_fn: VelocityFn, a0: jax.Array, *, flow_steps: int) -> jax.Array:
    """Euler-integrate a0[B, d] through the flow without density bookkeeping -> u[B, d]."""
    ts, dt = time_grid(flow_steps, a0.dtype)
    step = lambda a, t: (a + dt * velocity_fn(t, a), None)
    u, _ = jax.lax.scan(step, a0, ts, unroll=unroll_for(flow_steps))
    return u
