"""The compiled training loop: train_chunk = one lax.scan of act -> step -> insert -> G updates.

Everything here is pure: `build(cfg, env)` returns the jitted functions, closed over the static
config and the network definitions, never over mutable globals. The actor and critic kinds are
values passed in (flow | gaussian, quantile | mean), not copies of the loop.

Data parallel over a device mesh (`parallel.py`): `train_chunk` is a `shard_map` whose body sees
this device's envs and buffer block. Every random draw is keyed by a global index (env id, batch
row), never by where it runs, so a run on D devices takes the same steps as on one: each device
samples its block of the global batch, the losses are its rows' share of the global mean, and
the gradients of those shares are summed over the devices (one all-reduce per gradient). Every
device then applies the same update, so the parameters stay replicated. (shard_map's check_vma
typing is off: MJX's solver is not written for it; tests check the replication instead.)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, PartitionSpec

from envs.base import SEED_AXIS, env_keys
from fpdrl_mjx import buffer as replay
from fpdrl_mjx import losses, normalizer, parallel
from fpdrl_mjx.config import Config
from fpdrl_mjx.networks import Actor, Critic, make_critic, make_flow_actor, make_gaussian_actor
from fpdrl_mjx.parallel import AXIS
from fpdrl_mjx.types import LearnerState, NormState, TrainState, Transition

Metrics = dict[str, jax.Array]

# Per-update metrics, averaged over the updates of a chunk.
UPDATE_KEYS = (
    "critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean", "quantile_spread",
    "critic_grad_norm", "actor_grad_norm", "finite",
)  # fmt: skip


DIAGNOSTIC_ROWS = 256  # states per device for the once-a-chunk `entropy_true`


def make_actor(cfg: Config, action_size: int) -> Actor:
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
            obs_hidden=cfg.actor_hidden[:1],
            dtype=jnp.dtype(cfg.matmul_dtype),
        )
    return make_gaussian_actor(
        action_size, hidden=cfg.actor_hidden, dtype=jnp.dtype(cfg.matmul_dtype)
    )


def make_critic_for(cfg: Config) -> Critic:
    n_out = cfg.num_quantiles if cfg.critic == "quantile" else 1
    return make_critic(n_out, hidden=cfg.critic_hidden, dtype=jnp.dtype(cfg.matmul_dtype))


def make_optimizer(lr: float, max_grad_norm: float | None) -> optax.GradientTransformation:
    adam = optax.adam(lr)
    return (
        adam
        if max_grad_norm is None
        else optax.chain(optax.clip_by_global_norm(max_grad_norm), adam)
    )


@dataclass(frozen=True)
class Programs:
    """The compiled pieces of one run. `trace_counts` counts how often each was traced.

    With cfg.num_seeds > 1, `init` takes keys [S, 2] and `train_chunk` maps states with a
    leading seed axis (metrics [S]); the policy functions stay per seed. `state_sharding` is
    the TrainState's layout on `mesh` (what init returns and a restore must reproduce)."""

    init: Callable[[jax.Array], TrainState]
    train_chunk: Callable[[TrainState], tuple[TrainState, Metrics]]
    policy_mode: Callable[[Any, NormState, jax.Array], jax.Array]  # deterministic action
    policy_sample: Callable[[Any, NormState, jax.Array, jax.Array], jax.Array]
    actor: Actor
    critic: Critic
    trace_counts: dict[str, int]
    mesh: Mesh
    state_sharding: Any


