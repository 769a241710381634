"""bench/device/longest_timers.py: XLA's scoped timers, longest first, in seconds."""

import importlib.util
from pathlib import Path

SPEC = importlib.util.spec_from_file_location(
    "longest_timers", Path(__file__).parent.parent / "bench" / "device" / "longest_timers.py"
)
longest_timers = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(longest_timers)

# As owed_gpu_runs.sh keeps them: the log's prefix (up to the first "] ") cut off.
LINES = [
    "Running HLO passes on [jit_train_chunk] for CPU time: 14.3 s (14300412 us) "
    "(cumulative: 14.3 s, max: 14.3 s, #called: 1)",
    "CpuCompiler - Running LLVM verifier time: 15 us (15 us) (cumulative: 15 us, max: 15 us, "
    "#called: 1)",
    "Compiling [jit_init] for CPU using JIT time: 2.5 min (150000000 us) (cumulative: 2.5 min)",
    "Compiling [jit_copy] for CPU using JIT time: 26.9 ms (26927 us) (cumulative: 34.9 ms)",
    "a line of another kind",
]


def test_the_longest_timers_in_seconds_longest_first():
    rows = longest_timers.longest(LINES, 3)
    assert [label for _, label in rows] == [
        "Compiling [jit_init] for CPU using JIT",
        "Running HLO passes on [jit_train_chunk] for CPU",
        "Compiling [jit_copy] for CPU using JIT",
    ]
    assert [round(s, 4) for s, _ in rows] == [150.0, 14.3, 0.0269]


def test_totals_sum_each_label_with_its_count():
    lines = [
        *LINES,
        "Compiling [jit_copy] for CPU using JIT time: 3.1 ms (3100 us) (cumulative: 38 ms)",
    ]
    rows = longest_timers.totals(lines, 2)
    assert [(label, count) for _, count, label in rows] == [
        ("Compiling [jit_init] for CPU using JIT", 1),
        ("Running HLO passes on [jit_train_chunk] for CPU", 1),
    ]
    copy = [r for r in longest_timers.totals(lines, 9) if r[2].startswith("Compiling [jit_copy]")]
    assert [(round(t, 4), c) for t, c, _ in copy] == [(0.03, 2)]
