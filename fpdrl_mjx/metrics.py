"""A run's metrics files: metrics.jsonl (the source of truth), metrics.csv, TensorBoard events.

Everything here works on host-side Python numbers: the trainer pulls values off the device
(``float(...)`` / ``jax.device_get``) before calling in, so this module never imports jax and
stays cheap to import from tools such as ``fpdrl_mjx.plot``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import warnings
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

from fpdrl_mjx.rundir import METRICS_CSV, METRICS_JSONL, TB_DIR

# Keys that are coordinates of a record rather than curves: env_steps is the TensorBoard global
# step, seed and variant (a sweep's swept values) name the member's TensorBoard run.
_TB_SKIP = frozenset({"env_steps", "seed", "variant"})


def _clean_value(value: Any) -> Any:
    """One metric value -> a JSON-safe host scalar (NaN/inf become None, i.e. JSON null); a
    dict (a sweep's `variant`) is cleaned value by value."""
    if isinstance(value, Mapping):
        return {str(k): _clean_value(v) for k, v in value.items()}
    # numpy scalars and 0-d arrays are not JSON-serialisable; .item() gives the Python scalar.
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"metric values must be numbers or strings, got {type(value).__name__}")


def _metrics_file(path: Path) -> Path:
    path = Path(path)
    return path / METRICS_JSONL if path.is_dir() else path


