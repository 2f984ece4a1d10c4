"""The companion's CPU share per control period: how much of a core its work takes.

Between two control ticks the meter reads the process's CPU time (every thread: the filter, the solver,
the messages) and the wall clock; the share is

.. math::

    s = 100\\,\\frac{\\Delta t_{\\mathrm{cpu}}}{\\Delta t_{\\mathrm{wall}}} \\quad\\text{(% of one core)},

which is the budget that matters on a companion computer in real time: at 100 % the companion needs a
whole core to keep up, and on a board ``k`` times slower per core it would need ``k s`` %. In lockstep the
sim waits for the companion, so the share there says how busy it was, not whether it kept up.

:class:`CpuBudget` compares each period's share with the mission's ``companion.cpu_budget_pct`` and says
when it goes over, so the service can warn once per excursion (not once per period).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["cpu_share_pct", "CpuMeter", "CpuBudget"]


def cpu_share_pct(cpu_s: float, wall_s: float) -> float | None:
    """``100 Δcpu / Δwall`` (% of one core); None when no wall time passed."""
    if wall_s <= 0.0:
        return None
    return 100.0 * cpu_s / wall_s


class CpuMeter:
    """``meter.tick()`` at every control tick: the share since the previous tick (None at the first)."""

    def __init__(self, cpu_clock: Callable[[], float] = time.process_time,
                 wall_clock: Callable[[], float] = time.monotonic):
        self._cpu_clock = cpu_clock
        self._wall_clock = wall_clock
        self._last: tuple[float, float] | None = None

    def tick(self) -> float | None:
        cpu, wall = self._cpu_clock(), self._wall_clock()
        last, self._last = self._last, (cpu, wall)
        if last is None:
            return None
        return cpu_share_pct(cpu - last[0], wall - last[1])


@dataclass
class CpuBudget:
    """Periods over ``budget_pct``: ``observe(share)`` is True when an excursion starts (the share went
    over the budget after a period under it, or at the first period measured)."""

    budget_pct: float
    periods: int = 0
    over: int = 0
    excursions: int = 0
    _was_over: bool = False

    def observe(self, share_pct: float) -> bool:
        self.periods += 1
        is_over = share_pct > self.budget_pct
        self.over += is_over
        starts = is_over and not self._was_over
        self.excursions += starts
        self._was_over = is_over
        return starts
