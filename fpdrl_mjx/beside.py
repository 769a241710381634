"""Evaluation beside training (`--eval-beside`): an eval's envs stepped in the training's own
env step, not in a program of its own between chunks.

On a GPU an eval in its own program (`evaluate.py`) steps E envs for the episode length while
training waits, each step mostly launch latency: on ant ~1.6 s an eval, ~12% of a run with an
eval every 1M env steps. Beside training, the eval's E rows join the N training envs' in each
vectorised step (the states joined, stepped as one batch, split again), so an eval costs the
extra rows' physics and the policy's mode on them, and no wait.

The state holds S slots of E eval envs (`EvalSlots`). The host starts an eval in a free slot
between chunks (`start`: the slot's envs reset with the eval key's reset half, as the eval
program's are, and a frozen copy of the actor and normaliser); every vectorised step then acts
on each slot's rows with its frozen policy's mode and records each row's first episode
(`evaluate.first_episode`) until the slot has taken the episode length's steps. So an eval
beside training returns what the eval program does for that policy and key, up to the floats a
larger physics batch may round differently. The host reads a slot once every row has ended its
first episode or the slot has taken the episode length's steps (`finished`, `results`); a
checkpoint keeps the slots in flight (`eval_queue.py`); an eval that cannot finish beside (no
free slot, the run's last, a stop before it ends) runs in the eval program on the same frozen
policy.
"""

from __future__ import annotations

import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from fpdrl_mjx.evaluate import first_episode
from fpdrl_mjx.types import NormState, Params

MAX_SLOTS = 8  # an eval due with every slot busy runs in the eval program instead


@flax.struct.dataclass
class EvalSlots:
    """S slots of E eval envs: their env states (rows [S * E], slot-major), each slot's frozen
    policy (leaves [S, ...]) and progress, each row's first episode."""

    env: Any  # envs.EnvState of S * E rows
    actor: Params  # [S, ...] the actor each slot evaluates
    obs_norm: NormState  # [S, ...] its normaliser
    steps: jax.Array  # [S] i32 env steps the slot's eval has taken (episode_length: idle / done)
    finished: jax.Array  # [S * E] bool: the row's first episode has ended
    ret: jax.Array  # [S * E] f32 its return
    length: jax.Array  # [S * E] f32 its length


def num_slots(episode_length: int, iters_between_evals: int) -> int:
    """Slots enough for the evals due while one runs (an eval takes `episode_length` vectorised
    steps, one is due every `iters_between_evals`), at most MAX_SLOTS."""
    return max(1, min(MAX_SLOTS, math.ceil(episode_length / max(iters_between_evals, 1))))


def init(env: Any, slots: int, episodes: int, actor: Params, ns: NormState) -> EvalSlots:
    """Idle slots (nothing recorded until `start`)."""
    rows = slots * episodes
    zeros = jnp.zeros((rows,), jnp.float32)
    stack = lambda x: jnp.stack([x] * slots)
    return EvalSlots(
        env=env.reset(jax.random.PRNGKey(0), rows),
        actor=jax.tree.map(stack, actor),
        obs_norm=jax.tree.map(stack, ns),
        steps=jnp.full((slots,), env.episode_length, jnp.int32),
        finished=jnp.zeros((rows,), bool),
        ret=zeros,
        length=zeros,
    )


def start(
    ev: EvalSlots, env: Any, slot: jax.Array, key: jax.Array, actor: Params, ns: NormState
) -> EvalSlots:
    """Slot `slot` starts an eval of (actor, ns) with `key` (the run's eval key of that env
    step): its rows reset as the eval program resets its envs, its record cleared."""
    slots = ev.steps.shape[0]
    e = ev.ret.shape[0] // slots
    fresh = env.reset(jax.random.split(key)[0], e).replace(key=None)
    row0 = slot * e

    def put_rows(rows: jax.Array, new: jax.Array) -> jax.Array:
        return jax.lax.dynamic_update_slice_in_dim(rows, new.astype(rows.dtype), row0, 0)

    def put_slot(stacked: jax.Array, new: jax.Array) -> jax.Array:
        return jax.lax.dynamic_update_index_in_dim(stacked, new.astype(stacked.dtype), slot, 0)

    env_key = ev.env.key
    rows = jax.tree.map(put_rows, ev.env.replace(key=None), fresh)
    zeros = jnp.zeros((e,), jnp.float32)
    return ev.replace(
        env=rows.replace(key=env_key),
        actor=jax.tree.map(put_slot, ev.actor, actor),
        obs_norm=jax.tree.map(put_slot, ev.obs_norm, ns),
        steps=ev.steps.at[slot].set(0),
        finished=put_rows(ev.finished, jnp.zeros((e,), bool)),
        ret=put_rows(ev.ret, zeros),
        length=put_rows(ev.length, zeros),
    )


