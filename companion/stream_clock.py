"""The vehicle's clock as the companion sees it, anchored to the reading stream itself.

Every reading carries the vehicle's time (sim time). The companion refuses a reading not newer than the
last of its kind, so one reading stamped far in the future (a hostile sender with the vehicle's ids, or
a broken one) would make every genuine reading after it "stale" and stop the companion. The stream
itself says what the vehicle's clock is: readings come every 100 ms or so, each a little after the
last. :class:`StreamClock` admits a reading when its stamp is at most ``jump_ms`` ahead of the newest
admitted one, plus, in real time, what the vehicle's clock can have run since (``rate`` times the wall
time since then). A stamp further ahead is a *jump*: it is held, not used, and admitted only when the
stream confirms it, ``confirm`` readings in all stamped within ``window_ms`` after it, arriving within
``expire_s`` of wall time (as after a real gap in the telemetry, when the vehicle's clock did run on).
The readings that were held are counted (:attr:`StreamClock.held`); a single stray reading can never
raise the bar for the ones after it.

The first reading sets the clock (authenticating it is the signed link's job).
"""

from __future__ import annotations

__all__ = ["StreamClock"]


class StreamClock:
    """``clock.admit(stamp_ms, wall_s)``: may a reading stamped ``stamp_ms`` be used now? (Module docstring.)"""

    def __init__(self, jump_ms: int = 2000, confirm: int = 3, window_ms: int = 3000, expire_s: float = 5.0,
                 rate: float | None = None):
        self.jump_ms = int(jump_ms)
        self.confirm = int(confirm)
        self.window_ms = int(window_ms)
        self.expire_s = float(expire_s)
        self.rate = rate  # bound on the vehicle's sim seconds per wall second (real time); None: lockstep
        self.newest_ms: int | None = None
        self.held = 0  # readings held as unconfirmed jumps
        self.jumps = 0  # jumps the stream confirmed
        self._newest_wall_s = 0.0
        self._candidate_ms: int | None = None
        self._candidate_wall_s = 0.0
        self._candidate_count = 0

    def allowance_ms(self, wall_s: float) -> float:
        """How far ahead of the newest admitted stamp a reading may be at wall time ``wall_s``."""
        run = 0.0 if self.rate is None else max(0.0, wall_s - self._newest_wall_s) * self.rate * 1000.0
        return self.jump_ms + run

    def admit(self, stamp_ms: int, wall_s: float) -> bool:
        """True: use the reading (the clock moves to its stamp if it is newer); False: held as a jump."""
        if self.newest_ms is None or stamp_ms <= self.newest_ms + self.allowance_ms(wall_s):
            self._advance(stamp_ms, wall_s)
            return True
        candidate = self._candidate_ms
        fresh = candidate is not None and wall_s - self._candidate_wall_s <= self.expire_s
        if fresh and candidate is not None and candidate <= stamp_ms <= candidate + self.window_ms:
            self._candidate_count += 1
            if self._candidate_count >= self.confirm:
                self.jumps += 1
                self._candidate_ms = None
                self._advance(stamp_ms, wall_s)
                return True
        else:
            self._candidate_ms, self._candidate_wall_s, self._candidate_count = int(stamp_ms), wall_s, 1
        self.held += 1
        return False

    def _advance(self, stamp_ms: int, wall_s: float) -> None:
        if self.newest_ms is None or stamp_ms > self.newest_ms:
            self.newest_ms = int(stamp_ms)
            self._newest_wall_s = wall_s
