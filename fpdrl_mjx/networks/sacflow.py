"""SAC-Flow policy (Zhang et al., 2025, arXiv 2509.25756) behind the common `Actor` interface.

The flow's Euler rollout a_{k+1} = a_k + dt * v(t_k, a_k, s) is a residual RNN with hidden state
a_k, so its velocity is reparameterised as a stable sequential model:

* Flow-G ("gru"): GRU-style update gate, v = z * (h - a_k), z = sigmoid(gate(s, a_k, t)),
  candidate h = cand(s, a_k, t): each step moves a_k a gated fraction of the way to h.
* Flow-T ("transformer"): v decoded from one action-time token (embed(a_k) + embed(t)) by
  post-LayerNorm decoder blocks (self-attention, cross-attention to the state token, GELU MLP)
  and a linear head; each step's token sees only itself and the state.

For SAC's log pi the rollout is noise-augmented, every step a Gaussian transition (t_k = k/K):
    a_0 ~ N(0, I),  a_{k+1} = a_k + dt * v_k + sigma_k(s) * eps_k,  eps_k ~ N(0, I),
    log pi = log N(a_0; 0, I) + sum_k log N(a_{k+1}; a_k + dt v_k, diag sigma_k^2) - log|tanh'|,
the exact joint density of the sampled path a_0..a_K (the action's marginal is intractable),
cheap (no Jacobian traces) and reparameterised through the eps.

Sources. The paper's abstract and overview: the RNN reading, Flow-G, Flow-T, the noise-augmented
rollout and its path likelihood as log pi. The authors' code (github.com/Elessar123/SAC-FLOW),
`from_scratch_code/SAC_flow_gru_jax.py`: Flow-G's gate and candidate (one swish hidden layer
over [state, a_k, time embedding]; the gate's last layer zero kernel, bias 5, so z ~ 0.99 at
init) and the noise (sigma(s) from its own MLP of the state, log sigma tanh-squashed into
[-5, 2], the same every step, not scaled by dt); `SAC_flow_transformer_jax.py` and
`offline-to-online/agents/acfql_transformer_ablation_online_sac.py`: Flow-T's layout (state
MLP to a d_model token, action projection plus time MLP, post-norm decoder layers with a 4x GELU
MLP, linear head) and the fixed-std option. Ours: one noise model for both velocities (the
from-scratch Flow-T instead draws noise on the velocity from the decoded token and leaves
-log(dt * sigma) out of log pi, which then is not the path density), LayerNorm for the code's
BatchRenorm, a sinusoidal time embedding, a learned state encoder ahead of Flow-G's input.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from fpdrl_mjx.networks.base import Actor, Params, row_keys, standard_normal_logpdf, tanh_squash
from fpdrl_mjx.networks.velocity import sinusoidal_time_features

VELOCITIES = ("transformer", "gru")


def _mlp(layers: Sequence[nn.Module], x: jax.Array, act) -> jax.Array:
    for layer in layers[:-1]:
        x = act(layer(x))
    return layers[-1](x)


class _TimeEmbed(nn.Module):
    d_model: int
    dtype: Any

    @nn.compact
    def __call__(self, t: jax.Array) -> jax.Array:
        features = sinusoidal_time_features(t, self.d_model)
        h = nn.silu(nn.Dense(self.d_model, dtype=self.dtype)(features))
        return nn.Dense(self.d_model, dtype=self.dtype)(h)


class GatedVelocity(nn.Module):
    """Flow-G: v = sigmoid(gate(x)) * (cand(x) - a), x = [state emb, a, time emb]."""

    action_dim: int
    d_model: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, ctx: jax.Array, a: jax.Array, t: jax.Array) -> jax.Array:
        x = jnp.concatenate([ctx, a, _TimeEmbed(self.d_model, self.dtype)(t)], axis=-1)
        g = nn.swish(nn.Dense(self.d_model, dtype=self.dtype, name="gate_hidden")(x))
        # Zero kernel, bias 5 (authors' code): the gate starts almost open and input-independent.
        g = nn.Dense(self.action_dim, dtype=self.dtype, kernel_init=nn.initializers.zeros,
                     bias_init=nn.initializers.constant(5.0), name="gate")(g)  # fmt: skip
        h = nn.swish(nn.Dense(self.d_model, dtype=self.dtype, name="cand_hidden")(x))
        h = nn.Dense(self.action_dim, dtype=self.dtype, name="cand")(h)
        return (jax.nn.sigmoid(g) * (h - a.astype(h.dtype))).astype(a.dtype)


class DecodedVelocity(nn.Module):
    """Flow-T: a one-token Transformer decoder over the state token, then a linear head."""

    action_dim: int
    d_model: int
    num_layers: int = 1
    num_heads: int = 4
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, ctx: jax.Array, a: jax.Array, t: jax.Array) -> jax.Array:
        tok = nn.Dense(self.d_model, dtype=self.dtype, name="action_proj")(a)
        tok = (tok + _TimeEmbed(self.d_model, self.dtype)(t))[:, None, :]  # [B, 1, d_model]
        mem = ctx[:, None, :]  # [B, 1, d_model]: the state token
        mha = dict(num_heads=self.num_heads, qkv_features=self.d_model, dtype=self.dtype)
        for i in range(self.num_layers):
            # One token per step (the paper's diagonal mask): self-attention sees only itself.
            tok = nn.LayerNorm(dtype=self.dtype)(
                tok + nn.MultiHeadDotProductAttention(**mha, name=f"self_attn_{i}")(tok, tok)
            )
            tok = nn.LayerNorm(dtype=self.dtype)(
                tok + nn.MultiHeadDotProductAttention(**mha, name=f"cross_attn_{i}")(tok, mem)
            )
            ff = nn.gelu(nn.Dense(4 * self.d_model, dtype=self.dtype)(tok))
            tok = nn.LayerNorm(dtype=self.dtype)(tok + nn.Dense(self.d_model, dtype=self.dtype)(ff))
        return nn.Dense(self.action_dim, dtype=self.dtype, name="head")(tok[:, 0]).astype(a.dtype)


class SACFlowNet(nn.Module):
    """The policy's networks and its noise-augmented rollout over given noise eps[B, K+1, d].

    `noise`: None for a learned state-dependent std, else the fixed per-step stds [K].
    """

    action_dim: int
    flow_steps: int
    velocity_kind: str = "transformer"
    d_model: int = 64
    num_layers: int = 1
    num_heads: int = 4
    obs_hidden: Sequence[int] = (256,)
    noise: tuple[float, ...] | None = None
    min_log_std: float = -5.0
    max_log_std: float = 2.0
    dtype: Any = jnp.float32

    def setup(self):
        dense = lambda widths: [nn.Dense(w, dtype=self.dtype) for w in widths]
        self.encoder = dense((*self.obs_hidden, self.d_model))
        if self.velocity_kind == "gru":
            self.vnet = GatedVelocity(self.action_dim, self.d_model, self.dtype)
        else:
            self.vnet = DecodedVelocity(
                self.action_dim, self.d_model, self.num_layers, self.num_heads, self.dtype
            )
        if self.noise is None:  # sigma(s): an MLP of the state alone (authors' code)
            self.std_net = dense((*self.obs_hidden, self.action_dim))

    def __call__(self, obs: jax.Array) -> jax.Array:
        """Touches every submodule once (for `init`): the velocity at a = 0, t = 0."""
        zeros = jnp.zeros((obs.shape[0], self.action_dim), obs.dtype)
        v = self.step_velocity(self.context(obs), zeros, zeros[:, 0])
        return v + self.log_std(obs)[0]

    def context(self, obs: jax.Array) -> jax.Array:
        """State embedding [B, d_model] (Flow-T's memory token, part of Flow-G's input)."""
        return _mlp(self.encoder, obs, nn.silu).astype(obs.dtype)

    def step_velocity(self, ctx: jax.Array, a: jax.Array, t: jax.Array) -> jax.Array:
        """v(t[B], a[B, d]) -> [B, d] given the state embedding ctx[B, d_model]."""
        return self.vnet(ctx, a, t)

    def velocity(self, obs: jax.Array, a: jax.Array, t: jax.Array) -> jax.Array:
        """v(t[B], a[B, d], s) -> [B, d]."""
        return self.vnet(self.context(obs), a, t)

    def log_std(self, obs: jax.Array) -> jax.Array:
        """Per-step noise log-std [K, B, d] (learned: the same for every step)."""
        batch = (self.flow_steps, obs.shape[0], self.action_dim)
        if self.noise is not None:
            log_std = jnp.log(jnp.asarray(self.noise, obs.dtype))
            return jnp.broadcast_to(log_std[:, None, None], batch)
        raw = jnp.tanh(_mlp(self.std_net, obs, nn.relu).astype(obs.dtype))
        lo, hi = self.min_log_std, self.max_log_std  # smooth squash, as in gaussian.py
        return jnp.broadcast_to(lo + 0.5 * (hi - lo) * (raw + 1.0), batch)


def sacflow_rollout(
    net: SACFlowNet, params: Params, obs: jax.Array, eps: jax.Array, unroll: int | None = None
) -> tuple[jax.Array, jax.Array]:
    """(obs[B, o], eps[B, K+1, d]) -> (path a_0..a_K [K+1, B, d], log density of the path [B]).

    eps[:, 0] is a_0 itself, eps[:, k+1] the noise of step k; zero eps gives the noiseless
    rollout from a_0 = 0. A scan over the K steps, `unroll` per iteration (None: all).
    """
    steps = net.flow_steps
    ctx = net.apply(params, obs, method=SACFlowNet.context)
    log_std = net.apply(params, obs, method=SACFlowNet.log_std)  # [K, B, d]
    dt = 1.0 / steps

    def step(carry, xs):
        a, logp = carry
        t, e, ls = xs
        v = net.apply(params, ctx, a, jnp.full(a.shape[:1], t), method=SACFlowNet.step_velocity)
        a = a + dt * v + jnp.exp(ls) * e
        # log N(a_{k+1}; a_k + dt v, sigma^2) written through eps: exact, no division by sigma.
        return (a, logp + standard_normal_logpdf(e) - jnp.sum(ls, axis=-1)), a

    a0 = eps[:, 0]
    ts = jnp.arange(steps, dtype=obs.dtype) * dt
    xs = (ts, jnp.swapaxes(eps[:, 1:], 0, 1), log_std)
    carry = (a0, standard_normal_logpdf(a0))
    (_, logp), path = jax.lax.scan(step, carry, xs, unroll=steps if unroll is None else unroll)
    return jnp.concatenate([a0[None], path]), logp


def check_sacflow_args(flow_steps: int, velocity: str, noise: Any, d_model: int, num_heads: int):
    """Raise ValueError on arguments `make_sacflow_actor` cannot build; returns the fixed stds."""
    if flow_steps < 1:
        raise ValueError(f"flow_steps must be >= 1, got {flow_steps}")
    if velocity not in VELOCITIES:
        raise ValueError(f"velocity must be one of {VELOCITIES}, got {velocity!r}")
    if velocity == "transformer" and d_model % num_heads:
        raise ValueError(f"d_model={d_model} must be divisible by num_heads={num_heads}")
    if isinstance(noise, str):
        if noise != "learned":
            raise ValueError(f"noise must be 'learned', a std or {flow_steps} stds, got {noise!r}")
        return None
    stds = (
        (float(noise),) * flow_steps if isinstance(noise, int | float) else tuple(map(float, noise))
    )
    if len(stds) != flow_steps or not all(s > 0 for s in stds):
        raise ValueError(f"noise must be 'learned', a std or {flow_steps} stds > 0, got {noise!r}")
    return stds


def make_sacflow_actor(
    action_dim: int,
    *,
    flow_steps: int = 4,
    velocity: str = "transformer",
    d_model: int = 64,
    num_layers: int = 1,
    num_heads: int = 4,
    obs_hidden: Sequence[int] = (256,),
    noise: str | float | Sequence[float] = "learned",
    min_log_std: float = -5.0,
    max_log_std: float = 2.0,
    dtype: Any = jnp.float32,
    unroll: int | None = None,
) -> Actor:
    """SAC-Flow actor: tanh of a noise-augmented K-step Flow-T / Flow-G rollout, exact path log pi.

    `noise`: "learned" (the authors' from-scratch setting: sigma(s) from an MLP of the state,
    log sigma in [min_log_std, max_log_std]), or a fixed std, or K fixed stds (one per step).
    `unroll`: steps per iteration of the rollout's scan; None unrolls all K (as the flow actor
    does for small K: XLA fuses across the steps).
    """
    stds = check_sacflow_args(flow_steps, velocity, noise, d_model, num_heads)
    net = SACFlowNet(
        action_dim=action_dim, flow_steps=flow_steps, velocity_kind=velocity, d_model=d_model,
        num_layers=num_layers, num_heads=num_heads, obs_hidden=tuple(obs_hidden), noise=stds,
        min_log_std=min_log_std, max_log_std=max_log_std, dtype=dtype,
    )  # fmt: skip

    def init(key: jax.Array, obs: jax.Array) -> Params:
        return net.init(key, obs)

    def sample(params: Params, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        keys = row_keys(key, obs.shape[0])  # each row's a_0 and step noise from its own key
        shape = (flow_steps + 1, action_dim)
        eps = jax.vmap(lambda k: jax.random.normal(k, shape, obs.dtype))(keys)
        path, logp_u = sacflow_rollout(net, params, obs, eps, unroll)
        return tanh_squash(path[-1], logp_u)

    def mode(params: Params, obs: jax.Array) -> jax.Array:
        """The noiseless rollout from a_0 = 0 (all eps zero), squashed."""
        eps = jnp.zeros((obs.shape[0], flow_steps + 1, action_dim), obs.dtype)
        return jnp.tanh(sacflow_rollout(net, params, obs, eps, unroll)[0][-1])

    # init is jitted: eager Flax init dispatches op by op and is slow on CPU.
    return Actor(
        init=jax.jit(init), sample=sample, mode=mode, sample_exact=sample, exact_log_prob=True
    )
