"""Crash-safe Orbax checkpoints of the whole TrainState, with the run's config and metadata.

Layout: `<run_dir>/checkpoints/<env_steps>/{state,config,metadata}`. Orbax writes each step into
`<step>.orbax-checkpoint-tmp` and renames it when complete, so a crash mid-save leaves only a tmp
dir, which `steps()` never lists and the next save removes. Every failure surfaces as a
`CheckpointError` with a one-line message (the CLI prints it and exits with status 2).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import orbax.checkpoint as ocp

from fpdrl_mjx import __version__, flat_tree
from fpdrl_mjx.types import TrainState

CHECKPOINT_DIR = "checkpoints"
# Orbax's in-progress suffix (orbax.checkpoint._src.path.atomicity_types.TMP_DIR_SUFFIX).
TMP_SUFFIX = ".orbax-checkpoint-tmp"


class CheckpointError(RuntimeError):
    """A checkpoint could not be saved, found or restored; the message is one line."""


def _one_line(e: BaseException, limit: int = 240) -> str:
    """`Type: first line of the message`, cut to `limit` chars (orbax errors span many lines)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    text = f"{type(e).__name__}: {lines[0]}" if lines else type(e).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _to_json(obj: Any, what: str) -> Any:
    """A JSON round-tripped copy (so later mutation cannot change what is written in the
    background), raising CheckpointError now rather than from the async writer."""
    try:
        return json.loads(json.dumps(obj))
    except (TypeError, ValueError) as e:
        raise CheckpointError(
            f"checkpoint {what} is not JSON-serialisable: {_one_line(e)}"
        ) from None


