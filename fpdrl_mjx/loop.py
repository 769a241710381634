"""The compiled training loop: train_chunk = one lax.scan of act -> step -> insert -> G updates.

`build(cfg, env)` returns the jitted programs, closed over the static config and the network
definitions, never over mutable globals. The actor and critic kinds are values passed in (flow |
gaussian, quantile | mean), not copies of the loop; the update itself is `update.py`'s, what a
chunk reports (episode sums, their reduction, the density diagnostics) `chunk_metrics.py`'s.

Data parallel over a device mesh (`parallel.py`): `train_chunk` is a `shard_map` whose body sees
this device's envs and buffer block. Every random draw is keyed by a global index (env id, batch
row), never by where it runs, so a run on D devices takes the same steps as on one: each device
samples its block of the global batch, the losses are its rows' share of the global mean, and
the gradients of those shares are summed over the devices (one all-reduce per gradient). Every
device then applies the same update, so the parameters stay replicated. (shard_map's check_vma
typing is off: MJX's solver is not written for it; tests check the replication instead.)

Several seeds and sweep variants (members): the same programs vmapped over a leading axis of
the state and of `Hyper` (`sweep.py`). With --eval-beside the state also holds eval envs, stepped
in each vectorised step beside the training envs (`beside.py`); `start_eval` starts one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, PartitionSpec

from envs.base import SEED_AXIS, env_keys
from fpdrl_mjx import algos, beside, normalizer, parallel, sweep
from fpdrl_mjx import buffer as replay
from fpdrl_mjx.chunk_metrics import density_diagnostics, env_sums, summarize
from fpdrl_mjx.config import Config
from fpdrl_mjx.nets import make_actor, make_critic_for
from fpdrl_mjx.networks import Actor, Critic
from fpdrl_mjx.parallel import AXIS
from fpdrl_mjx.types import NormState, TrainState, Transition
from fpdrl_mjx.update import (
    FLOAT_FIELDS,
    Hyper,
    Learner,
    init_learner,
    make_hyper,
    no_update_metrics,
    update,
)

Metrics = dict[str, jax.Array]


def hyper_for(cfg: Config, action_size: int) -> Hyper:
    """The run's Hyper; with several members (sweep variants x seeds) leaves [M], member m's
    those of its variant's single run."""

    def one(c: Config) -> Hyper:
        names = [k for k in FLOAT_FIELDS if k != "target_entropy"]
        values = {k: getattr(c, k) for k in (*names, "init_alpha", "policy_delay")}
        return make_hyper({**values, "target_entropy": c.target_entropy_for(action_size)})

    hs = [one(sweep.variant_config(cfg, v)) for _, v, _ in sweep.members(cfg)]
    return hs[0] if len(hs) == 1 else jax.tree.map(lambda *x: jnp.stack(x), *hs)


@dataclass(frozen=True)
class Programs:
    """The compiled pieces of one run.

    `init(key, hyper)` and `train_chunk(state, hyper, iters)`: `iters` (static: one program
    per length) is how many vectorised steps the chunk takes, cfg.iters_per_chunk() but for a
    shorter last chunk where the run ends inside one. With several members (cfg.num_members():
    sweep variants x seeds), `init` takes keys [M, 2], states and Hyper carry a leading member
    axis and metrics are [M]; the policy functions stay per member. `state_sharding` is the
    TrainState's layout on `mesh` (what init returns and a restore must reproduce),
    `abstract_state` its shapes with that layout (what train_chunk compiles for without a
    state, and a restore's target: a checkpoint written on N devices restores onto this run's
    M)."""

    init: Callable[[jax.Array, Hyper], TrainState]
    train_chunk: Callable[[TrainState, Hyper, int], tuple[TrainState, Metrics]]
    start_eval: Callable[[TrainState, jax.Array, jax.Array], TrainState] | None  # --eval-beside
    policy_mode: Callable[[Any, NormState, jax.Array], jax.Array]  # deterministic action
    policy_sample: Callable[[Any, NormState, jax.Array, jax.Array], jax.Array]
    actor: Actor
    critic: Critic
    mesh: Mesh
    state_sharding: Any
    abstract_state: Any


