"""Compiling a run's programs. A fresh run compiles train_chunk on a thread from the state's
shapes and layout while init compiles and runs (init without XLA's GPU autotuning, so only
train_chunk times kernels on the device), so its wait before the first chunk is the longer of
the two, not their sum. The eval programs compile on a thread of their own while the first
chunks run, not beside train_chunk's compile: on a GPU both would autotune their kernels on the
one device at once, and train_chunk's choices would be timed on a busy GPU. An eval due before
that compile ends runs once it has, on the policy it was due for (`eval_queue.py`): training
does not wait for it.

XLA compiles without holding Python's GIL, and a chunk's wait for the device releases it, so the
compiles overlap the work. The eval program is lowered from the shapes and layouts of the
state's actor and normaliser, taken before the first chunk consumes (donates) the state.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax

from fpdrl_mjx.setup import INIT_COMPILER_OPTIONS, Setup, eval_key, make_eval_fn


class BackgroundProgram:
    """A program compiling on `pool`'s thread from construction on; the first call waits for it
    (and says how long it took, and how long it waited)."""

    def __init__(
        self, what: str, compile_fn: Callable[[], Any], say: Callable[[str], None], pool: Any
    ) -> None:
        self._what, self._say = what, say
        self._fn: Any = None

        def build() -> tuple[Any, float]:
            t = time.perf_counter()
            return compile_fn(), time.perf_counter() - t

        self._pending = pool.submit(build)

    def ready(self) -> bool:
        """Compiled (or failed: the error comes with the first call)."""
        return self._fn is not None or self._pending.done()

    def wait(self) -> Any:
        """The compiled program (a compile error is raised here)."""
        if self._fn is None:
            waited = not self._pending.done()
            t = time.perf_counter()
            self._fn, seconds = self._pending.result()
            self._say(
                f"compiled {self._what} in {seconds:.1f} s"
                + (f" (waited {time.perf_counter() - t:.1f} s for it)" if waited else "")
            )
        return self._fn

    def __call__(self, *args: Any) -> Any:
        return self.wait()(*args)


class EvalPrograms:
    """The run's eval programs, compiling in series on a thread of their own while training:
    with --eval-beside first the program that starts an eval in a slot of the state (compiled
    as init is, without XLA's GPU autotuning: it runs once an eval), then the eval program
    (`eval`, for the evals that run in a program of their own)."""

    def __init__(self, s: Setup, state: Any, say: Callable[[str], None]) -> None:
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="compile-eval")
        self.start: BackgroundProgram | None = None
        if s.programs.start_eval is not None:
            say("compiling the program that starts an eval beside training (second thread) ...")
            start = lambda: compile_start_eval(s)
            self.start = BackgroundProgram("the eval's start", start, say, self._pool)
        specs = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding),
            (state.learner.actor, state.obs_norm),
        )
        say("compiling the evaluation program (on a second thread, while training) ...")
        compile_this = lambda: compile_eval(s, *specs)
        self.eval = BackgroundProgram("the evaluation", compile_this, say, self._pool)

    def close(self) -> None:
        """Let a compile still running end before the run does (not mid-way through XLA)."""
        self._pool.shutdown(wait=True)


def compile_eval(s: Setup, actor: Any, obs_norm: Any) -> Any:
    """The eval program, compiled for the shapes and layout of (actor, obs_norm)."""
    return make_eval_fn(s).lower(actor, obs_norm, eval_key(s.cfg, 0)).compile()


def compile_start_eval(s: Setup) -> Any:
    """--eval-beside's program that starts an eval in a slot, compiled as init is (without XLA's
    GPU autotuning: it runs once an eval, beside training's programs)."""
    slot = jax.ShapeDtypeStruct((), jax.numpy.int32)
    lowered = s.programs.start_eval.lower(s.programs.abstract_state, slot, eval_key(s.cfg, 0))
    return lowered.compile(compiler_options=INIT_COMPILER_OPTIONS)


def start_fresh(s: Setup, lengths: list[int], say) -> tuple[Any, dict[int, Any], float]:
    """A fresh run's state, from init, and its train_chunk programs at each chunk length,
    compiled on a thread meanwhile from `Programs.abstract_state` (the shapes and layout init gives:
    the programs `--compile-only` and a resume compile); returns (state, {length: program},
    compile seconds). An error in either is raised here; after one in init, a compile still
    running finishes on its thread (XLA's compile cannot be stopped midway)."""
    pool = ThreadPoolExecutor(1, thread_name_prefix="compile-train")
    pending = pool.submit(lambda: compile_chunks(s, s.programs.abstract_state, lengths, say))
    try:
        t = time.perf_counter()
        state = s.init_state()
        say(f"initialised the state in {time.perf_counter() - t:.1f} s (init's compile included)")
        fns, compile_s = pending.result()
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    return state, fns, compile_s


def compile_chunks(s: Setup, state: Any, lengths: list[int], say) -> tuple[dict[int, Any], float]:
    """Compile train_chunk for `state` at each chunk length, saying so first; returns
    {length: program} and the compile seconds."""
    t = time.perf_counter()
    fns = {}
    for n in lengths:
        what = "" if n == s.cfg.iters_per_chunk() else f", {n} steps for the last chunk"
        say(f"compiling the training program (train_chunk{what}) ...")
        fns[n] = s.programs.train_chunk.lower(state, s.hyper, n).compile()
    compile_s = time.perf_counter() - t
    say(f"compiled train_chunk in {compile_s:.1f} s")
    return fns, compile_s