class Checkpointer:
    """Keeps the last `keep` checkpoints of one run in `run_dir/checkpoints`, saved asynchronously.

    `save` returns once the arrays are copied to host memory (Orbax's default synchronous
    device-to-host transfer), so the caller may donate the state to the next chunk at once; the
    disk write finishes in the background. Call `wait()` (or `close()`) before exiting.
    """

    def __init__(
        self, run_dir: Path, *, keep: int = 3, save_buffer: bool = True, create: bool = True
    ):
        if keep < 1:
            raise CheckpointError(f"checkpoints to keep must be >= 1, got {keep}")
        self.run_dir = Path(run_dir).absolute()  # Orbax refuses relative paths
        self.directory = self.run_dir / CHECKPOINT_DIR
        self.save_buffer = save_buffer
        if not create and not self.directory.is_dir():
            raise CheckpointError(f"no checkpoint directory {self.directory}")
        self._pending: int | None = None  # step of the save that may still be writing
        self._cleaned = False
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep,
            create=create,
            enable_async_checkpointing=True,
            # Not at construction: a reader (e.g. evaluating a live run) would delete the tmp
            # dir of the writer's in-flight save. Stale tmp dirs are removed before our first save.
            cleanup_tmp_directories=False,
        )
        try:
            self._mgr = ocp.CheckpointManager(
                self.directory,
                item_handlers={
                    "state": ocp.StandardCheckpointHandler(),
                    "config": ocp.JsonCheckpointHandler(),
                    "metadata": ocp.JsonCheckpointHandler(),
                },
                options=options,
            )
        except Exception as e:
            raise CheckpointError(f"cannot use {self.directory}: {_one_line(e)}") from None
        self._closed = False

    # ------------------------------------------------------------------ saving
    def save(
        self, step: int, state: TrainState, *, config: dict, metadata: dict | None = None
    ) -> None:
        """Starts an async save of `state` at `step` (env steps); raises CheckpointError on failure,
        including the failure of the previous async save, which only surfaces now or in `wait`."""
        step = int(step)
        self.wait()
        latest = self.latest_step()
        if latest is not None and step <= latest:
            # Orbax would skip this silently (save returns False).
            raise CheckpointError(
                f"cannot save step {step}: {self.directory} already has step {latest} "
                "(checkpoint steps must increase)"
            )
        buffer_saved = self.save_buffer and state.buffer is not None
        meta = _to_json({"version": __version__, "env_steps": step, **(metadata or {})}, "metadata")
        meta["buffer_saved"] = buffer_saved  # restore relies on it, so callers cannot override it
        config = _to_json(config, "config")
        tree = state if buffer_saved else state.replace(buffer=None)
        self._remove_stale_tmp_dirs()
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(flat_tree.pack(tree)),
            config=ocp.args.JsonSave(config),
            metadata=ocp.args.JsonSave(meta),
        )
        try:
            saved = self._mgr.save(step, args=args)
        except Exception as e:
            raise CheckpointError(
                f"saving checkpoint at step {step} failed: {_one_line(e)}"
            ) from None
        if not saved:
            raise CheckpointError(f"saving checkpoint at step {step} was skipped by Orbax")
        self._pending = step

    def _remove_stale_tmp_dirs(self) -> None:
        # Left by a crash mid-save; harmless to steps() but they hold disk space. Orbax reuses the
        # name `<step>.orbax-checkpoint-tmp`, and clears one in its way, so only others linger.
        if self._cleaned:
            return
        self._cleaned = True
        if self.directory.is_dir():
            for p in self.directory.iterdir():
                if TMP_SUFFIX in p.name:
                    shutil.rmtree(p, ignore_errors=True)

    def wait(self) -> None:
        """Blocks until the pending async save is on disk; raises CheckpointError if it failed."""
        pending, self._pending = self._pending, None
        try:
            self._mgr.wait_until_finished()
        except Exception as e:
            at = f" at step {pending}" if pending is not None else ""
            raise CheckpointError(f"saving checkpoint{at} failed: {_one_line(e)}") from None

    # ------------------------------------------------------------------ finding
    def steps(self) -> list[int]:
        """Steps of the complete checkpoints on disk, ascending (tmp dirs are not listed), after
        waiting for this Checkpointer's own pending save."""
        self.wait()
        try:
            # Re-read the directory: another process (a trainer, while we evaluate) may have saved.
            self._mgr.reload()
            return sorted(int(s) for s in self._mgr.all_steps())
        except Exception as e:
            raise CheckpointError(
                f"cannot list checkpoints in {self.directory}: {_one_line(e)}"
            ) from None

    def latest_step(self) -> int | None:
        steps = self.steps()
        return steps[-1] if steps else None

    def _resolve(self, step: int | None) -> int:
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        if step is None:
            return steps[-1]
        if int(step) not in steps:
            have = ", ".join(map(str, steps))
            raise CheckpointError(f"no checkpoint at step {step} in {self.directory}; have: {have}")
        return int(step)

    # ------------------------------------------------------------------ restoring
    def restore(self, abstract_state: TrainState, step: int | None = None) -> TrainState:
        """The state saved at `step` (default latest), placed like `abstract_state` (a pytree of
        jax.ShapeDtypeStruct, e.g. `jax.eval_shape(init, key)`; leaves without a sharding go to
        the default device). A checkpoint saved without its buffer gets an empty one."""
        step = self._resolve(step)
        buffer_saved = bool(self.read_metadata(step).get("buffer_saved", True))
        target = flat_tree.with_default_sharding(abstract_state)
        wanted = target if buffer_saved else target.replace(buffer=None)
        try:
            saved_tree = self._mgr.item_metadata(step)["state"].tree
        except Exception as e:
            raise self._unreadable(step, e) from None
        packed = flat_tree.pack(wanted)
        diff = flat_tree.describe_mismatch(
            flat_tree.flat_shapes(saved_tree), flat_tree.flat_shapes(packed)
        )
        if diff is not None:
            raise CheckpointError(f"checkpoint at step {step} does not match this config: {diff}")
        try:
            flat = self._mgr.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(packed))
            )["state"]
        except Exception as e:
            raise self._unreadable(step, e) from None
        restored = flat_tree.unpack(flat, wanted)
        if not buffer_saved:
            restored = restored.replace(buffer=flat_tree.empty_like(target.buffer))
        return restored

    def _unreadable(self, step: int, e: BaseException) -> CheckpointError:
        return CheckpointError(
            f"checkpoint at step {step} in {self.directory} is unreadable (corrupted?): "
            f"{_one_line(e)}"
        )

    def _read_json(self, item: str, step: int | None) -> dict:
        step = self._resolve(step)
        args = ocp.args.Composite(**{item: ocp.args.JsonRestore()})
        try:
            return dict(self._mgr.restore(step, args=args)[item])
        except Exception as e:
            raise self._unreadable(step, e) from None

    def read_config(self, step: int | None = None) -> dict:
        """The config dict saved with the checkpoint at `step` (default latest)."""
        return self._read_json("config", step)

    def read_metadata(self, step: int | None = None) -> dict:
        """{version, env_steps, buffer_saved, **caller's metadata} of `step` (default latest)."""
        return self._read_json("metadata", step)

    def close(self) -> None:
        """Waits for the pending save, then releases Orbax's threads; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            self.wait()
        finally:
            self._mgr.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        try:
            self.close()
        except CheckpointError:
            if exc_type is None:  # else keep the error already propagating, not this one
                raise


def find_run_dir(path: Path) -> Path:
    """Validates a --restore path (a run dir or its checkpoints/ folder); returns the run dir."""
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"--restore: no such directory: {path}")
    run_dir = path
    if path.name == CHECKPOINT_DIR and not (path / CHECKPOINT_DIR).is_dir():
        run_dir = path.parent
    if not (run_dir / CHECKPOINT_DIR).is_dir():
        raise CheckpointError(f"--restore: no checkpoint in {path}")
    ckpt = Checkpointer(run_dir, create=False)
    try:
        if not ckpt.steps():
            raise CheckpointError(f"--restore: no checkpoint in {path}")
    finally:
        ckpt.close()
    return run_dir
