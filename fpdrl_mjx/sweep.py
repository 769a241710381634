"""--sweep: variants of one config that differ only in numbers of the update, trained at once.

`--sweep gamma=0.97,0.99 --sweep tau=0.005,0.05` makes the grid of every combination (here
4 variants, the first flag's values outermost); `--num-seeds S` trains each with seeds
seed..seed+S-1. Every variant x seed is a *member* with its own networks, optimiser,
temperature, replay buffer and envs, vmapped along one leading axis of the state, member
m = variant (m // S), seed (m % S): exactly its single run, to float rounding. The swept
values enter the one compiled program as traced leaves of `update.Hyper`, so the program does
not depend on them. Only settings that change no array's shape can be swept (SWEEPABLE).
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

# Config fields a sweep may vary, and how their values are read.
SWEEPABLE: dict[str, type] = {
    "actor_lr": float,
    "critic_lr": float,
    "alpha_lr": float,
    "gamma": float,
    "tau": float,
    "init_alpha": float,
    "target_entropy": float,
    "reward_scale": float,
    "kappa": float,
    "policy_delay": int,
    "exploration_noise": float,
    "target_noise": float,
    "target_noise_clip": float,
}

Variant = dict[str, float | int]


class SweepError(ValueError):
    """A --sweep flag that cannot be read; the message is one line."""


def parse(specs: tuple[str, ...]) -> list[tuple[str, tuple[float | int, ...]]]:
    """('gamma=0.97,0.99', ...) -> [('gamma', (0.97, 0.99)), ...], in the flags' order."""
    out: list[tuple[str, tuple[float | int, ...]]] = []
    for spec in specs:
        name, sep, values = spec.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not values.strip():
            raise SweepError(f"got {spec!r}, expected NAME=V1,V2,... (e.g. gamma=0.97,0.99)")
        if name not in SWEEPABLE:
            raise SweepError(
                f"cannot sweep {name!r}: only settings that change no array's shape can be "
                f"swept ({', '.join(SWEEPABLE)})"
            )
        if name in (n for n, _ in out):
            raise SweepError(f"{name} is swept twice")
        kind = SWEEPABLE[name]
        try:
            vals = tuple(kind(v) for v in values.split(","))
        except ValueError:
            raise SweepError(f"{name}: got {values!r}, expected {kind.__name__}s") from None
        if len(set(vals)) != len(vals):
            raise SweepError(f"{name}: got {values!r}, a value twice")
        out.append((name, vals))
    return out


def variants(cfg: Any) -> list[Variant]:
    """The grid of `cfg.sweep` ([{}] without one: the config itself is the only variant)."""
    axes = parse(cfg.sweep)
    names = [n for n, _ in axes]
    return [
        dict(zip(names, combo, strict=True)) for combo in itertools.product(*(v for _, v in axes))
    ]


def variant_config(cfg: Any, variant: Variant) -> Any:
    """The single-run config of one variant (what training it alone would mean)."""
    return dataclasses.replace(cfg, sweep=(), **variant)


def label(variant: Variant) -> str:
    """'gamma=0.97 tau=0.005' (the empty variant: '')."""
    return " ".join(
        f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in variant.items()
    )


def members(cfg: Any) -> list[tuple[int, Variant, int]]:
    """(variant index, variant, seed) of every member, in the state's member order."""
    return [(i, v, cfg.seed + s) for i, v in enumerate(variants(cfg)) for s in range(cfg.num_seeds)]


def record_member(record: dict[str, Any], seed: Any = None) -> tuple[str, Any]:
    """(variant label, seed) of a metrics record; `seed` where the record names none (a run of
    one member logs no "seed")."""
    return label(record.get("variant") or {}), record.get("seed", seed)


def member_name(run: str, variant: str, seed: Any) -> str:
    """'RUN[gamma=0.97 seed=1]' (no variant: 'RUN[seed=1]'): one member of a run's records."""
    return f"{run}[{variant + ' ' if variant else ''}seed={seed}]"