def build(cfg: Config, env: Any, mesh: Mesh | None = None) -> Programs:
    """Build (not yet compile) the init and train_chunk programs for `cfg` on `env`.

    `mesh` defaults to cfg.num_devices devices (all visible if unset)."""
    if mesh is None:
        mesh = parallel.make_mesh(parallel.resolve_num_devices(cfg.num_devices))
    num_shards = mesh.size
    obs_size, act_size = env.obs_size, env.action_size
    actor = make_actor(cfg, act_size)
    critic = make_critic_for(cfg)
    actor_tx = make_optimizer(cfg.actor_lr, cfg.max_grad_norm)
    critic_tx = make_optimizer(cfg.critic_lr, cfg.max_grad_norm)
    alpha_tx = optax.adam(cfg.alpha_lr)
    distributional = cfg.critic == "quantile"
    target_entropy = cfg.target_entropy_for(act_size)
    start_iters = cfg.learning_starts_iters()
    trace_counts = {"init": 0, "train_chunk": 0}

    def norm(ns: NormState, obs: jax.Array) -> jax.Array:
        return normalizer.normalize(ns, obs, cfg.normalize_obs)

    def total(x: Any) -> Any:
        """Sum over the devices (inside the shard_map body)."""
        return jax.lax.psum(x, AXIS)

    def my_rows(x: jax.Array) -> jax.Array:
        """This device's block of a global-batch array [batch_size, ...]."""
        rows = cfg.batch_size // num_shards
        return jax.lax.dynamic_slice_in_dim(x, jax.lax.axis_index(AXIS) * rows, rows)

    def batch_keys(key: jax.Array) -> jax.Array:
        """Per-row keys of this device's rows, cut from the global batch's."""
        return my_rows(jax.random.split(key, cfg.batch_size))

    # ---------------------------------------------------------------- init
    def init(key: jax.Array) -> TrainState:
        trace_counts["init"] += 1
        k_actor, k_critic, k_env, k_loop = jax.random.split(key, 4)
        obs0 = jnp.zeros((1, obs_size), jnp.float32)
        act0 = jnp.zeros((1, act_size), jnp.float32)
        actor_params = actor.init(k_actor, obs0)
        critic_params = critic.init(k_critic, obs0, act0)
        log_alpha = jnp.asarray(math.log(cfg.init_alpha), jnp.float32)
        learner = LearnerState(
            actor=actor_params,
            critic=critic_params,
            target_critic=jax.tree.map(jnp.copy, critic_params),
            actor_opt=actor_tx.init(actor_params),
            critic_opt=critic_tx.init(critic_params),
            alpha_opt=alpha_tx.init(log_alpha),
            log_alpha=log_alpha,
            num_updates=jnp.zeros((), jnp.int32),
        )
        return TrainState(
            learner=learner,
            obs_norm=normalizer.init(obs_size),
            buffer=replay.init(cfg.num_envs, cfg.buffer_per_env(), obs_size, act_size),
            env=env.reset(k_env, cfg.num_envs),
            key=k_loop,
            env_steps=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
        )

    # ---------------------------------------------------------------- one gradient update
    def update(
        ls: LearnerState, batch: Transition, ns: NormState, key: jax.Array
    ) -> tuple[LearnerState, Metrics]:
        k_next, k_pi = jax.random.split(key)
        obs, next_obs = norm(ns, batch.obs), norm(ns, batch.next_obs)
        valid = batch.valid
        count = total(jnp.sum(valid))  # valid rows of the global batch
        alpha = jnp.exp(ls.log_alpha)

        # Critic: quantile Huber (or MSE) towards the entropy-augmented target. (The named
        # scopes only label the ops, for bench/profile_loop.py's account of where time goes.)
        with jax.named_scope("critic_target"):
            next_action, next_logp = actor.sample(ls.actor, next_obs, batch_keys(k_next))
            next_values = losses.combine_target_critics(
                critic.apply(ls.target_critic, next_obs, next_action), distributional
            )
            y = losses.soft_target(
                batch.reward * cfg.reward_scale, batch.terminated, next_values, next_logp, alpha,
                cfg.gamma,
            )  # fmt: skip

        def critic_objective(params: Any) -> tuple[jax.Array, jax.Array]:
            pred = critic.apply(params, obs, batch.action)  # [2, B, N]
            return losses.critic_loss(pred, y, distributional, cfg.kappa, valid, count), pred

        # This device's share of the loss; summed over the devices, the gradient is the batch's.
        with jax.named_scope("critic_update"):
            (c_loss, pred), c_grad = jax.value_and_grad(critic_objective, has_aux=True)(ls.critic)
            c_grad = total(c_grad)
            c_updates, critic_opt = critic_tx.update(c_grad, ls.critic_opt, ls.critic)
            critic_params = optax.apply_updates(ls.critic, c_updates)

        # Actor and temperature, every policy_delay critic updates.
        def policy_step(_: None) -> tuple[Any, Any, jax.Array, Any, Metrics]:
            def actor_objective(params: Any) -> tuple[jax.Array, jax.Array]:
                action, logp = actor.sample(params, obs, batch_keys(k_pi))
                q = critic.apply(critic_params, obs, action)
                return losses.actor_loss(q, logp, alpha, valid, count), logp

            with jax.named_scope("actor_update"):
                actor_grad = jax.value_and_grad(actor_objective, has_aux=True)
                (a_loss, logp), a_grad = actor_grad(ls.actor)
                a_grad = total(a_grad)
                a_updates, actor_opt = actor_tx.update(a_grad, ls.actor_opt, ls.actor)
                actor_params = optax.apply_updates(ls.actor, a_updates)
            with jax.named_scope("alpha_update"):
                al_loss, al_grad = jax.value_and_grad(losses.alpha_loss)(
                    ls.log_alpha, logp, target_entropy, valid, count
                )
                al_grad = total(al_grad)
                al_updates, alpha_opt = alpha_tx.update(al_grad, ls.alpha_opt, ls.log_alpha)
                log_alpha = optax.apply_updates(ls.log_alpha, al_updates)
            m = {
                "actor_loss": total(a_loss),
                "alpha_loss": total(al_loss),
                "entropy": -total(losses.masked_mean(logp, valid, count)),
                "actor_grad_norm": optax.tree.norm(a_grad),
            }
            return actor_params, actor_opt, log_alpha, alpha_opt, m

        def no_policy_step(_: None) -> tuple[Any, Any, jax.Array, Any, Metrics]:
            zero = jnp.zeros((), jnp.float32)
            m = {"actor_loss": zero, "alpha_loss": zero, "entropy": zero, "actor_grad_norm": zero}
            return ls.actor, ls.actor_opt, ls.log_alpha, ls.alpha_opt, m

        if cfg.policy_delay == 1:
            actor_params, actor_opt, log_alpha, alpha_opt, pm = policy_step(None)
        else:
            actor_params, actor_opt, log_alpha, alpha_opt, pm = jax.lax.cond(
                ls.num_updates % cfg.policy_delay == 0, policy_step, no_policy_step, None
            )

        with jax.named_scope("target_ema"):
            target = optax.incremental_update(critic_params, ls.target_critic, cfg.tau)
        new = LearnerState(
            actor=actor_params,
            critic=critic_params,
            target_critic=target,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            alpha_opt=alpha_opt,
            log_alpha=log_alpha,
            num_updates=ls.num_updates + 1,
        )
        mean_q = jnp.mean(pred, axis=-1)  # [2, B]
        spread = pred[..., -1] - pred[..., 0] if distributional else jnp.zeros_like(mean_q)
        c_gnorm = optax.tree.norm(c_grad)
        m = {
            "critic_loss": total(c_loss),
            "alpha": alpha,
            "q_mean": total(losses.masked_mean(jnp.mean(mean_q, axis=0), valid, count)),
            "quantile_spread": total(losses.masked_mean(jnp.mean(spread, axis=0), valid, count)),
            "critic_grad_norm": c_gnorm,
            **pm,
        }
        finite = jnp.all(jnp.stack([jnp.isfinite(v) for v in m.values()]))
        m["finite"] = finite.astype(jnp.float32)
        return new, m

    def updates(
        ls: LearnerState, buf: replay.Buffer, ns: NormState, key: jax.Array
    ) -> tuple[LearnerState, Metrics]:
        def one(ls: LearnerState, k: jax.Array) -> tuple[LearnerState, Metrics]:
            k_batch, k_upd = jax.random.split(k)
            with jax.named_scope("replay_sample"):
                batch = replay.sample(
                    buf, k_batch, cfg.batch_size, num_shards=num_shards,
                    shard=jax.lax.axis_index(AXIS),
                )  # fmt: skip
            return update(ls, batch, ns, k_upd)

        ls, ms = jax.lax.scan(one, ls, jax.random.split(key, cfg.updates_per_step))
        return ls, jax.tree.map(jnp.mean, ms)

    def no_updates(
        ls: LearnerState, buf: replay.Buffer, ns: NormState, key: jax.Array
    ) -> tuple[LearnerState, Metrics]:
        m = {k: jnp.zeros((), jnp.float32) for k in UPDATE_KEYS}
        m["finite"] = jnp.ones((), jnp.float32)
        return ls, m

    # ---------------------------------------------------------------- acting
    def policy_sample(actor_params: Any, ns: NormState, obs: jax.Array, key: jax.Array):
        return actor.sample(actor_params, norm(ns, obs), key)[0]

    def policy_mode(actor_params: Any, ns: NormState, obs: jax.Array) -> jax.Array:
        return actor.mode(actor_params, norm(ns, obs))

    # ---------------------------------------------------------------- one vectorised env step
    def iteration(state: TrainState, _: None) -> tuple[TrainState, Metrics]:
        key, k_act, k_upd = jax.random.split(state.key, 3)
        obs = state.env.obs  # this device's envs
        act_keys = env_keys(k_act, state.env.env_id)  # by global env id: layout-independent
        uniform = lambda k: jax.random.uniform(k, (act_size,), jnp.float32, -1.0, 1.0)
        with jax.named_scope("act"):
            action = jax.lax.cond(
                state.iteration < start_iters,
                lambda: jax.vmap(uniform)(act_keys),
                lambda: policy_sample(state.learner.actor, state.obs_norm, obs, act_keys),
            )
        with jax.named_scope("env_step"):
            env_state = env.step(state.env, action)
        tr = Transition(
            obs=obs,
            action=action,
            reward=env_state.reward,
            next_obs=env_state.next_obs,
            terminated=env_state.terminated.astype(jnp.float32),
            valid=(~env_state.nan).astype(jnp.float32),
        )
        with jax.named_scope("replay_insert"):
            buf = replay.insert(state.buffer, tr)
            ns = (
                normalizer.update(state.obs_norm, obs, axis_name=AXIS)
                if cfg.normalize_obs
                else state.obs_norm
            )
        # Past learning_starts, and the buffer holds that many steps again: a run resumed from a
        # checkpoint without its buffer (--no-checkpoint-buffer) refills it before learning on.
        learn = (state.iteration + 1 >= start_iters) & (buf.size >= min(start_iters, buf.capacity))
        learner, um = jax.lax.cond(learn, updates, no_updates, state.learner, buf, ns, k_upd)

        done = (env_state.terminated | env_state.truncated).astype(jnp.float32)
        env_sums = total(
            {
                "episodes": jnp.sum(done),
                "return_sum": jnp.sum(done * env_state.done_return),
                "length_sum": jnp.sum(done * env_state.done_length.astype(jnp.float32)),
                "terminations": jnp.sum(env_state.terminated.astype(jnp.float32)),
                "nan_resets": jnp.sum(env_state.nan.astype(jnp.float32)),
                "reward_mean": jnp.sum(env_state.reward) / cfg.num_envs,
            }
        )
        m = {**um, "learned": learn.astype(jnp.float32), **env_sums}
        new_state = TrainState(
            learner=learner,
            obs_norm=ns,
            buffer=buf,
            env=env_state,
            key=key,
            env_steps=state.env_steps + cfg.num_envs,
            iteration=state.iteration + 1,
        )
        return new_state, m

    def true_entropy(state: TrainState) -> jax.Array:
        """-E log pi at (up to) 256 of the envs' current states by the sampler's exact density.

        What `entropy` (the losses' estimate, e.g. the flow's trace) would be if it were exact;
        once per chunk, from a key folded off the state's, so the training stream is untouched.
        """
        obs = norm(state.obs_norm, state.env.obs[:DIAGNOSTIC_ROWS])
        key = jax.random.fold_in(state.key, 0xD1A6)
        _, logp = actor.sample_exact(state.learner.actor, obs, key)
        return total(jnp.sum(logp)) / -total(jnp.float32(obs.shape[0]))

    def train_chunk(state: TrainState) -> tuple[TrainState, Metrics]:
        trace_counts["train_chunk"] += 1
        state, ms = jax.lax.scan(iteration, state, None, length=cfg.iters_per_chunk())
        return state, {**summarize(ms), "entropy_true": true_entropy(state)}

    # Several seeds: the same programs vmapped over a leading seed axis of the whole state
    # (inside each device). Devices: train_chunk's body runs per device on its env block.
    seed_axis = cfg.num_seeds > 1
    over_seeds = (lambda f: jax.vmap(f, axis_name=SEED_AXIS)) if seed_axis else (lambda f: f)
    key_shape = jax.ShapeDtypeStruct((cfg.num_seeds, 2) if seed_axis else (2,), jnp.uint32)
    specs = parallel.state_specs(
        jax.eval_shape(over_seeds(_untraced(init, trace_counts, "init")), key_shape),
        cfg.num_envs,
        seed_axis,
    )
    state_sharding = parallel.shardings(mesh, specs)
    sharded_chunk = jax.shard_map(
        over_seeds(train_chunk),
        mesh=mesh,
        in_specs=(specs,),
        out_specs=(specs, PartitionSpec()),
        check_vma=False,
    )
    return Programs(
        init=jax.jit(over_seeds(init), out_shardings=state_sharding),
        train_chunk=jax.jit(sharded_chunk, donate_argnums=0),
        policy_mode=jax.jit(policy_mode),
        policy_sample=jax.jit(policy_sample),
        actor=actor,
        critic=critic,
        trace_counts=trace_counts,
        mesh=mesh,
        state_sharding=state_sharding,
    )


