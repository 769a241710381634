"""The commands beside training: `--compile-only` and `--restore RUN_DIR --eval-only`."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from fpdrl_mjx import evaluate, sweep
from fpdrl_mjx.checkpoint import Checkpointer
from fpdrl_mjx.compiling import compile_eval, compile_start_eval
from fpdrl_mjx.config import Config, RunControl
from fpdrl_mjx.setup import auto_warp_note, chunk_lengths, eval_key, make_eval_fn, setup


def compile_only(cfg: Config, control: RunControl | None = None) -> dict[str, float]:
    """Compile this config's train_chunk (one program, or two where the run's last chunk is
    shorter), eval and init programs (into JAX's persistent compilation cache, which the
    caller has pointed somewhere) and return their compile times; no run dir, and no device
    memory for the state (the programs are lowered for its shapes and layout, which a fresh
    run and a resume also have: the same programs). Init, the physics' reset among it, is a
    fresh run's first program: without it here, a run after this would compile it cold."""
    s = setup(cfg, control)
    with auto_warp_note(s.auto_warp):
        state = s.programs.abstract_state
        t = time.perf_counter()
        for iters in chunk_lengths(s.cfg, start_iters=0):
            s.programs.train_chunk.lower(state, s.hyper, iters).compile()
        out = {"train_chunk_s": time.perf_counter() - t}
        if s.cfg.eval_episodes > 0:
            t = time.perf_counter()
            compile_eval(s, state.learner.actor, state.obs_norm)
            out["eval_s"] = time.perf_counter() - t
        if s.programs.start_eval is not None:
            t = time.perf_counter()
            compile_start_eval(s)
            out["start_eval_s"] = time.perf_counter() - t
        t = time.perf_counter()
        s.compile_init()
        out["init_s"] = time.perf_counter() - t
    return out


def evaluate_checkpoint(cfg: Config, control: RunControl) -> dict[str, Any]:
    """--eval-only: restore the policy of `control.restore` and run episodes on fresh envs.

    The restore target is built from the saved config, so a GPU checkpoint restores on a CPU.
    With the run's own episode count and seed it reproduces the eval logged at that step.
    A run of several members (seeds, sweep variants) reports each, and all their episodes
    together; `control.variant` keeps one variant's members only.
    """
    episodes = control.episodes or cfg.eval_episodes or 10
    s = setup(dataclasses.replace(cfg, eval_episodes=episodes), control)
    run_dir = Path(control.restore)
    with Checkpointer(run_dir, keep=cfg.keep_checkpoints, create=False) as ckpt:
        state = ckpt.restore(s.programs.abstract_state, control.checkpoint_step)
    steps = int(np.max(state.env_steps))
    key = eval_key(s.cfg, steps)
    returns, lengths = jax.device_get(make_eval_fn(s)(state.learner.actor, state.obs_norm, key))
    members = sweep.members(cfg)
    chosen = [m for m, (v, _, _) in enumerate(members) if control.variant in (None, v)]
    if len(members) > 1:  # [M, E]: the chosen members' rows
        returns, lengths = returns[chosen], lengths[chosen]
    out: dict[str, Any] = {"env": cfg.env, "checkpoint_step": steps}
    if control.variant is not None:
        out["variant"] = members[chosen[0]][1]
    out.update(evaluate.summarize_returns(returns.ravel(), lengths.ravel()))  # all episodes
    if len(members) > 1:
        out["seeds"] = [
            {"seed": members[m][2], **({"variant": members[m][1]} if cfg.sweep else {}),
             **evaluate.summarize_returns(r, n)}
            for m, r, n in zip(chosen, returns, lengths, strict=True)
        ]  # fmt: skip
    if control.video:
        from fpdrl_mjx.video import render_episode

        m = chosen[0]
        pick = (lambda x: x) if len(members) == 1 else (lambda x: jax.tree.map(lambda y: y[m], x))
        params, ns = pick(state.learner.actor), pick(state.obs_norm)
        frames = render_episode(
            s.env,
            lambda obs, key: s.programs.policy_mode(params, ns, obs),
            pick(key),
            out=Path(control.video),
        )
        out["video"] = control.video
        out["video_frames"] = frames
    return out