def build(cfg: Config, env: Any, mesh: Mesh | None = None) -> Programs:
    """Build (not yet compile) the init and train_chunk programs for `cfg` on `env`.

    `mesh` defaults to cfg.num_devices devices (all visible if unset)."""
    if mesh is None:
        mesh = parallel.make_mesh(parallel.resolve_num_devices(cfg.num_devices))
    num_shards = mesh.size
    obs_size, act_size = env.obs_size, env.action_size
    start_iters = cfg.learning_starts_iters()

    def total(x: Any) -> Any:
        """Sum over the devices (inside the shard_map body)."""
        return jax.lax.psum(x, AXIS)

    def batch_keys(key: jax.Array) -> jax.Array:
        """Per-row keys of this device's rows, cut from the global batch's."""
        rows = cfg.batch_size // num_shards
        keys = jax.random.split(key, cfg.batch_size)
        return jax.lax.dynamic_slice_in_dim(keys, jax.lax.axis_index(AXIS) * rows, rows)

    learner = Learner(
        algo=algos.make(
            cfg.algo,
            actor_rows=cfg.actor_batch_size or cfg.batch_size,
            entropy_every=cfg.entropy_every,
            entropy_samples=cfg.entropy_samples,
        ),
        actor=make_actor(cfg, act_size),
        critic=make_critic_for(cfg),
        distributional=cfg.critic == "quantile",
        max_grad_norm=cfg.max_grad_norm,
        # swept: a traced delay (a branch every update); else the static one
        policy_delay=None if "policy_delay" in dict(sweep.parse(cfg.sweep)) else cfg.policy_delay,
        all_reduce=total,
        batch_keys=batch_keys,
        actor_stride=cfg.batch_size // (cfg.actor_batch_size or cfg.batch_size),
        exact_policy_log_prob=cfg.actor_log_prob == "exact",
    )
    actor = learner.actor

    def norm(ns: NormState, obs: jax.Array) -> jax.Array:
        return normalizer.normalize(ns, obs, cfg.normalize_obs)

    def init(key: jax.Array, h: Hyper) -> TrainState:
        k_actor, k_critic, k_env, k_loop = jax.random.split(key, 4)
        ls = init_learner(learner, h, k_actor, k_critic, obs_size, act_size)
        ns = normalizer.init(obs_size)
        slots = cfg.eval_slots()
        return TrainState(
            learner=ls,
            obs_norm=ns,
            buffer=replay.init(cfg.num_envs, cfg.buffer_per_env(), obs_size, act_size),
            env=env.reset(k_env, cfg.num_envs),
            key=k_loop,
            env_steps=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
            evals=beside.init(env, slots, cfg.eval_episodes, ls.actor, ns) if slots else None,
        )

    def updates(ls: Any, buf: replay.Buffer, ns: NormState, h: Hyper, key: jax.Array):
        """G updates on fresh batches of the buffer; their metrics' mean."""

        def one(ls: Any, k: jax.Array) -> tuple[Any, Metrics]:
            k_batch, k_upd = jax.random.split(k)
            with jax.named_scope("replay_sample"):
                shard = jax.lax.axis_index(AXIS)
                batch = replay.sample(buf, k_batch, cfg.batch_size, num_shards=num_shards,
                                      shard=shard)  # fmt: skip
            obs, next_obs = norm(ns, batch.obs), norm(ns, batch.next_obs)
            return update(learner, h, ls, batch, obs, next_obs, k_upd)

        ls, ms = jax.lax.scan(one, ls, jax.random.split(key, cfg.updates_per_step))
        return ls, jax.tree.map(jnp.mean, ms)

    def policy_sample(actor_params: Any, ns: NormState, obs: jax.Array, key: jax.Array):
        return actor.sample(actor_params, norm(ns, obs), key)[0]

    def policy_mode(actor_params: Any, ns: NormState, obs: jax.Array) -> jax.Array:
        return actor.mode(actor_params, norm(ns, obs))

    def act(state: TrainState, h: Hyper, key: jax.Array) -> jax.Array:
        """Uniform random actions before learning_starts, the algorithm's behaviour policy's
        after (the policy's samples; TD3: its action plus noise)."""
        keys = env_keys(key, state.env.env_id)  # by global env id: layout-independent
        uniform = lambda k: jax.random.uniform(k, (act_size,), jnp.float32, -1.0, 1.0)
        obs = norm(state.obs_norm, state.env.obs)
        return jax.lax.cond(
            state.iteration < start_iters,
            lambda: jax.vmap(uniform)(keys),
            lambda: learner.algo.explore(learner, h, state.learner, obs, keys),
        )

    def iteration(state: TrainState, h: Hyper) -> tuple[TrainState, Metrics]:
        """One vectorised env step, its transitions stored, then G updates (once learning)."""
        key, k_act, k_upd = jax.random.split(state.key, 3)
        obs = state.env.obs  # this device's envs
        with jax.named_scope("act"):
            action = act(state, h, k_act)
        evals = state.evals
        with jax.named_scope("env_step"):
            if evals is None:
                env_state = env.step(state.env, action)
            else:  # the eval envs' rows stepped in the same batch
                env_state, evals = beside.step(env, state.env, action, evals, policy_mode)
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
            ns = state.obs_norm
            if cfg.normalize_obs:
                ns = normalizer.update(ns, obs, axis_name=AXIS)
        # Past learning_starts, and the buffer holds that many steps again: a run resumed from a
        # checkpoint without its buffer (--no-checkpoint-buffer) refills it before learning on.
        learn = (state.iteration + 1 >= start_iters) & (buf.size >= min(start_iters, buf.capacity))
        skip = lambda ls, buf, ns, h, key: (ls, no_update_metrics())
        learner_state, um = jax.lax.cond(learn, updates, skip, state.learner, buf, ns, h, k_upd)
        m = {**um, "learned": learn.astype(jnp.float32), **env_sums(env_state, cfg.num_envs, total)}
        new_state = TrainState(
            learner=learner_state,
            obs_norm=ns,
            buffer=buf,
            env=env_state,
            key=key,
            env_steps=state.env_steps + cfg.num_envs,
            iteration=state.iteration + 1,
            evals=evals,
        )
        return new_state, m

    def chunk_body(state: TrainState, h: Hyper, iters: int) -> tuple[TrainState, Metrics]:
        state, ms = jax.lax.scan(lambda st, _: iteration(st, h), state, None, length=iters)
        return state, {**summarize(ms), **density_diagnostics(actor, state, norm, total)}

    # Devices: train_chunk's body runs per device on its env block. Members (sweep variants x
    # seeds): vmapped inside it.
    members = cfg.num_members()
    batched = members > 1
    replicated = parallel.replicated(mesh)
    # init's arguments as a run passes them (`Setup.init_args`: replicated on the mesh)
    as_given = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=replicated,
                                              weak_type=x.weak_type)  # fmt: skip
    key_shape = jax.ShapeDtypeStruct((members, 2) if batched else (2,), jnp.uint32)
    init_args = (as_given(key_shape), jax.tree.map(as_given, hyper_for(cfg, act_size)))
    over_seeds = (lambda f: jax.vmap(f, axis_name=SEED_AXIS)) if batched else (lambda f: f)
    init_fn = over_seeds(init)
    # The state's shapes by tracing init under a jit, on those arguments: the jit below (the
    # same function, its output layout added) and its lowering reuse that trace, so a run
    # traces init once, not here and again for its program.
    shapes = jax.eval_shape(jax.jit(init_fn), *init_args)
    specs = parallel.state_specs(shapes, cfg.num_envs, batched)
    state_sharding = parallel.shardings(mesh, specs)
    abstract_state = jax.tree.map(
        lambda x, sh: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sh), shapes, state_sharding
    )

    def train_chunk(state: TrainState, h: Hyper, iters: int) -> tuple[TrainState, Metrics]:
        return jax.shard_map(
            over_seeds(lambda st, hh: chunk_body(st, hh, iters)),
            mesh=mesh,
            in_specs=(specs, PartitionSpec()),
            out_specs=(specs, PartitionSpec()),
            check_vma=False,
        )(state, h)

    def start_eval(state: TrainState, slot: jax.Array, key: jax.Array) -> TrainState:
        """--eval-beside: slot `slot` starts an eval of the state's policy with `key`."""
        one = lambda st, k: st.replace(
            evals=beside.start(st.evals, env, slot, k, st.learner.actor, st.obs_norm)
        )
        return (jax.vmap(one) if batched else one)(state, key)

    # The state's layout is declared on both sides of a chunk, so every chunk gets the layout
    # the program was compiled for (also for leaves XLA could lay out either way, e.g. the
    # zero-size ones of some physics states).
    return Programs(
        init=jax.jit(init_fn, out_shardings=state_sharding),
        train_chunk=jax.jit(
            train_chunk,
            static_argnums=2,
            donate_argnums=0,
            in_shardings=(state_sharding, replicated),
            out_shardings=(state_sharding, replicated),
        ),
        start_eval=None
        if shapes.evals is None
        else jax.jit(
            start_eval,
            donate_argnums=0,
            in_shardings=(state_sharding, replicated, replicated),
            out_shardings=state_sharding,
        ),
        policy_mode=jax.jit(policy_mode),
        policy_sample=jax.jit(policy_sample),
        actor=actor,
        critic=learner.critic,
        mesh=mesh,
        state_sharding=state_sharding,
        abstract_state=abstract_state,
    )
