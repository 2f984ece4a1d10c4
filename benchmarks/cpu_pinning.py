"""Choosing the core a benchmark runs on (shared by the benchmark scripts; imports nothing heavy)."""

from __future__ import annotations

import time

__all__ = ["least_busy_cpu"]


def least_busy_cpu(allowed: list[int], interval_s: float = 1.0) -> tuple[int, str] | None:
    """The allowed CPU that was busy least over ``interval_s`` (from ``/proc/stat``), and a note; None if unknown."""

    def sample() -> dict[int, tuple[int, int]]:
        counts = {}
        with open("/proc/stat") as stream:
            for line in stream:
                name, *fields = line.split()
                if name.startswith("cpu") and name[3:].isdigit():
                    ticks = [int(f) for f in fields]
                    idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0)
                    counts[int(name[3:])] = (sum(ticks), idle)
        return counts

    try:
        before = sample()
        time.sleep(interval_s)
        after = sample()
    except (OSError, ValueError, IndexError):
        return None
    busy = {}
    for c in allowed:
        if c in before and c in after:
            total = after[c][0] - before[c][0]
            busy[c] = 1.0 - (after[c][1] - before[c][1]) / total if total > 0 else 0.0
    if not busy:
        return None
    chosen = min(busy, key=busy.get)
    note = "least busy over 1 s: " + ", ".join(f"CPU {c} {100 * b:.0f} %" for c, b in sorted(busy.items()))
    return chosen, note