def _untraced(fn: Callable, counts: dict[str, int], name: str) -> Callable:
    """`fn` for an abstract evaluation that must not count as one of its traces."""

    def wrapped(*args: Any) -> Any:
        before = counts[name]
        try:
            return fn(*args)
        finally:
            counts[name] = before

    return wrapped


def summarize(ms: Metrics) -> Metrics:
    """Reduce per-iteration metrics [T] to one value each for the chunk."""
    learned = ms["learned"]
    n_learn = jnp.sum(learned)
    # NaN, not 0, for a chunk without updates (before learning_starts): nothing was measured.
    out = {
        k: jnp.where(n_learn > 0, jnp.sum(ms[k] * learned) / jnp.maximum(n_learn, 1.0), jnp.nan)
        for k in UPDATE_KEYS
    }
    # A chunk is finite only if every update in it was (no averaging away of a NaN).
    out["finite"] = jnp.all(jnp.where(learned > 0, ms["finite"] > 0, True)).astype(jnp.float32)
    episodes = jnp.sum(ms["episodes"])
    out["episodes"] = episodes
    out["train_return"] = jnp.where(episodes > 0, jnp.sum(ms["return_sum"]) / episodes, jnp.nan)
    out["train_length"] = jnp.where(episodes > 0, jnp.sum(ms["length_sum"]) / episodes, jnp.nan)
    out["terminations"] = jnp.sum(ms["terminations"])
    out["nan_resets"] = jnp.sum(ms["nan_resets"])
    out["reward_mean"] = jnp.mean(ms["reward_mean"])
    out["learning_iters"] = n_learn
    return out
