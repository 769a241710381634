"""Command line: presets under flags, tyro parsing, one-line errors with exit codes."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import warnings

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3


def parse(argv: list[str]):
    """Config from argv: the env's (or --preset's) preset first, then every flag given."""
    import tyro

    from fpdrl_mjx.config import Config
    from fpdrl_mjx.presets import PRESETS, preset_for

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--env", default=Config.env)
    pre.add_argument("--preset", default=None)
    known, _ = pre.parse_known_args(argv)
    base = dataclasses.replace(Config(), **preset_for(known.env, known.preset))
    desc = (
        "Train FP-DRL on MJX tasks. Presets (--preset NAME; each env uses its own by default): "
        + "; ".join(
            f"{k}: " + ", ".join(f"{a}={b}" for a, b in v.items()) for k, v in PRESETS.items()
        )
    )
    return tyro.cli(Config, default=base, args=argv, description=desc)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    warnings.filterwarnings("ignore", message=".*Brax System, piplines and environments.*")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from fpdrl_mjx.config import ConfigError

    try:
        cfg = parse(argv)
        from fpdrl_mjx import train as train_mod

        train_mod.check(cfg)
        train_mod.train(cfg)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001
        from fpdrl_mjx.train import Diverged

        if isinstance(e, Diverged):
            print(f"error: {e}", file=sys.stderr)
            return EXIT_DIVERGED
        raise
    return 0
