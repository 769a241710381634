"""The actor and the critic a config names (--actor, --critic and their sizes)."""

from __future__ import annotations

import jax.numpy as jnp

from fpdrl_mjx.config import Config
from fpdrl_mjx.networks import (
    Actor,
    Critic,
    make_critic,
    make_deterministic_actor,
    make_diffusion_actor,
    make_flow_actor,
    make_gaussian_actor,
    make_sacflow_actor,
)


def make_actor(cfg: Config, action_size: int) -> Actor:
    dtype = jnp.dtype(cfg.matmul_dtype)
    if cfg.actor == "flow":
        return make_flow_actor(
            action_size,
            flow_steps=cfg.flow_steps,
            d_model=cfg.d_model,
            num_layers=cfg.num_layers,
            num_heads=cfg.num_heads,
            trace=cfg.trace,
            hutchinson_probes=cfg.hutchinson_probes,
            auto_exact_max_dim=cfg.auto_exact_max_dim,
            obs_hidden=cfg.actor_hidden[: cfg.flow_encoder_layers],
            dtype=dtype,
        )
    if cfg.actor == "sacflow":
        return make_sacflow_actor(
            action_size,
            flow_steps=cfg.flow_steps,
            velocity=cfg.sacflow_velocity,
            d_model=cfg.d_model,
            num_layers=cfg.num_layers,
            num_heads=cfg.num_heads,
            obs_hidden=cfg.actor_hidden[: cfg.flow_encoder_layers],
            dtype=dtype,
        )
    if cfg.actor == "diffusion":
        return make_diffusion_actor(
            action_size, diffusion_steps=cfg.diffusion_steps, hidden=cfg.actor_hidden, dtype=dtype
        )
    if cfg.actor == "deterministic":
        return make_deterministic_actor(action_size, hidden=cfg.actor_hidden, dtype=dtype)
    return make_gaussian_actor(action_size, hidden=cfg.actor_hidden, dtype=dtype)


# Outputs of each critic: N quantiles, one Q, or a Gaussian's mean and (pre-softplus) std.
CRITIC_OUTPUTS = {"mean": lambda cfg: 1, "gaussian": lambda cfg: 2,
                  "quantile": lambda cfg: cfg.num_quantiles}  # fmt: skip


def make_critic_for(cfg: Config) -> Critic:
    n_out = CRITIC_OUTPUTS[cfg.critic](cfg)
    return make_critic(
        n_out,
        hidden=cfg.critic_hidden,
        layer_norm=cfg.critic_layer_norm,
        dtype=jnp.dtype(cfg.matmul_dtype),
    )
