"""Pure-JAX toy tasks with the VecEnv API: instant to compile, for tests and sanity checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.base import EnvState, all_finite, finish_step, reset_batch


class Multimodal:
    """One-step bandit with two equal reward optima at a = (+-centre, 0, ..., 0).

    Observation is the constant [1.0]; every step terminates. Under the max-entropy objective
    an expressive (flow) policy covers both modes; a unimodal Gaussian spreads between them
    and, trained long enough, collapses onto one (see fpdrl_mjx.demos.multimodal).
    """

    episode_length = 1  # every step terminates, so a time limit never applies
    obs_size = 1

    def __init__(self, action_dim: int = 1, centre: float = 0.6, width: float = 0.1) -> None:
        if action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {action_dim}")
        self.name = "multimodal"
        self.action_size = int(action_dim)
        self.centre = float(centre)
        self.width = float(width)

    def __repr__(self) -> str:
        return f"Multimodal(action_dim={self.action_size})"

    def reward(self, action: jax.Array) -> jax.Array:
        """[..., action_size] -> [...] sum of the two Gaussian bumps."""
        offset = jnp.zeros((self.action_size,), jnp.float32).at[0].set(self.centre)
        scale = 1.0 / (2.0 * self.width**2)
        d_pos = jnp.sum((action - offset) ** 2, axis=-1)
        d_neg = jnp.sum((action + offset) ** 2, axis=-1)
        return (jnp.exp(-d_pos * scale) + jnp.exp(-d_neg * scale)).astype(jnp.float32)

    def _reset_physics(self, keys: jax.Array) -> tuple[jax.Array, jax.Array]:
        n = keys.shape[0]
        return jnp.zeros((n,), jnp.float32), jnp.ones((n, 1), jnp.float32)

    def reset(self, key: jax.Array, num_envs: int) -> EnvState:
        return reset_batch(self._reset_physics, key, num_envs)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        action = jnp.asarray(action, jnp.float32)
        n = action.shape[0]
        reward = self.reward(action)
        obs = jnp.ones((n, 1), jnp.float32)
        return finish_step(
            state,
            physics=state.physics,
            obs=obs,
            reward=reward,
            terminated=jnp.ones((n,), jnp.bool_),
            finite=all_finite(reward),
            reset_fn=self._reset_physics,
            episode_length=self.episode_length,
        )


class PointMass:
    """2-D point mass driven by a force; reward pulls it to the origin.

    obs = [x, y, vx, vy]; semi-implicit Euler with light damping; terminates when the
    point leaves radius `radius`; initial position uniform in [-1, 1]^2, at rest.
    """

    obs_size = 4
    action_size = 2

    def __init__(
        self,
        episode_length: int = 1000,
        dt: float = 0.1,
        damping: float = 0.1,
        radius: float = 5.0,
    ) -> None:
        self.name = "point"
        self.episode_length = int(episode_length)
        self.dt = float(dt)
        self.damping = float(damping)
        self.radius = float(radius)

    def __repr__(self) -> str:
        return f"PointMass(episode_length={self.episode_length})"

    def _reset_physics(self, keys: jax.Array) -> tuple[jax.Array, jax.Array]:
        pos = jax.vmap(lambda k: jax.random.uniform(k, (2,), jnp.float32, -1.0, 1.0))(keys)
        physics = jnp.concatenate([pos, jnp.zeros_like(pos)], axis=1)
        return physics, physics

    def reset(self, key: jax.Array, num_envs: int) -> EnvState:
        return reset_batch(self._reset_physics, key, num_envs)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        action = jnp.asarray(action, jnp.float32)
        pos, vel = state.physics[:, :2], state.physics[:, 2:]
        vel = vel + self.dt * (action - self.damping * vel)
        pos = pos + self.dt * vel
        physics = jnp.concatenate([pos, vel], axis=1)
        dist = jnp.linalg.norm(pos, axis=-1)
        reward = -dist - 0.01 * jnp.sum(action**2, axis=-1)
        return finish_step(
            state,
            physics=physics,
            obs=physics,
            reward=reward,
            terminated=dist > self.radius,
            finite=all_finite(physics, reward),
            reset_fn=self._reset_physics,
            episode_length=self.episode_length,
        )


class CartPole:
    """Continuous cart-pole balancing (Barto, Sutton & Anderson 1983; gymnasium's CartPole
    equations), the pure-JAX counterpart of `inverted_pendulum` for trainer tests.

    obs = [x, theta, x_dot, theta_dot]; action in [-1, 1] scales a force of `force` N on the
    cart; reward 1 per step; terminates when |theta| > 0.2 rad (as Brax's inverted_pendulum)
    or |x| > 2.4 m; initial state uniform in [-0.05, 0.05]^4; explicit Euler at `dt` (Brax's
    inverted_pendulum steps at 0.04 s too). Its programs compile in a fraction of the MJX
    task's time, so the baselines' learning tests run on it.
    """

    obs_size = 4
    action_size = 1

    def __init__(self, episode_length: int = 1000, dt: float = 0.04, force: float = 30.0) -> None:
        self.name = "cartpole"
        self.episode_length = int(episode_length)
        self.dt = float(dt)
        self.force = float(force)

    def __repr__(self) -> str:
        return f"CartPole(episode_length={self.episode_length})"

    def _reset_physics(self, keys: jax.Array) -> tuple[jax.Array, jax.Array]:
        draw = lambda k: jax.random.uniform(k, (4,), jnp.float32, -0.05, 0.05)  # noqa: E731
        physics = jax.vmap(draw)(keys)
        return physics, physics

    def reset(self, key: jax.Array, num_envs: int) -> EnvState:
        return reset_batch(self._reset_physics, key, num_envs)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        gravity, m_cart, m_pole, half_length = 9.8, 1.0, 0.1, 0.5
        total = m_cart + m_pole
        x, theta, x_dot, theta_dot = jnp.moveaxis(state.physics, -1, 0)
        f = self.force * jnp.clip(jnp.asarray(action, jnp.float32)[:, 0], -1.0, 1.0)
        cos, sin = jnp.cos(theta), jnp.sin(theta)
        temp = (f + m_pole * half_length * theta_dot**2 * sin) / total
        theta_acc = (gravity * sin - cos * temp) / (
            half_length * (4.0 / 3.0 - m_pole * cos**2 / total)
        )
        x_acc = temp - m_pole * half_length * theta_acc * cos / total
        physics = jnp.stack(
            [x + self.dt * x_dot, theta + self.dt * theta_dot,
             x_dot + self.dt * x_acc, theta_dot + self.dt * theta_acc], axis=-1,
        )  # fmt: skip
        reward = jnp.ones(physics.shape[:1], jnp.float32)
        terminated = (jnp.abs(physics[:, 1]) > 0.2) | (jnp.abs(physics[:, 0]) > 2.4)
        return finish_step(
            state,
            physics=physics,
            obs=physics,
            reward=reward,
            terminated=terminated,
            finite=all_finite(physics),
            reset_fn=self._reset_physics,
            episode_length=self.episode_length,
        )
