"""Flow-matching policy: a Transformer velocity field integrated by Euler steps, with log-density.

The policy (paper, Method 3.1) pushes a0 ~ N(0, I_d) through K Euler steps of a learned velocity
field v(t, a, s) and squashes the result with tanh; SAC needs log pi(a|s), which the path's
change of variables gives (`euler.py`: the trace, exact or Hutchinson-estimated, or the exact
log|det| of each Euler step). This module checks the actor's arguments and wraps a velocity
network (`velocity.py`) into an `Actor`; `flow_reference.py` holds the per-sample version it is
tested and benchmarked against.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp

from fpdrl_mjx.networks.base import Actor, Params, row_keys, tanh_squash
from fpdrl_mjx.networks.euler import (
    JvpFn,
    VelocityFn,
    flow_integrate,
    flow_sample_and_logprob,
    flow_sample_logdet_folds,
    resolve_trace,
)
from fpdrl_mjx.networks.stacked import ATTENTION_IMPLS
from fpdrl_mjx.networks.velocity import FlowVelocityNet

__all__ = ["FlowVelocityNet", "check_flow_args", "flow_actor", "make_flow_actor"]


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
    "hutchinson2" (the same JVPs, with the second-order term: `euler.euler_step_density`), "logdet"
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

    # The named scope "velocity" marks the field's ops for profiles (bench.profile_loop).
    def velocity_fn(params: Params, s_tok: jax.Array) -> VelocityFn:
        def v(t: jax.Array, a: jax.Array) -> jax.Array:
            with jax.named_scope("velocity"):
                return net.apply(params, t, a, s_tok, method="velocity")

        return v

    def velocity_jvp(params: Params, s_tok: jax.Array) -> JvpFn:
        def v_jvp(t: jax.Array, a: jax.Array, x: jax.Array):
            with jax.named_scope("velocity"):
                return net.apply(params, t, a, s_tok, x, method="velocity_jvp")

        return v_jvp

    def start(params: Params, obs: jax.Array, key: jax.Array):
        # Row i's noise comes from its own key alone: the base noise from the first half of
        # split(key_i), the probes from the second (unused unless hutchinson*).
        halves = jax.vmap(jax.random.split)(row_keys(key, obs.shape[0]))  # [B, 2]
        draw = lambda k: jax.random.normal(k, (action_dim,), obs.dtype)
        a0 = jax.vmap(draw)(halves[:, 0])  # [B, d]
        s_tok = net.apply(params, obs, method="encode_state")  # [B, d_model], once
        return a0, halves[:, 1], velocity_jvp(params, s_tok)

    def sample(params: Params, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        a0, probe_keys, jvp = start(params, obs, key)
        u, logp_u = flow_sample_and_logprob(
            jvp, a0, probe_keys, flow_steps=flow_steps, trace=trace,
            hutchinson_probes=hutchinson_probes,
        )  # fmt: skip
        return tanh_squash(u, logp_u)  # ([B, d], [B])

    def sample_exact_folds(params: Params, obs: jax.Array, key: jax.Array):
        a0, _, jvp = start(params, obs, key)  # the paths of `sample`'s actions
        u, logp_u, folded = flow_sample_logdet_folds(jvp, a0, flow_steps=flow_steps)
        return (*tanh_squash(u, logp_u), folded)  # ([B, d], [B], [K, B])

    def sample_exact(params: Params, obs: jax.Array, key: jax.Array):
        return sample_exact_folds(params, obs, key)[:2]  # the flags unused: not computed

    def mode(params: Params, obs: jax.Array) -> jax.Array:
        s_tok = net.apply(params, obs, method="encode_state")  # [B, d_model]
        a0 = jnp.zeros((obs.shape[0], action_dim), obs.dtype)  # the base distribution's mode
        return jnp.tanh(flow_integrate(velocity_fn(params, s_tok), a0, flow_steps=flow_steps))

    # init is jitted: eager Flax init dispatches op by op and takes seconds on CPU.
    return Actor(
        init=jax.jit(init),
        sample=sample,
        mode=mode,
        sample_exact=sample_exact,
        exact_log_prob=trace == "logdet",
        sample_exact_folds=sample_exact_folds,
    )
