"""Timing a jitted function: its first call (compile included) and the median of later calls."""

from __future__ import annotations

import time


def median_s(fn, *args, reps: int) -> tuple[float, float]:
    """(compile + first call s, median s per call over `reps` calls) of a jitted fn, synced on
    its outputs."""
    import jax

    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return first, sorted(times)[len(times) // 2]
