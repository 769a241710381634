"""The per-sample reference of the flow actor, which the batched path is tested and benchmarked
against.

This is the flow actor as first written: every function handles ONE sample and the actor
`jax.vmap`s it over the batch (the velocity through Flax's `MultiHeadDotProductAttention`, the
JVPs of each sample vmapped over its tangents). `fpdrl_mjx.networks.flow` computes the same
function batched over the whole batch, written for XLA; `tests/test_flow_reference.py` holds the
two to the same actions, log-probs and gradients, and `python -m bench.flow_cost --paths reference`
measures this one. Both use the same parameter tree, so parameters (and checkpoints) of either
work in the other. Kept as it was, not as a second production path: change the batched path and
test it against this one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from fpdrl_mjx.networks.base import Actor, Params, row_keys, standard_normal_logpdf, tanh_squash
from fpdrl_mjx.networks.euler import resolve_trace, time_grid, unroll_for
from fpdrl_mjx.networks.flow import check_flow_args
from fpdrl_mjx.networks.velocity import sinusoidal_time_features

VelocityFn = Callable[[jax.Array, jax.Array], jax.Array]  # (t scalar, a[d]) -> v[d], ONE sample


def euler_step_density(
    velocity_fn: VelocityFn,
    t: jax.Array,
    a: jax.Array,
    dt: float,
    key: jax.Array | None,
    *,
    trace: str,
    hutchinson_probes: int = 1,
) -> tuple[jax.Array, jax.Array]:
    """One Euler step's velocity v[d] and log-density decrease (scalar) at (t, a[d]): dt Tr J
    ("exact"; "hutchinson" in expectation), dt Tr J - dt^2 ||J||_F^2 / 2 ("hutchinson2", in
    expectation), log|det(I + dt J)| ("logdet"); see `fpdrl_mjx.networks.euler`."""
    d = a.shape[-1]
    f = lambda x: velocity_fn(t, x)
    v, jvp = jax.linearize(f, a)
    if trace == "exact":
        cols = jax.vmap(jvp)(jnp.eye(d, dtype=a.dtype))  # [d, d] = J^T
        dlogp = dt * jnp.trace(cols)
    elif trace in ("hutchinson", "hutchinson2"):
        if key is None:
            raise ValueError(f"trace={trace!r} needs a key for the probes")
        eps = jax.random.rademacher(key, (hutchinson_probes, d), dtype=a.dtype)  # [P, d]
        jeps = jax.vmap(jvp)(eps)  # [P, d]
        dlogp = dt * jnp.mean(jnp.sum(eps * jeps, axis=-1))
        if trace == "hutchinson2":
            dlogp = dlogp - 0.5 * dt**2 * jnp.mean(jnp.sum(jeps * jeps, axis=-1))
    elif trace == "logdet":
        jac_t = jax.vmap(jvp)(jnp.eye(d, dtype=a.dtype))  # [d, d] = J^T
        _, dlogp = jnp.linalg.slogdet(jnp.eye(d, dtype=a.dtype) + dt * jac_t)
    else:
        raise ValueError(f"unresolved trace mode {trace!r} (call resolve_trace first)")
    return v, dlogp


def flow_sample_and_logprob(
    velocity_fn: VelocityFn,
    a0: jax.Array,
    key: jax.Array,
    *,
    flow_steps: int,
    trace: str,
    hutchinson_probes: int = 1,
) -> tuple[jax.Array, jax.Array]:
    """Integrate a0[d] with K Euler steps -> (u[d] pre-tanh, log p(u) scalar); `key` feeds the
    Hutchinson probes only, split into one key per step."""
    trace = resolve_trace(trace, a0.shape[-1]) if trace == "auto" else trace
    ts, dt = time_grid(flow_steps, a0.dtype)
    step_keys = jax.random.split(key, flow_steps)  # [K] keys

    def body(carry, xs):
        a, logp = carry
        t, k = xs
        v, dlogp = euler_step_density(
            velocity_fn, t, a, dt, k, trace=trace, hutchinson_probes=hutchinson_probes
        )
        return (a + dt * v, logp - dlogp), None

    (u, logp_u), _ = jax.lax.scan(
        body, (a0, standard_normal_logpdf(a0)), (ts, step_keys), unroll=unroll_for(flow_steps)
    )
    return u, logp_u


def flow_integrate(velocity_fn: VelocityFn, a0: jax.Array, *, flow_steps: int) -> jax.Array:
    """Euler-integrate a0[d] through the flow without density bookkeeping -> u[d]."""
    ts, dt = time_grid(flow_steps, a0.dtype)
    step = lambda a, t: (a + dt * velocity_fn(t, a), None)
    u, _ = jax.lax.scan(step, a0, ts, unroll=unroll_for(flow_steps))
    return u


class _TransformerBlock(nn.Module):
    """Pre-LayerNorm block: x + MHSA(LN(x)), then x + MLP(LN(x)) with GELU; x[..., T, d_model].
    `first_only=True` returns token 0's output only, [..., 1, d_model]."""

    d_model: int
    num_heads: int
    mlp_ratio: int = 4
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, first_only: bool = False) -> jax.Array:
        h = nn.LayerNorm()(x)
        attn = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, dtype=self.dtype)
        if first_only:
            x = x[..., :1, :] + attn(h[..., :1, :], h)  # queries of token 0; keys of all
        else:
            x = x + attn(h)
        h = nn.LayerNorm()(x)
        h = nn.Dense(self.mlp_ratio * self.d_model, dtype=self.dtype)(h)
        h = nn.Dense(self.d_model, dtype=self.dtype)(nn.gelu(h))
        return x + h


