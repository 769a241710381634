"""The run directory: the names of its files, and its config.json written and read back.

RUN_DIR/config.json      the training config (+ package version), written at the start
RUN_DIR/metrics.jsonl    one record per chunk (logger.MetricsWriter; also metrics.csv, tb/)
RUN_DIR/checkpoints/     Orbax checkpoints by env step (checkpoint.Checkpointer)
RUN_DIR/curves.png       eval return against env steps and wall-clock, at the end
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

CONFIG_JSON = "config.json"
METRICS_JSONL = "metrics.jsonl"
METRICS_CSV = "metrics.csv"
TB_DIR = "tb"
CHECKPOINTS = "checkpoints"
CURVES_PNG = "curves.png"


class RunDirError(ValueError):
    """A run directory's file is missing or unreadable; the message is one line."""


def default_run_dir(cfg: Any) -> Path:
    """runs/<env>-<actor>-<critic>-<seed>-<timestamp> (a '/' of the env's name, as in
    dmc/CheetahRun, written '-': one folder a run)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    env = cfg.env.replace("/", "-")
    return Path("runs") / f"{env}-{cfg.actor}-{cfg.critic}-{cfg.seed}-{stamp}"


def write_config(run_dir: Path, config: dict[str, Any], version: str) -> None:
    """RUN_DIR/config.json (written whole, then renamed: never half a file)."""
    path = Path(run_dir) / CONFIG_JSON
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({**config, "version": version}, indent=2))
    os.replace(tmp, path)


def read_config(run_dir: Path, *, missing_ok: bool = False) -> dict[str, Any]:
    """The run's config.json as a dict ({} if it is missing and `missing_ok`)."""
    path = Path(run_dir) / CONFIG_JSON
    if missing_ok and not path.is_file():
        return {}
    try:
        config = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise RunDirError(f"cannot read {path} ({e.strerror or type(e).__name__})") from None
    except json.JSONDecodeError as e:
        raise RunDirError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(config, dict):
        raise RunDirError(f"{path}: not a JSON object")
    return config


def _records_to(run_dir: Path, step: int) -> list[dict]:
    """A run's records in metrics.jsonl up to env step `step` (none without the file)."""
    from fpdrl_mjx.metrics import read_metrics

    try:
        return [r for r in read_metrics(run_dir) if r.get("env_steps", 0) <= step]
    except OSError:
        return []


def written_steps(run_dir: Path, step: int) -> set[int]:
    """The env steps of a run's records in metrics.jsonl up to `step`."""
    return {int(r["env_steps"]) for r in _records_to(run_dir, step)}


def last_wall_time(run_dir: Path, step: int) -> float:
    """Wall-clock of a run at `step` by its metrics (0 if none), so a resumed run's clock and
    its curve against time continue."""
    recs = _records_to(run_dir, step)
    return float(recs[-1].get("wall_time_s") or 0.0) if recs else 0.0
