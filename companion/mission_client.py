"""The companion's copy of the vehicle's mission, downloaded as a real companion does it.

MISSION_REQUEST_LIST → the vehicle's MISSION_COUNT ``n`` → MISSION_REQUEST_INT ``0 … n-1`` one at a time,
each answered with MISSION_ITEM_INT → MISSION_ACK ACCEPTED: :attr:`MissionDownload.items` is then the
vehicle's mission. No I/O here: :meth:`MissionDownload.handle` and :meth:`MissionDownload.tick` return the
messages to send (as ``(kind, args)`` for :class:`companion.mavlink_io.CompanionLink`).

A request unanswered for ``retry_s`` of wall time is sent again; after ``retries`` tries the download is
given up (:attr:`MissionDownload.failed`: the vehicle keeps no missions, or cannot be reached), and the
companion flies the mission file's target. The copy is refreshed whenever the vehicle's MISSION_CURRENT
shows a plan it does not match (another item count, or its current item going back, which is what a new
upload does: it makes item 0 current; until the new copy is in, :attr:`MissionDownload.stale` says not to
follow the old one), and every ``refresh_s`` otherwise (MAVLink 2's ``mission_id``,
which would say so at once, is not in pymavlink's ``common`` yet).
"""

from __future__ import annotations

from dualnav.link.mission_items import MissionItem

__all__ = ["MissionDownload"]


class MissionDownload:
    """Downloads and refreshes the vehicle's mission (module docstring)."""

    def __init__(self, retry_s: float = 1.0, retries: int = 3, refresh_s: float = 10.0):
        self.retry_s = float(retry_s)
        self.retries = int(retries)
        self.refresh_s = float(refresh_s)
        self.items: list[MissionItem] | None = None  # None until a download completed
        self.version = 0  # bumped each time a completed download differs from the copy
        self.failed = False
        self.stale = False  # MISSION_CURRENT showed a plan other than the copy; a download is under way
        self.vehicle_current: int | None = None
        self._count: int | None = None
        self._received: list[MissionItem] = []
        self._busy = False
        self._asked_wall_s = 0.0
        self._tries = 0
        self._done_wall_s: float | None = None
        self._seen_seq = -1
        self._current_in_download: int | None = None

    @property
    def known(self) -> bool:
        """A copy is there (or the vehicle has been given up on): the companion may fly."""
        return self.items is not None or self.failed

    def start(self, wall_s: float) -> list:
        """Begin a download now (unless one is under way)."""
        if self._busy:
            return []
        self._busy, self._count, self._received, self._current_in_download = True, None, [], None
        self._asked_wall_s, self._tries = wall_s, 1
        return [("mission_request_list", ())]

    def _request_next(self, wall_s: float) -> list:
        self._asked_wall_s, self._tries = wall_s, 1
        return [("mission_request_int", (len(self._received),))]

    def handle(self, msg, wall_s: float) -> list:
        """A mission message from the vehicle: what to send in answer."""
        kind = msg.get_type()
        if kind == "MISSION_CURRENT":
            self.vehicle_current = int(msg.seq)
            mismatch = self.items is not None and (int(msg.total) != len(self.items) or int(msg.seq) < self._seen_seq)
            self._seen_seq = int(msg.seq)
            if mismatch:
                self.stale = True  # the vehicle's plan is not the copy: do not follow the copy until refreshed
                return self.start(wall_s)
            return []
        if not self._busy or int(getattr(msg, "mission_type", 0)) != 0:
            return []
        if kind == "MISSION_COUNT" and self._count is None:
            self._count = int(msg.count)
            if self._count == 0:
                return self._finish(wall_s)
            return self._request_next(wall_s)
        if kind == "MISSION_ITEM_INT" and self._count is not None and int(msg.seq) == len(self._received):
            self._received.append(MissionItem.decode(msg))
            if int(msg.current):  # the vehicle marks its current item: no need to wait for MISSION_CURRENT
                self._current_in_download = int(msg.seq)
            if len(self._received) == self._count:
                return self._finish(wall_s)
            return self._request_next(wall_s)
        return []

    def _finish(self, wall_s: float) -> list:
        self._busy = False
        self.stale = False
        if self._current_in_download is not None:
            self.vehicle_current = self._current_in_download
        self._done_wall_s = wall_s
        self.failed = False
        if self.items != self._received:
            self.items = list(self._received)
            self.version += 1
            self._seen_seq = -1
        return [("mission_ack", ())] if self._count else []

    def tick(self, wall_s: float) -> list:
        """Retry an unanswered request, give up after ``retries``, refresh every ``refresh_s``."""
        if not self._busy:
            if self._done_wall_s is not None and wall_s - self._done_wall_s >= self.refresh_s:
                return self.start(wall_s)
            return []
        if wall_s - self._asked_wall_s < self.retry_s:
            return []
        if self._tries >= self.retries:
            self._busy = False
            self._done_wall_s = wall_s
            if self.items is None:
                self.failed = True
            return []
        self._tries += 1
        self._asked_wall_s = wall_s
        if self._count is None:
            return [("mission_request_list", ())]
        return [("mission_request_int", (len(self._received),))]