class FlowVelocityNet(nn.Module):
    """v(t, a, s) over 3 tokens [action + time + state, time, state] for ONE sample; the same
    architecture and parameters as `fpdrl_mjx.networks.velocity.FlowVelocityNet`."""

    action_dim: int
    d_model: int = 64
    num_layers: int = 2
    num_heads: int = 4
    obs_hidden: Sequence[int] = (256,)
    time_features: int = 32
    out_init_scale: float = 1e-4
    dtype: Any = jnp.float32

    def setup(self) -> None:
        dense = lambda n: nn.Dense(n, dtype=self.dtype)
        self.obs_layers = [dense(h) for h in self.obs_hidden]
        self.obs_out = dense(self.d_model)
        self.action_embed = dense(self.d_model)
        self.time_embed = dense(self.d_model)
        self.token_embed = self.param(
            "token_embed", nn.initializers.normal(0.02), (3, self.d_model)
        )
        self.blocks = [
            _TransformerBlock(self.d_model, self.num_heads, dtype=self.dtype)
            for _ in range(self.num_layers)
        ]
        head = lambda: nn.Dense(
            self.action_dim,
            kernel_init=nn.initializers.variance_scaling(
                self.out_init_scale, "fan_in", "truncated_normal"
            ),
            bias_init=nn.initializers.zeros,
            dtype=self.dtype,
        )
        self.head = head()
        self.final_ln = nn.LayerNorm()
        self.head_sat = head()

    def encode_state(self, obs: jax.Array) -> jax.Array:
        """obs[..., obs_dim] -> state token [..., d_model]."""
        h = obs
        for layer in self.obs_layers:
            h = nn.gelu(layer(h))
        return self.obs_out(h).astype(obs.dtype)

    def velocity(self, t: jax.Array, a: jax.Array, s_tok: jax.Array) -> jax.Array:
        """(t scalar, a[d], s_tok[d_model]) -> v[d] for ONE sample (vmap for batches)."""
        a_tok = self.action_embed(a)
        t_tok = self.time_embed(sinusoidal_time_features(t, self.time_features))
        x = jnp.stack([a_tok + t_tok + s_tok, t_tok, s_tok], axis=0) + self.token_embed
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            x = block(x, first_only=i == last)
        v = self.head(x[0]) + self.head_sat(self.final_ln(x[0]))
        return v.astype(a.dtype)

    def __call__(self, t: jax.Array, a: jax.Array, obs: jax.Array) -> jax.Array:
        return self.velocity(t, a, self.encode_state(obs))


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
) -> Actor:
    """The reference actor; the arguments of `fpdrl_mjx.networks.flow.make_flow_actor`."""
    trace = check_flow_args(
        action_dim, flow_steps, trace, hutchinson_probes, auto_exact_max_dim, d_model, num_heads
    )
    net = FlowVelocityNet(
        action_dim=action_dim,
        d_model=d_model,
        num_layers=num_layers,
        num_heads=num_heads,
        obs_hidden=tuple(obs_hidden),
        dtype=dtype,
    )
    return flow_actor(net, flow_steps=flow_steps, trace=trace, hutchinson_probes=hutchinson_probes)


def flow_actor(
    net: FlowVelocityNet, *, flow_steps: int, trace: str, hutchinson_probes: int = 1
) -> Actor:
    """The Actor around a per-sample velocity network `net` (its own `velocity` and
    `encode_state` are called, subclasses included); `trace` already resolved."""
    action_dim = net.action_dim

    def init(key: jax.Array, obs: jax.Array) -> Params:
        t = jnp.zeros((), obs.dtype)
        a = jnp.zeros((action_dim,), obs.dtype)
        return net.init(key, t, a, obs[0])

    def velocity_fn(params: Params, s_tok: jax.Array) -> VelocityFn:
        return lambda t, a: net.apply(params, t, a, s_tok, method="velocity")

    def sampler(trace: str) -> Callable[[Params, jax.Array, jax.Array], Any]:
        def sample(params: Params, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
            batch = obs.shape[0]
            s_tok = net.apply(params, obs, method="encode_state")  # [B, d_model], once

            def one(s: jax.Array, k: jax.Array) -> tuple[jax.Array, jax.Array]:
                k_noise, k_probe = jax.random.split(k)  # probes unused unless hutchinson*
                a0 = jax.random.normal(k_noise, (action_dim,), obs.dtype)
                u, logp_u = flow_sample_and_logprob(
                    velocity_fn(params, s),
                    a0,
                    k_probe,
                    flow_steps=flow_steps,
                    trace=trace,
                    hutchinson_probes=hutchinson_probes,
                )
                return tanh_squash(u, logp_u)

            return jax.vmap(one)(s_tok, row_keys(key, batch))  # ([B, d], [B])

        return sample

    def mode(params: Params, obs: jax.Array) -> jax.Array:
        s_tok = net.apply(params, obs, method="encode_state")  # [B, d_model]
        a0 = jnp.zeros((obs.shape[0], action_dim), obs.dtype)
        one = lambda s, a: flow_integrate(velocity_fn(params, s), a, flow_steps=flow_steps)
        return jnp.tanh(jax.vmap(one)(s_tok, a0))  # [B, d]

    return Actor(
        init=jax.jit(init),
        sample=sampler(trace),
        mode=mode,
        sample_exact=sampler("logdet"),
        exact_log_prob=trace == "logdet",
    )
