"""Choosing the core a benchmark runs on (shared by the benchmark scripts; imports nothing heavy)."""

from __future__ import annotations

import os
import time

__all__ = ["least_busy_cpu", "pin_to_cpu"]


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


def pin_to_cpu(cpu: int | None) -> str:
    """Pin this process to ``cpu`` (None: the allowed CPU least busy over a second) where the platform
    allows it; a clause saying what was done."""
    if not hasattr(os, "sched_setaffinity"):
        return "CPU pinning not available on this platform"
    allowed = sorted(os.sched_getaffinity(0))
    if cpu is None:
        busy = least_busy_cpu(allowed)
        chosen, how = (allowed[-1], "the highest-numbered allowed") if busy is None else (busy[0], busy[1])
    else:
        chosen, how = cpu, "--cpu"
    os.sched_setaffinity(0, {chosen})
    return f"pinned to CPU {chosen} ({how}; allowed {allowed}, {os.cpu_count()} online)"
