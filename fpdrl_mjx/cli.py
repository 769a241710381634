"""Command line: presets under flags, tyro parsing, resume rules, one-line errors, exit codes."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import warnings
from pathlib import Path
from typing import Annotated

import tyro

from fpdrl_mjx.config import Config, RunControl

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
DEFAULT_CACHE_BYTES = 4 << 30  # --compile-cache auto's own folder keeps the newest 4 GiB


@dataclasses.dataclass(frozen=True)
class Args:
    """The command line: the training config and what this process does with it, as one flat
    list of flags (the two groups are apart in --help)."""

    config: Annotated[Config, tyro.conf.OmitArgPrefixes]
    control: Annotated[RunControl, tyro.conf.OmitArgPrefixes]


def _pre_parse(argv: list[str]) -> argparse.Namespace:
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--env", default=Config.env)
    pre.add_argument("--preset", default=None)
    pre.add_argument("--algo", default=Config.algo)
    pre.add_argument("--restore", default=None)
    known, _ = pre.parse_known_args(argv)
    return known


def parse(argv: list[str]):
    """(Config, RunControl) from argv. New run: the env's (or --preset's) preset, then the flags
    given. --restore RUN_DIR: the saved config, then the flags given, refusing those that would
    change the saved state's shapes or its task."""
    from fpdrl_mjx.config import ConfigError, flag
    from fpdrl_mjx.presets import PAPER, PAPER_PROTOCOL, PRESETS, preset_for
    from fpdrl_mjx.validate import FIXED_ON_RESTORE, can_eval_beside, takes_actor_log_prob

    known = _pre_parse(argv)
    saved = None
    if known.restore is not None:
        from fpdrl_mjx.checkpoint import find_run_dir

        saved = _saved_config(find_run_dir(Path(known.restore)))
        base = saved
    else:
        given = {**preset_for(known.env, known.preset), **algo_defaults(known.algo)}
        base = dataclasses.replace(Config(), **given)
    desc = (
        "Train FP-DRL on MJX tasks. Presets (--preset NAME; each env uses its own by default): "
        + "; ".join(
            f"{k}: " + ", ".join(f"{a}={b}" for a, b in v.items())
            for k, v in PRESETS.items()
            if not k.startswith("dmc/")
        )
        + "; dmc/*: the locomotion scale (2048 envs, batch 8192, 8 updates a step)"
        + "; paper: the env's own scale (envs, batch, updates, steps) with the paper's values ("
        + ", ".join(f"{a}={b}" for a, b in PAPER.items())
        + "); on gymnasium's v4 tasks at the paper's protocol ("
        + ", ".join(f"{a}={b}" for a, b in PAPER_PROTOCOL.items())
        + ")"
    )
    args = tyro.cli(Args, default=Args(base, RunControl()), args=argv, description=desc)
    cfg, control = args.config, args.control
    rows = None if saved is not None else given.get("actor_batch_size")
    if rows is not None and cfg.actor_batch_size == rows and cfg.batch_size % rows:
        raise ConfigError(
            f"--batch-size {cfg.batch_size}: the {known.preset or known.env} preset trains the "
            f"actor on {rows} rows of each batch (--actor-batch-size), which must divide it; "
            "give --actor-batch-size too (equal to --batch-size: the whole batch)"
        )
    named = {a.replace("_", "-").split("=")[0] for a in argv}
    if saved is None and flag("actor_log_prob") not in named and not takes_actor_log_prob(cfg):
        # a preset's choice for the flow's log-prob (ant's exact density) where the run has no
        # such flow (the SAC mode, --algo td3, ...): the default, which the run ignores
        cfg = dataclasses.replace(cfg, actor_log_prob="trace")
    beside_named = {flag("eval_beside"), "--no-" + flag("eval_beside")[2:]} & named
    if saved is None and given.get("eval_beside") and not beside_named:
        import jax

        if not can_eval_beside(cfg, len(jax.devices())):
            # the preset's evals beside training where this run's evals cannot be (several
            # devices, sampled evals, no evals): in their own program, as --no-eval-beside
            cfg = dataclasses.replace(cfg, eval_beside=False)
    if saved is not None:
        for f in FIXED_ON_RESTORE:
            if getattr(cfg, f) != getattr(saved, f):
                raise ConfigError(
                    f"{flag(f)}: cannot change on --restore (saved {getattr(saved, f)!r}, "
                    f"got {getattr(cfg, f)!r})"
                )
    return cfg, control


def algo_defaults(name: str) -> dict:
    """What `--algo name` sets under the flags (an unknown name is left to validate)."""
    from fpdrl_mjx.algos import ALGOS, defaults

    return defaults(name) if name in ALGOS else {"algo": name}