def step(
    env: Any, es: Any, action: jax.Array, ev: EvalSlots, policy_mode: Any
) -> tuple[Any, EvalSlots]:
    """One vectorised step of the training envs `es` (taking `action`) and of the eval rows
    (each slot's frozen policy's mode) as one physics batch; the joined state takes the training
    envs' key (the eval rows' only use of it is their redraw after their first episode, which
    is not recorded). Returns (the training envs' state, the slots after the step)."""
    n, slots = action.shape[0], ev.steps.shape[0]
    obs = ev.env.obs.reshape(slots, -1, ev.env.obs.shape[-1])
    eval_action = jax.vmap(policy_mode)(ev.actor, ev.obs_norm, obs).reshape(-1, action.shape[-1])
    joined = jax.tree.map(
        lambda a, b: jnp.concatenate([a, b]), es.replace(key=None), ev.env.replace(key=None)
    )
    stepped = env.step(joined.replace(key=es.key), jnp.concatenate([action, eval_action]))
    stepped = stepped.replace(key=None)
    head = jax.tree.map(lambda x: x[:n], stepped).replace(key=es.key)
    tail = jax.tree.map(lambda x: x[n:], stepped).replace(key=ev.env.key)
    active = ev.steps < env.episode_length  # [S]
    rows = jnp.repeat(active, ev.ret.shape[0] // slots)
    finished, ret, length = first_episode(tail, ev.finished, ev.ret, ev.length)
    return head, ev.replace(
        env=tail,
        steps=ev.steps + active.astype(jnp.int32),
        finished=jnp.where(rows, finished, ev.finished),
        ret=jnp.where(rows, ret, ev.ret),
        length=jnp.where(rows, length, ev.length),
    )


def _rows_of(ev: EvalSlots, slot: int, *xs: jax.Array) -> list[np.ndarray]:
    """Per-row arrays' rows of `slot` on the host ([E], or [M, E] after a leading member
    axis): the whole arrays fetched in one transfer (S x E values each) and sliced there, no
    device program."""
    slots = ev.steps.shape[-1]
    return [x.reshape(*x.shape[:-1], slots, -1)[..., slot, :] for x in jax.device_get(xs)]


def finished(ev: EvalSlots) -> np.ndarray:
    """[S]: whether every row of each slot has ended its first episode (its record is
    complete), every member's; one transfer of the S x E flags."""
    flags = np.asarray(jax.device_get(ev.finished))
    flags = flags.reshape(*flags.shape[:-1], ev.steps.shape[-1], -1).all(axis=-1)
    return flags.reshape(-1, flags.shape[-1]).all(axis=0)


def results(ev: EvalSlots, slot: int) -> tuple[np.ndarray, np.ndarray]:
    """The slot's episodes' (returns, lengths): [E] each, or [M, E] with several members."""
    returns, lengths = _rows_of(ev, slot, ev.ret, ev.length)
    return returns, lengths


def frozen_policy(ev: EvalSlots, slot: int) -> tuple[Params, NormState]:
    """The slot's (actor, normaliser), for the eval program (an eval that cannot end beside)."""
    axis = ev.steps.ndim - 1  # the slot axis: 0, or 1 after a leading member axis
    take = lambda x: jnp.take(x, slot, axis=axis)
    return jax.tree.map(take, ev.actor), jax.tree.map(take, ev.obs_norm)