def _parse_jsonl(path: Path) -> tuple[list[dict[str, Any]], int]:
    """Records of a JSONL file and the number of lines that could not be parsed."""
    records: list[dict[str, Any]] = []
    bad = 0
    with open(path, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                bad += 1
                continue
            if isinstance(rec, dict):
                records.append(rec)
            else:
                bad += 1
    return records, bad


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """Read a metrics.jsonl back (``path`` is a run dir or the file itself).

    Non-finite floats were stored as null and come back as None. A line that does not parse
    (e.g. a half-written last line after a hard kill) is skipped with a warning.
    """
    file = _metrics_file(path)
    records, bad = _parse_jsonl(file)
    if bad:
        warnings.warn(f"{file}: skipped {bad} unparsable line(s)", stacklevel=2)
    return records


def eval_wall_time(record: Mapping[str, Any]) -> Any:
    """When a record's eval result was in, on the run's clock: `eval_wall_time_s` (an eval can
    come out chunks after the policy it measured, e.g. beside training), else the record's
    `wall_time_s` (records written before it was kept)."""
    return record.get("eval_wall_time_s", record.get("wall_time_s"))


def _union_keys(records: Iterable[Mapping[str, Any]]) -> list[str]:
    """Keys in order of first appearance, so CSV columns stay in the order the trainer logs."""
    seen: dict[str, None] = {}
    for rec in records:
        for k in rec:
            seen.setdefault(k, None)
    return list(seen)


def _atomic_write_text(path: Path, text: str) -> None:
    # Write-then-rename so a crash during a rewrite never leaves a half-empty file behind.
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(text)
    os.replace(tmp, path)


class MetricsWriter:
    """Append-only metrics log for one run dir: metrics.jsonl, metrics.csv and TensorBoard.

    metrics.jsonl is the source of truth (one JSON object per line, flushed on every write);
    metrics.csv mirrors it for spreadsheets and is rebuilt from the JSONL when a new key shows
    up; TensorBoard event files go to ``run_dir/tb`` with ``record["env_steps"]`` as the step.

    With ``resume=True`` the existing files are continued. Passing ``resume_step`` (the env
    steps of the checkpoint being resumed) also drops records logged after that checkpoint,
    in the JSONL/CSV and, via tensorboardX's ``purge_step``, in TensorBoard, so the curves do
    not fold back on themselves. With ``resume=False`` existing files are truncated.
    """

    def __init__(
        self,
        run_dir: Path,
        *,
        tensorboard: bool = True,
        resume: bool = False,
        resume_step: int | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.jsonl_path = self.run_dir / METRICS_JSONL
        self.csv_path = self.run_dir / METRICS_CSV
        self._n_written = 0
        self._closed = False

        records = self._load_for_resume(resume_step) if resume else []
        self._jsonl = open(self.jsonl_path, "a" if resume else "w", encoding="utf-8")
        self._fields: list[str] = _union_keys(records)
        # Rebuild the CSV from the JSONL in both cases: fresh -> empty file; resume -> a CSV
        # that matches the JSONL even if the previous process died between the two writes.
        self._rewrite_csv(records)
        self._csv_file = open(self.csv_path, "a", encoding="utf-8", newline="")
        self._csv = self._dict_writer()

        # TensorBoard runs by member, opened at their first record. tensorboardX (it pulls in
        # protobuf, which plot/read-only users skip) is imported here, not at the first record:
        # an import on the main thread while the eval program traces on another stalls on the
        # GIL at each of its file reads (seconds, where ~0.4 s alone).
        self._tb = tensorboard
        self._tb_runs: dict[str, Any] = {}
        self._tb_purge = resume_step + 1 if (resume and resume_step is not None) else None
        if tensorboard:
            import tensorboardX  # noqa: F401
        if tensorboard and not resume:
            self._remove_event_files(self.run_dir / TB_DIR)

    # -- public API --------------------------------------------------------------------------

    def write(self, record: Mapping[str, Any]) -> None:
        """Append one record (a flat dict of scalars; a sweep's `variant` a dict of them) to
        every sink and flush."""
        if self._closed:
            raise ValueError("MetricsWriter is closed")
        clean = {str(k): _clean_value(v) for k, v in record.items()}
        self._jsonl.write(json.dumps(clean, allow_nan=False) + "\n")
        self._jsonl.flush()
        self._n_written += 1

        new_keys = [k for k in clean if k not in self._fields]
        if new_keys:
            # A new column: the CSV header is fixed once written, so rebuild the file from the
            # JSONL (already holding this record). Metrics files are small; this is rare.
            self._fields.extend(new_keys)
            self._csv_file.close()
            self._rewrite_csv(read_metrics(self.jsonl_path))
            self._csv_file = open(self.csv_path, "a", encoding="utf-8", newline="")
            self._csv = self._dict_writer()
        else:
            self._csv.writerow(_csv_row(clean))
            self._csv_file.flush()

        if self._tb:
            self._write_tb(clean)

    def close(self) -> None:
        """Flush and close all files; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._jsonl.close()
        self._csv_file.close()
        for w in self._tb_runs.values():
            w.close()

    def __enter__(self) -> MetricsWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------------

    def _dict_writer(self) -> csv.DictWriter:
        # restval "" and csv's None -> "" give empty cells for absent or non-finite values.
        return csv.DictWriter(
            self._csv_file, fieldnames=self._fields, restval="", extrasaction="ignore"
        )

    def _rewrite_csv(self, records: list[dict[str, Any]]) -> None:
        tmp = self.csv_path.with_name(self.csv_path.name + ".tmp")
        with open(tmp, "w", encoding="utf-8", newline="") as f:
            if self._fields:
                w = csv.DictWriter(f, fieldnames=self._fields, restval="", extrasaction="ignore")
                w.writeheader()
                w.writerows(_csv_row(r) for r in records)
        os.replace(tmp, self.csv_path)

    def _load_for_resume(self, resume_step: int | None) -> list[dict[str, Any]]:
        """Records to continue from; repairs a torn last line and drops post-checkpoint ones."""
        if not self.jsonl_path.is_file():
            return []
        records, bad = _parse_jsonl(self.jsonl_path)
        n_before = len(records)
        if resume_step is not None:
            records = [
                r
                for r in records
                if not isinstance(r.get("env_steps"), (int, float)) or r["env_steps"] <= resume_step
            ]
        if bad or len(records) != n_before:
            # Rewrite so that appending does not glue a new record onto a partial line.
            if bad:
                warnings.warn(
                    f"{self.jsonl_path}: dropped {bad} unparsable line(s) on resume", stacklevel=3
                )
            _atomic_write_text(
                self.jsonl_path, "".join(json.dumps(r, allow_nan=False) + "\n" for r in records)
            )
        else:
            # A file that lost only its trailing newline would still glue the next record on.
            with open(self.jsonl_path, "rb") as f:
                f.seek(0, os.SEEK_END)
                if f.tell() > 0:
                    f.seek(-1, os.SEEK_END)
                    needs_newline = f.read(1) != b"\n"
                else:
                    needs_newline = False
            if needs_newline:
                with open(self.jsonl_path, "a", encoding="utf-8") as f:
                    f.write("\n")
        return records

    @staticmethod
    def _remove_event_files(tb_dir: Path) -> None:
        # Truncating a run must also drop old event files, or TensorBoard overlays both runs.
        if tb_dir.is_dir():
            for p in tb_dir.rglob("events.out.tfevents.*"):
                if p.is_file():
                    p.unlink()

    def _write_tb(self, clean: Mapping[str, Any]) -> None:
        step_val = clean.get("env_steps")
        step = int(step_val) if isinstance(step_val, (int, float)) else self._n_written
        run = self._tb_run(tb_run_name(clean))
        for k, v in clean.items():
            if k in _TB_SKIP or isinstance(v, (str, dict)) or v is None:
                continue
            run.add_scalar(k, float(v), global_step=step)
        run.flush()

    def _tb_run(self, name: str) -> Any:
        """The TensorBoard run (a folder of tb/) of one member: the run's own at tb/ itself."""
        if name not in self._tb_runs:
            from tensorboardX import SummaryWriter

            logdir = self.run_dir / TB_DIR / name if name else self.run_dir / TB_DIR
            self._tb_runs[name] = SummaryWriter(logdir=str(logdir), purge_step=self._tb_purge)
        return self._tb_runs[name]


def tb_run_name(record: Mapping[str, Any]) -> str:
    """'' for a plain run's records, 'seed_1' with several seeds, 'gamma=0.97_tau=0.05/seed_0'
    in a sweep: one TensorBoard run per variant x seed."""
    seed, variant = record.get("seed"), record.get("variant")
    parts = ["_".join(f"{k}={v}" for k, v in variant.items())] if variant else []
    parts += [f"seed_{int(seed)}"] if isinstance(seed, (int, float)) else []
    return "/".join(parts)


def _csv_row(record: Mapping[str, Any]) -> dict[str, Any]:
    """A record for the CSV: a sweep's variant as one cell, 'gamma=0.97 tau=0.05'."""
    variant = record.get("variant")
    if not isinstance(variant, Mapping):
        return dict(record)
    return {**record, "variant": " ".join(f"{k}={v}" for k, v in variant.items())}
