"""Names of runs: the algorithm a config trains, and the settings that tell variants apart.

`report` and `plot` pool only runs that differ in nothing but their seed and how they were
run (RUN_CONTROL); any other difference is a variant, named by its settings.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from typing import Any

from fpdrl_mjx.config import Config

ALGORITHMS = {("flow", "quantile"): "FP-DRL", ("gaussian", "mean"): "SAC"}
# --algo baselines by name (fpdrl and sac are named by their networks: their ablations differ)
BASELINES = {"td3": "TD3", "dsac-t": "DSAC-T", "sac-flow": "SAC-Flow", "dacer": "DACER"}
# the paper's Table 1 columns first, then the others alphabetically
ORDER = ("FP-DRL", "DSAC-T", "SAC", "TD3", "SAC-Flow", "DACER")


def algorithm_name(actor: str, critic: str, algo: str = "fpdrl") -> str:
    """A baseline's name for --algo td3/dsac-t/sac-flow/dacer; else 'FP-DRL' for flow+quantile,
    'SAC' for gaussian+mean, 'ACTOR+CRITIC' for another pair."""
    if algo in BASELINES:
        return BASELINES[algo]
    return ALGORITHMS.get((actor, critic), f"{actor}+{critic}")


def variant_name(config: dict[str, Any]) -> str:
    """The algorithm name plus the ablated settings that differ from the defaults:
    'FP-DRL (N=16)', 'FP-DRL (K=7)', so that ablation runs are not pooled together."""
    name = algorithm_name(config["actor"], config["critic"], config.get("algo", "fpdrl"))
    extra = ablated_settings(config)
    return f"{name} ({', '.join(extra)})" if extra else name


def ablated_settings(config: dict[str, Any]) -> list[str]:
    """['N=16', 'K=7', ...]: the ablated settings of a saved config that differ from its
    command's defaults (`command_defaults`: on ant, its preset's K = 2 is not named), quantiles
    for a quantile critic and flow steps for a flow actor; used as labels."""
    out: list[str] = []
    if config.get("algo", "fpdrl") in BASELINES:  # their networks are their own
        return out
    n, k = config.get("num_quantiles"), config.get("flow_steps")
    defaults = command_defaults(config)
    if config.get("critic") == "quantile" and n not in (None, defaults["num_quantiles"]):
        out.append(f"N={n}")
    if config.get("actor") == "flow" and k not in (None, defaults["flow_steps"]):
        out.append(f"K={k}")
    return out


# Config fields that say how a run is run, not what it learns: runs that differ only in these
# (and in their seed) are seeds of one variant. N and K are labelled by `ablated_settings`.
RUN_CONTROL = frozenset({
    "seed", "num_seeds", "sweep", "run_dir", "preset", "total_steps", "log_every", "eval_every",
    "eval_episodes", "checkpoint_every", "keep_checkpoints", "checkpoint_buffer",
    "deterministic", "num_devices", "entropy_every", "entropy_samples", "num_quantiles",
    "flow_steps", "version",
})  # fmt: skip


def _setting(value: Any) -> str:
    return "x".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


def command_defaults(config: dict[str, Any]) -> dict[str, Any]:
    """The settings `python run.py --env ENV [--preset P] [--algo A]` trains with when no other
    flag is given: Config's defaults under the env's (or P's) preset and a baseline's own
    defaults (td3's policy delay 2, ...). A config without an env gets Config's defaults."""
    from fpdrl_mjx.config import ConfigError
    from fpdrl_mjx.presets import preset_for

    out = Config().to_dict()
    if config.get("env") is None:
        return out
    try:
        out.update(preset_for(config["env"], config.get("preset")))
    except ConfigError:  # a preset this version does not have
        pass
    if config.get("algo") in BASELINES:  # fpdrl and sac set nothing (JAX loads only here)
        from fpdrl_mjx.algos import defaults

        out.update(defaults(config["algo"]))
    return out


def distinguishing_settings(
    configs: Sequence[dict[str, Any]], groups: Sequence[Hashable]
) -> list[list[str]]:
    """Per config, ['policy_delay=2', ...]: the settings (not RUN_CONTROL) in which it and the
    other configs of its group (groups[i]: e.g. its env and algorithm) differ, each named where
    the config's value is not its command's default (`command_defaults`: on ant, its preset's
    LayerNorm critics are not named, plain ones are; every value is named where no config of
    the group has its default). Configs of a group whose lists are equal are seeds of one
    variant."""
    members: dict[Hashable, list[int]] = {}
    for i, g in enumerate(groups):
        members.setdefault(g, []).append(i)
    out: list[list[str]] = [[] for _ in configs]
    for idx in members.values():
        group = [configs[i] for i in idx]
        keys = sorted({k for c in group for k in c} - RUN_CONTROL)
        defaults: list[dict[str, Any]] | None = None  # only where the group has variants
        for k in keys:
            values = [_setting(c.get(k)) for c in group]
            if len(set(values)) == 1:
                continue
            if defaults is None:
                defaults = [command_defaults(c) for c in group]
            is_default = [v == _setting(d.get(k)) for v, d in zip(values, defaults, strict=True)]
            for i, v, at_default in zip(idx, values, is_default, strict=True):
                if not at_default or not any(is_default):
                    out[i].append(f"{k}={v}")
    return out


def named(base: str, settings: Sequence[str]) -> str:
    """'FP-DRL (policy_delay=2)', 'FP-DRL (N=16, policy_delay=2)': a name and its settings."""
    if not settings:
        return base
    if base.endswith(")"):
        return f"{base[:-1]}, {', '.join(settings)})"
    return f"{base} ({', '.join(settings)})"
