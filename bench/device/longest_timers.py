"""The longest of XLA's scoped logging timers in a log: `python3 longest_timers.py FILE [N]`.

XLA prints them (at VLOG 1 of the file that holds the timer, e.g. TF_CPP_VMODULE=gpu_compiler=1)
as "LABEL time: 1.23 s (cumulative: ..., max: ..., #called: N)"; this prints the N (12) labels
of the most time in all, with how many lines each (XLA compiles a program's kernels on threads:
hundreds of short "CompileToPtx for jit_train_chunk" lines), then the N longest lines, in
seconds, labels cut to 100 characters. Standard library only (it runs on the device machine).
"""

from __future__ import annotations

import re
import sys

UNITS = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "min": 60.0, "h": 3600.0}
TIMER = re.compile(r"^(?P<label>.*?) time: (?P<value>[0-9.]+) (?P<unit>us|ms|s|min|h)\b")


def timers(lines: list[str]) -> list[tuple[float, str]]:
    """(seconds, label) of each timer line, in order."""
    found = []
    for line in lines:
        m = TIMER.match(line.strip())
        if m:
            found.append((float(m["value"]) * UNITS[m["unit"]], m["label"][:100]))
    return found


def longest(lines: list[str], n: int) -> list[tuple[float, str]]:
    return sorted(timers(lines), reverse=True)[:n]


def totals(lines: list[str], n: int) -> list[tuple[float, int, str]]:
    """(seconds in all, lines, label) of the n labels of the most time."""
    sums: dict[str, list] = {}
    for seconds, label in timers(lines):
        entry = sums.setdefault(label, [0.0, 0])
        entry[0] += seconds
        entry[1] += 1
    return sorted(((t, c, label) for label, (t, c) in sums.items()), reverse=True)[:n]


if __name__ == "__main__":
    with open(sys.argv[1], errors="replace") as f:
        lines = f.read().splitlines()
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 12
    print("by label, in all:")
    for seconds, count, label in totals(lines, n):
        print(f"{seconds:8.2f} s {count:5d}x  {label}")
    print("the longest lines:")
    for seconds, label in longest(lines, n):
        print(f"{seconds:8.2f} s  {label}")
