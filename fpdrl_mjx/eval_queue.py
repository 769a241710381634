"""A run's chunk records in order, each with its eval where one was due; training does not wait
for the eval program's compile, nor for an eval stepped beside training (`--eval-beside`).

The eval program compiles on a thread while the first chunks run (`compiling.EvalPrograms`). An
eval due before it is ready runs later, on a copy of the policy it was due for and with the key
of that env step, so it returns what an eval run at once would have; the records from it on
are held back until it has run, so metrics.jsonl keeps its order (the console shows each chunk's
training numbers at once, and the eval when it comes). A copy is taken because the
next chunk consumes (donates) the state. Held evals run at the first chunk end with the program
ready, and always before a checkpoint and at the run's end (waiting for the compile there), so
the records on disk reach every saved step.

An eval beside training (`beside.py`) holds its chunk's records likewise until its slot has
taken the episode length's steps, then reads the slot from the state. A periodic checkpoint
keeps them held: it saves them (`pending`) beside the state, whose slots go on stepping after a
resume from it. Where the records must go out before that (a stop, the run's end) the eval
program runs the slot's frozen policy with the same key instead. A slot is read as soon as its
episodes have ended, so that it is free for the eval due at the same chunk end, whatever
records are held before it.

Each eval's record carries `eval_wall_time_s`, the run's clock when its result was in (the
record's `wall_time_s` is its chunk's: the policy's): a curve by wall-clock plots an eval where
a user could have read it, as Brax's evals report after they have run.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

from fpdrl_mjx import beside
from fpdrl_mjx.config import Config
from fpdrl_mjx.setup import eval_summaries, run_eval


@dataclass(frozen=True)
class ProgramEval:
    policy: Any  # (actor params, obs normaliser)
    key: Any


@dataclass(frozen=True)
class BesideEval:
    slot: int
    key: Any
    done_at: int  # the run's vectorised steps once its episodes have ended


@dataclass(frozen=True)
class DoneEval:
    """An eval whose results are in, its records still held behind earlier ones."""

    summaries: list[dict[str, Any]]  # per member, with eval_time_s and eval_wall_time_s


Job = ProgramEval | BesideEval | DoneEval | None


class EvalQueue:
    """`eval_fn`: a `compiling.BackgroundProgram` (anything with `ready()` and a call); `clock`:
    the run's wall-clock (as its records' `wall_time_s`)."""

    def __init__(self, cfg: Config, eval_fn: Any, clock: Callable[[], float] = lambda: 0.0):
        self.cfg = cfg
        self.eval_fn = eval_fn
        self.clock = clock
        self._held: deque[tuple[list[dict[str, Any]], Job]] = deque()
        self.last_eval: list[dict[str, float]] | None = None  # per member, of the newest eval
        self._waiting = False
        self._read_at: int | None = None  # the vectorised steps of the last read_done

    def add(self, records: list[dict[str, Any]], state: Any = None, key: Any = None) -> None:
        """A chunk's records, with the eval of its end where `state` and `key` are given."""
        job = None
        if state is not None:
            policy = (state.learner.actor, state.obs_norm)
            if self._held or not self.eval_fn.ready():  # runs after the next chunk: a copy
                shardings = jax.tree.map(lambda x: x.sharding, policy)
                policy = jax.device_put(policy, shardings, may_alias=False)
            job = ProgramEval(policy, key)
        self._held.append((records, job))

    def add_beside(self, records: list[dict[str, Any]], slot: int, key: Any, done_at: int) -> None:
        """A chunk's records, with the eval started beside training in `slot` with `key`."""
        self._held.append((records, BesideEval(slot, key, done_at)))

    def holds_only_beside(self) -> bool:
        """Every eval held is stepping beside training or done (none waits for the program)."""
        return all(not isinstance(job, ProgramEval) for _, job in self._held)

    def pending(self) -> list[dict[str, Any]]:
        """The held records and their evals beside training, as JSON: what a checkpoint keeps
        (`holds_only_beside`), so that a resume from it reads those evals from its slots."""
        out = []
        for records, job in self._held:
            entry: dict[str, Any] = {"records": records}
            if isinstance(job, DoneEval):  # its results go with its records
                entry["records"] = [r | ev for r, ev in zip(records, job.summaries, strict=True)]
            elif isinstance(job, BesideEval):
                key = np.asarray(jax.device_get(job.key)).tolist()
                entry |= {"slot": job.slot, "key": key, "done_at": job.done_at}
            out.append(entry)
        return out

    def resume(self, pending: list[dict[str, Any]], written: set[int]) -> None:
        """A resumed run's held records from its checkpoint's `pending`, but those already in
        metrics.jsonl (env steps in `written`: released after that checkpoint was saved)."""
        for entry in pending:
            records = entry["records"]
            if records[0]["env_steps"] in written:
                continue
            if "slot" in entry:
                key = jax.numpy.asarray(entry["key"], jax.numpy.uint32)
                self.add_beside(records, entry["slot"], key, entry["done_at"])
            else:
                self._held.append((records, None))

    def busy_slots(self) -> set[int]:
        """The slots of the evals beside training not yet read."""
        return {job.slot for _, job in self._held if isinstance(job, BesideEval)}

    def free_slot(self) -> int | None:
        """--eval-beside: a slot no eval holds (None: every one busy, or no slots)."""
        free = set(range(self.cfg.eval_slots())) - self.busy_slots()
        return min(free) if free else None

    @property
    def holding(self) -> bool:
        return bool(self._held)

    def waiting_for_program(self) -> bool:
        """The last `take` left an eval held for the eval program's compile."""
        return self._waiting

    def read_done(self, state: Any, iters_done: int) -> None:
        """Reads each eval beside training whose episodes have ended (or whose episode length
        is up at `iters_done`) from `state`, freeing its slot; its records stay in order. Once a
        chunk end: an eval started after it cannot be done at that same step."""
        if iters_done == self._read_at:
            return
        self._read_at = iters_done
        ended = None  # the slots' finished flags, fetched once where a length is not yet up
        for i in range(len(self._held)):
            records, job = self._held[i]
            if not isinstance(job, BesideEval):
                continue
            if iters_done < job.done_at and ended is None:
                ended = beside.finished(state.evals)
            if iters_done >= job.done_at or ended[job.slot]:
                t = time.perf_counter()
                evs = eval_summaries(self.cfg, *beside.results(state.evals, job.slot))
                self._held[i] = (records, self._done(evs, t))

    def _done(self, evs: list[dict[str, Any]], started: float) -> DoneEval:
        at = {"eval_time_s": time.perf_counter() - started, "eval_wall_time_s": self.clock()}
        return DoneEval([ev | at for ev in evs])  # eval_time_s: paid between chunks

    def take(
        self, wait: bool = False, run: bool = True, state: Any = None, iters_done: int = 0
    ) -> list[list[dict[str, Any]]]:
        """The records that can go out now, in order, their evals run (those beside training
        read from `state` once `iters_done` reaches their end); with `wait`, all of them
        (waiting for the eval program where it is still compiling, and running it on the frozen
        policy of a slot not yet done); with `run=False`, all of them without the evals not yet
        run (a run that failed)."""
        out = []
        self._waiting = False
        if run and state is not None:
            self.read_done(state, iters_done)
        while self._held:
            records, job = self._held[0]
            if run and isinstance(job, (ProgramEval, BesideEval)):
                if isinstance(job, BesideEval):  # its episodes still stepping
                    if not wait:
                        break
                    job = ProgramEval(beside.frozen_policy(state.evals, job.slot), job.key)
                elif not (wait or self.eval_fn.ready()):
                    self._waiting = True
                    break
                t = time.perf_counter()
                job = self._done(run_eval(self.cfg, self.eval_fn, job.policy, job.key), t)
            if isinstance(job, DoneEval):
                for record, ev in zip(records, job.summaries, strict=True):
                    record.update(ev)
                self.last_eval = job.summaries
            out.append(records)
            self._held.popleft()
        return out