def _saved_config(run_dir: Path) -> Config:
    from fpdrl_mjx.config import ConfigError
    from fpdrl_mjx.rundir import RunDirError, read_config

    try:
        return Config.from_dict(read_config(run_dir))
    except RunDirError as e:
        raise ConfigError(f"--restore: {e}") from None
    except TypeError as e:
        raise ConfigError(
            f"--restore: {run_dir}/config.json does not fit this version ({e})"
        ) from None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    warnings.filterwarnings("ignore", message=".*Brax System, piplines and environments.*")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from fpdrl_mjx.checkpoint import CheckpointError
    from fpdrl_mjx.config import ConfigError
    from fpdrl_mjx.records import Diverged

    try:
        if "--deterministic" in argv:
            _deterministic_xla()  # before parsing: --restore opens Orbax, which starts JAX
        from fpdrl_mjx.parallel import initialize_distributed

        initialize_distributed()  # several hosts: join before JAX starts its backend
        cfg, control = parse(argv)
        cache = compile_cache(control.compile_cache)
        if control.compile_only and cache is None:  # --compile-cache off, or no folder made
            raise ConfigError("--compile-only: needs a compilation cache to fill (none is on)")
        if cfg.deterministic:
            _deterministic_xla()
        from fpdrl_mjx import commands, train

        if control.compile_only:
            out = commands.compile_only(cfg, control)
            times = ", ".join(f"{k.removesuffix('_s')} in {v:.1f} s" for k, v in out.items())
            print(f"compiled {times}, into {cache}")
        elif control.eval_only:
            out = commands.evaluate_checkpoint(cfg, control)
            print(json.dumps(out) if control.json else _format_eval(out))
        else:
            train.train(cfg, control)
    except (ConfigError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Diverged as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_DIVERGED
    return 0


def compile_cache(setting: str) -> str | None:
    """Point JAX's persistent compilation cache where --compile-cache says; returns the folder
    (None: off). auto is $JAX_COMPILATION_CACHE_DIR (JAX reads it itself), else
    $FPDRL_MJX_CACHE/xla, else $XDG_CACHE_HOME/fpdrl_mjx/xla (~/.cache/...), and quietly off if
    that cannot be created; a folder given by name must be usable. In the last two, JAX evicts
    the least recently used programs past DEFAULT_CACHE_BYTES (unless its own limit is set)."""
    import jax

    from fpdrl_mjx.config import ConfigError

    if setting == "off":
        path = None
    elif setting == "auto":
        path = jax.config.jax_compilation_cache_dir
        if not path:
            home = os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")
            root = os.environ.get("FPDRL_MJX_CACHE") or os.path.join(home, "fpdrl_mjx")
            path = os.path.join(root, "xla")
            if jax.config.jax_compilation_cache_max_size == -1 and _has_filelock():
                jax.config.update("jax_compilation_cache_max_size", DEFAULT_CACHE_BYTES)  # LRU
    else:
        path = os.path.expanduser(setting)
    if path is not None:
        try:
            os.makedirs(path, exist_ok=True)
            problem = None if os.access(path, os.W_OK) else "not writable"
        except OSError as e:
            problem = e.strerror
        if problem is not None and setting != "auto":
            raise ConfigError(f"--compile-cache: cannot use {path} ({problem})")
        if problem is not None:
            path = None  # the default must never stop a run
    if path != jax.config.jax_compilation_cache_dir:
        from jax.experimental.compilation_cache import compilation_cache

        jax.config.update("jax_compilation_cache_dir", path)
        compilation_cache.reset_cache()  # JAX reads the setting once, at the first compile
    return path


def _has_filelock() -> bool:
    """JAX bounds its cache only with `filelock` installed (a dependency; an environment built
    without it, e.g. from carried wheels, gets an unbounded cache rather than a failed run)."""
    import importlib.util

    return importlib.util.find_spec("filelock") is not None


def _deterministic_xla() -> None:
    """XLA reads its flags when the backend starts: this must run before the first jax op."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_gpu_deterministic_ops" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_gpu_deterministic_ops=true".strip()


def _format_eval(out: dict) -> str:
    swept = out.get("variant")
    variant = f" (variant {' '.join(f'{k}={v}' for k, v in swept.items())})" if swept else ""
    s = (
        f"{out['env']}{variant} @ step {out['checkpoint_step']}: return {out['eval_return']:.2f} "
        f"+- {out['eval_return_std']:.2f} (min {out['eval_return_min']:.2f}, "
        f"max {out['eval_return_max']:.2f}), length {out['eval_length']:.1f}, "
        f"{out['eval_episodes']} episodes"
    )
    if "video" in out:
        s += f"\nvideo: {out['video']} ({out['video_frames']} frames)"
    return s
