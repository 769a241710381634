"""The longest of XLA's scoped logging timers in a log: `python3 longest_timers.py FILE [N]`.

XLA prints them (at VLOG 1 of the file that holds the timer, e.g. TF_CPP_VMODULE=gpu_compiler=1)
as "LABEL time: 1.23 s (cumulative: ..., max: ..., #called: N)"; this prints the N (12) longest,
in seconds, label cut to 100 characters. Standard library only (it runs on the device machine).
"""

from __future__ import annotations

import re
import sys

UNITS = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "min": 60.0, "h": 3600.0}
TIMER = re.compile(r"^(?P<label>.*?) time: (?P<value>[0-9.]+) (?P<unit>us|ms|s|min|h)\b")


def longest(lines: list[str], n: int) -> list[tuple[float, str]]:
    found = []
    for line in lines:
        m = TIMER.match(line.strip())
        if m:
            found.append((float(m["value"]) * UNITS[m["unit"]], m["label"][:100]))
    return sorted(found, reverse=True)[:n]


if __name__ == "__main__":
    with open(sys.argv[1], errors="replace") as f:
        rows = longest(f.read().splitlines(), int(sys.argv[2]) if len(sys.argv) > 2 else 12)
    for seconds, label in rows:
        print(f"{seconds:8.2f} s  {label}")
