"""A chunk's metrics as records: one per member (seed, sweep variant) with its rates; the
progress line's numbers; the checks and notes they raise (divergence, an entropy gap)."""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

from fpdrl_mjx import sweep
from fpdrl_mjx.config import Config
from fpdrl_mjx.metrics import eval_wall_time
from fpdrl_mjx.update import UPDATE_KEYS

# Metrics that measure time, not learning: they differ between otherwise identical runs.
TIMING_KEYS = (
    "wall_time_s", "env_steps_per_s", "updates_per_s", "eval_time_s", "eval_wall_time_s",
    "compile_s", "setup_s", "start_s", "peak_memory_gb",
)  # fmt: skip

PROGRESS_KEYS = ("env_steps_per_s", "updates_per_s", "eval_return", "train_return", "alpha")
ENTROPY_GAP_NATS = 5.0  # the gap between `entropy` and `entropy_true` that gets a note


class Diverged(RuntimeError):
    """Training produced a non-finite loss or gradient (exit status 3)."""


def member_keys(cfg: Config) -> list[dict[str, Any]]:
    """What tells each member's records apart: its 'seed' (with several seeds or a sweep) and
    its 'variant' (with a sweep: the swept values), none for a plain run."""
    if cfg.num_members() == 1 and not cfg.sweep:
        return [{}]
    return [
        {"seed": seed, **({"variant": variant} if cfg.sweep else {})}
        for _, variant, seed in sweep.members(cfg)
    ]


def chunk_records(
    cfg: Config, ms: list[dict[str, float]], env_steps: int, iters: int, dt: float, wall: float
) -> list[dict[str, Any]]:
    """One metrics record per member for a chunk of `iters` vectorised steps that took `dt` s."""
    mem = peak_memory_gb()
    return [
        {
            "env_steps": env_steps,
            **keys,
            "wall_time_s": wall,
            "env_steps_per_s": iters * cfg.num_envs * cfg.num_members() / dt,
            "updates_per_s": m["learning_iters"] * cfg.updates_per_step / dt,
            **({} if mem is None else {"peak_memory_gb": mem}),  # device 0, so far
            **{k: v for k, v in m.items() if k != "learning_iters"},
        }
        for keys, m in zip(member_keys(cfg), ms, strict=True)
    ]


def progress_info(cfg: Config, shown: dict[str, Any], records: list[dict]) -> dict[str, Any]:
    """The progress line's numbers: the members' mean; with a sweep, also its size and the best
    and worst variant by latest eval (each variant's mean over its seeds)."""
    info = {k: shown.get(k) for k in PROGRESS_KEYS}
    if cfg.sweep:
        by_variant: dict[str, list[float]] = {}
        for r in records:
            if r.get("eval_return") is not None:
                by_variant.setdefault(sweep.label(r["variant"]), []).append(r["eval_return"])
        means = {k: float(np.mean(v)) for k, v in by_variant.items()}
        info["variants"] = len(sweep.variants(cfg))
        if means:
            best, worst = max(means, key=means.get), min(means, key=means.get)
            info.update(eval_best=(best, means[best]), eval_worst=(worst, means[worst]))
    return info


def check_finite(cfg: Config, ms: list[dict[str, float]], env_steps: int) -> None:
    for keys, m in zip(member_keys(cfg), ms, strict=True):
        if m["finite"] < 1.0:
            bad = [k for k in UPDATE_KEYS if not np.isfinite(m.get(k, 0.0))]
            who = [f"seed {keys['seed']}"] if "seed" in keys else []
            who += [f"variant {sweep.label(keys['variant'])}"] if "variant" in keys else []
            raise Diverged(
                f"training diverged: non-finite {', '.join(bad) or 'gradient'} in the chunk "
                f"ending at env step {env_steps}"
                + (f" ({', '.join(who)})" if who else "")
                + "; the last checkpoint is kept"
            )


def entropy_gap_note(record: dict[str, Any]) -> str | None:
    """A one-line note when an entropy estimate the update uses and the sampler's true entropy
    (both in a chunk's record) differ by more than ENTROPY_GAP_NATS, else None: first the losses'
    (`entropy`: the temperature follows it, so such a gap means it no longer holds the policy's
    real entropy), then the critic target's (`entropy_estimate`, logged where it is `--trace`'s
    estimate: its soft values carry alpha times the gap). docs/logprob.md."""
    h_true = record.get("entropy_true")
    for key, what, remedy in (
        ("entropy", "the entropy the losses use",
         "the temperature follows the former, --actor-log-prob exact (or --trace logdet) makes "
         "them one"),
        ("entropy_estimate", "the critic target's entropy estimate (--trace)",
         "the target's soft values carry alpha times the gap, --trace logdet makes them one"),
    ):  # fmt: skip
        h = record.get(key)
        if h is None or h_true is None or not (np.isfinite(h) and np.isfinite(h_true)):
            continue
        if abs(h - h_true) > ENTROPY_GAP_NATS:
            side = "above" if h > h_true else "below"
            return (
                f"note: {what} ({h:.1f} nats) is {abs(h - h_true):.1f} nats {side} the "
                f"policy's true entropy ({h_true:.1f}); {remedy} (docs/logprob.md)"
            )
    return None


def eval_summary(records: list[dict[str, Any]]) -> str | None:
    """The run's last console line on learning: its best eval return (the members' mean at each
    eval), at which env step and by when its result was in, and its last; None without evals.
    It covers the records given: a resumed run's, those since the resume."""
    by_step: dict[int, list[dict[str, Any]]] = {}
    for r in records:
        if r.get("eval_return") is not None:
            by_step.setdefault(r["env_steps"], []).append(r)
    if not by_step:
        return None
    evals = [
        (float(np.mean([r["eval_return"] for r in rs])), step, max(map(eval_wall_time, rs)))
        for step, rs in sorted(by_step.items())
    ]
    (best, best_step, best_wall), (last, last_step, _) = max(evals, key=lambda e: e[0]), evals[-1]
    members = len(by_step[last_step])
    return (
        f"best eval {best:,.1f} at env step {best_step:,} (in by {best_wall / 60:.1f} min); "
        f"last {last:,.1f} at env step {last_step:,}"
        + (f" (each the mean of {members} members)" if members > 1 else "")
    )


def peak_memory_gb() -> float | None:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**30
