"""When the companion decides: every control period of *reading* time, once that instant's readings are in.

Control ticks fall at multiples of the control period ``Δ`` of the vehicle's clock, as the readings'
timestamps tell it (never the companion's wall clock, so a lockstep flight is the same at any speed). A
tick at ``t_k = kΔ`` is due when the newest reading reaches ``t_k``; it is decided once every stream that
sends a reading stamped ``t_k`` has delivered it, so the decision does not depend on how the datagrams
were batched or which sensor's reading came first, or, if one of them was lost, after ``wait_s`` of wall
time.

Which streams send a reading at ``t_k`` is learnt from the readings themselves, not from the vehicle's
configuration: a stream's period ``p`` is the smallest interval between its last ``history``
consecutive readings (a lost reading only lengthens one interval), and a stream whose newest reading
is at ``t_last < t_k`` is expected at ``t_k`` when ``t_k - t_last`` is within 1 ms per period of a whole
number of periods. A stream with fewer than two readings so far (at the first tick, or one not heard yet)
is expected at every tick: the first decision waits for both sensors.
"""

from __future__ import annotations

from collections import deque

__all__ = ["ControlTicker", "expected_at"]


def expected_at(t_ms: int, last_ms: int, period_ms: int | None) -> bool:
    """Is a reading of a stream whose newest reading is at ``last_ms`` and whose period is ``period_ms``
    expected at ``t_ms``? True when ``t_ms <= last_ms`` (it is in), when the period is unknown, and when
    ``|t - t_last - n p| <= n`` ms for ``n = round((t - t_last) / p) >= 1``."""
    if period_ms is None or t_ms <= last_ms:
        return True
    n = round((t_ms - last_ms) / period_ms)
    return n >= 1 and abs(t_ms - last_ms - n * period_ms) <= n


class ControlTicker:
    """``ticker.reading(stream, t_ms)`` for every reading the estimator used; ``ticker.due(t_ms, wall_s)``
    when the newest reading is at ``t_ms``; ``ticker.ticked(t_ms)`` once the tick was decided (module
    docstring)."""

    def __init__(self, period_ms: int, streams: tuple[str, ...] = ("altimeter", "velocity"), wait_s: float = 0.25,
                 history: int = 8):
        if period_ms <= 0:
            raise ValueError(f"control period must be > 0 ms (got {period_ms})")
        self.period_ms = int(period_ms)
        self.wait_s = float(wait_s)
        self.next_ms = 0
        #: wall time the tick due first waited (for its readings, or for the vehicle's mission); None: not waiting
        self.waiting_since: float | None = None
        self._stamps: dict[str, deque] = {name: deque(maxlen=history + 1) for name in streams}

    def reading(self, stream: str, t_ms: int) -> None:
        """A reading of ``stream`` stamped ``t_ms`` was used."""
        stamps = self._stamps[stream]
        if not stamps or t_ms > stamps[-1]:
            stamps.append(int(t_ms))

    def period_ms_of(self, stream: str) -> int | None:
        """The stream's period as its readings show it (None before two readings)."""
        stamps = self._stamps[stream]
        if len(stamps) < 2:
            return None
        return min(b - a for a, b in zip(list(stamps)[:-1], list(stamps)[1:]))

    def complete(self, t_ms: int) -> bool:
        """Has every stream expected at ``t_ms`` delivered its reading of ``t_ms``?"""
        for stream, stamps in self._stamps.items():
            last = stamps[-1] if stamps else -1
            if last < t_ms and expected_at(t_ms, last, self.period_ms_of(stream)):
                return False
        return True

    def wait(self, wall_s: float) -> None:
        """A due tick cannot be decided yet (e.g. the vehicle's mission is not known): start its wait clock."""
        if self.waiting_since is None:
            self.waiting_since = wall_s

    def due(self, t_ms: int, wall_s: float) -> bool:
        """Decide the tick now? (``t_ms``: the newest reading's stamp.)"""
        if t_ms < self.next_ms:
            return False
        if t_ms == self.next_ms and not self.complete(t_ms):
            self.wait(wall_s)
            assert self.waiting_since is not None  # wait() set it if it was not
            if wall_s - self.waiting_since < self.wait_s:
                return False
        return True

    def ticked(self, t_ms: int) -> None:
        """The tick due at ``t_ms`` was decided: the next falls at the next multiple of the period."""
        self.waiting_since = None
        self.next_ms = (t_ms // self.period_ms + 1) * self.period_ms

    def restart(self, t_ms: int) -> None:
        """After a resumption at ``t_ms``: the next tick is the one at or before it (decided at once)."""
        self.next_ms = (t_ms // self.period_ms) * self.period_ms
