"""Policy and critic networks: the actors (flow, tanh-Gaussian, deterministic, SAC-Flow,
diffusion) and the ensembled critics."""

from fpdrl_mjx.networks.base import Actor, Params, row_keys, tanh_squash
from fpdrl_mjx.networks.critic import Critic, CriticNet, make_critic
from fpdrl_mjx.networks.deterministic import make_deterministic_actor
from fpdrl_mjx.networks.diffusion import make_diffusion_actor
from fpdrl_mjx.networks.euler import flow_integrate, flow_sample_and_logprob, resolve_trace
from fpdrl_mjx.networks.flow import FlowVelocityNet, make_flow_actor
from fpdrl_mjx.networks.gaussian import GaussianPolicyNet, make_gaussian_actor
from fpdrl_mjx.networks.sacflow import make_sacflow_actor

__all__ = [
    "Actor",
    "Critic",
    "CriticNet",
    "FlowVelocityNet",
    "GaussianPolicyNet",
    "Params",
    "flow_integrate",
    "flow_sample_and_logprob",
    "make_critic",
    "make_deterministic_actor",
    "make_diffusion_actor",
    "make_flow_actor",
    "make_gaussian_actor",
    "make_sacflow_actor",
    "resolve_trace",
    "row_keys",
    "tanh_squash",
]
