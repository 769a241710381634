"""A run's chunk records in order, each with its eval where one was due; training does not wait
for the eval program's compile.

The eval program compiles on a thread while the first chunks run (`compiling.EvalProgram`). An
eval due before it is ready runs later, on a copy of the policy it was due for and with the key
of that env step, so it returns what an eval run at once would have; the records from it on
are held back until it has run, so metrics.jsonl keeps its order (the console shows each chunk's
training numbers at once, and the eval when it comes). A copy is taken because the
next chunk consumes (donates) the state. Held evals run at the first chunk end with the program
ready, and always before a checkpoint and at the run's end (waiting for the compile there), so
the records on disk reach every saved step.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import jax

from fpdrl_mjx.config import Config
from fpdrl_mjx.setup import run_eval


class EvalQueue:
    """`eval_fn`: a `compiling.EvalProgram` (anything with `ready()` and a call)."""

    def __init__(self, cfg: Config, eval_fn: Any) -> None:
        self.cfg = cfg
        self.eval_fn = eval_fn
        self._held: deque[tuple[list[dict[str, Any]], Any]] = deque()
        self.last_eval: list[dict[str, float]] | None = None  # per member, of the newest eval

    def add(self, records: list[dict[str, Any]], state: Any = None, key: Any = None) -> None:
        """A chunk's records, with the eval of its end where `state` and `key` are given."""
        job = None
        if state is not None:
            policy = (state.learner.actor, state.obs_norm)
            if self._held or not self.eval_fn.ready():  # runs after the next chunk: a copy
                shardings = jax.tree.map(lambda x: x.sharding, policy)
                policy = jax.device_put(policy, shardings, may_alias=False)
            job = (policy, key)
        self._held.append((records, job))

    @property
    def holding(self) -> bool:
        return bool(self._held)

    def take(self, wait: bool = False, run: bool = True) -> list[list[dict[str, Any]]]:
        """The records that can go out now, in order, their evals run; with `wait`, all of them
        (waiting for the eval program where it is still compiling); with `run=False`, all of
        them without the evals not yet run (a run that failed)."""
        out = []
        while self._held:
            records, job = self._held[0]
            if job is not None and run:
                if not (wait or self.eval_fn.ready()):
                    break
                t = time.perf_counter()
                evs = run_eval(self.cfg, self.eval_fn, *job)
                eval_s = time.perf_counter() - t  # paid between chunks, not in a chunk's dt
                for record, ev in zip(records, evs, strict=True):
                    record.update(ev, eval_time_s=eval_s)
                self.last_eval = evs
            out.append(records)
            self._held.popleft()
        return out
