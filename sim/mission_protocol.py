"""The vehicle's side of MAVLink's mission protocol: the mission it stores, upload, download, clear, the
current item.

Upload (a ground station writes a plan): MISSION_COUNT ``n`` → the vehicle asks for each item in turn
with MISSION_REQUEST_INT ``seq`` → MISSION_ITEM_INT (or MISSION_ITEM) ``seq`` → ... → MISSION_ACK
ACCEPTED after the last; a request not answered within ``retry_s`` of wall time is sent again, up to
``retries`` times, then the upload is abandoned (MISSION_ACK OPERATION_CANCELLED) and the old mission
kept. An item this vehicle does not fly (:func:`link.mission_items.item_problem`) ends the upload with
the matching MISSION_ACK error and a STATUSTEXT naming the item; the old mission is kept. ``n = 0``
clears the mission. The new mission replaces the old one whole, its current item is 0, and it is
numbered (:attr:`MissionStore.generation`) so that those who fly it can tell it changed.

Download: MISSION_REQUEST_LIST → MISSION_COUNT → MISSION_REQUEST_INT (answered with MISSION_ITEM_INT)
or MISSION_REQUEST (with MISSION_ITEM) per item → the reader's MISSION_ACK.
Clear: MISSION_CLEAR_ALL → MISSION_ACK ACCEPTED. MISSION_SET_CURRENT ``seq`` (and MAV_CMD_DO_SET_MISSION_
CURRENT) makes ``seq`` current; MISSION_CURRENT is sent at once and then streamed.

Geofence and rally plans (``mission_type`` 1, 2) are not kept: their lists are empty, an empty upload or
a clear of them is ACCEPTED, a non-empty one is refused (MAV_MISSION_UNSUPPORTED).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dualnav.link.contract import mavlink
from dualnav.link.mission_items import MissionItem, item_problem
from dualnav.terrain.terrain_map import GeodeticOrigin

__all__ = ["MissionStore", "Reply"]

MISSION = mavlink.MAV_MISSION_TYPE_MISSION


@dataclass
class Reply:
    """What :class:`MissionStore` wants sent: ``messages`` to the requester, ``texts`` to announce
    (``(severity, text)``), and whether the mission (or its current item) changed."""

    messages: list = field(default_factory=list)
    texts: list = field(default_factory=list)
    mission_changed: bool = False
    current_changed: bool = False


@dataclass
class _Upload:
    partner: tuple[int, int]
    count: int
    items: list
    asked_wall_s: float
    tries: int = 1


class MissionStore:
    """The vehicle's mission plan and the protocol that reads and writes it (module docstring)."""

    def __init__(self, origin: GeodeticOrigin, retry_s: float = 1.5, retries: int = 5):
        self.origin = origin
        self.retry_s = float(retry_s)
        self.retries = int(retries)
        self.items: list[MissionItem] = []
        self.current = 0
        self.generation = 0
        self._upload: _Upload | None = None

    def __len__(self) -> int:
        return len(self.items)

    def replace(self, items: list[MissionItem]) -> None:
        """A new plan (from a mission file or an upload): current item 0, a new generation."""
        self.items = [MissionItem(i, *_fields(item)[1:]) for i, item in enumerate(items)]
        self.current = 0
        self.generation += 1

    def current_item(self) -> MissionItem | None:
        return self.items[self.current] if 0 <= self.current < len(self.items) else None

    def advance(self) -> bool:
        """After the current item is reached: the next one becomes current; False if it was the last."""
        if self.current + 1 < len(self.items):
            self.current += 1
            return True
        self.current = len(self.items)
        return False

    # ------------------------------------------------------------------ messages

    def mission_current(self, mav):
        """MISSION_CURRENT: the current item and the number of items."""
        return mav.mission_current_encode(min(self.current, 65535), min(len(self.items), 65535), 0, 0)

    def handle(self, mav, msg, source: tuple[int, int], wall_s: float) -> Reply | None:
        """Act on a mission-protocol message from ``source``; None if ``msg`` is none of them."""
        kind = msg.get_type()
        mission_type = int(getattr(msg, "mission_type", MISSION))
        reply = Reply()
        if kind == "MISSION_COUNT":
            count = int(msg.count)
            if mission_type != MISSION:
                result = mavlink.MAV_MISSION_ACCEPTED if count == 0 else mavlink.MAV_MISSION_UNSUPPORTED
                reply.messages.append(mav.mission_ack_encode(*source, result, mission_type))
            elif count == 0:
                self._upload = None
                self.replace([])
                reply.mission_changed = True
                reply.texts.append((mavlink.MAV_SEVERITY_INFO, f"mission cleared by {source[0]}/{source[1]}"))
                reply.messages.append(mav.mission_ack_encode(*source, mavlink.MAV_MISSION_ACCEPTED, MISSION))
            else:
                self._upload = _Upload(source, count, [], wall_s)
                reply.messages.append(mav.mission_request_int_encode(*source, 0, MISSION))
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._receive_item(mav, msg, source, wall_s, mission_type, reply)
        elif kind == "MISSION_REQUEST_LIST":
            count = len(self.items) if mission_type == MISSION else 0
            reply.messages.append(mav.mission_count_encode(*source, count, mission_type))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            seq = int(msg.seq)
            if mission_type != MISSION or not 0 <= seq < len(self.items):
                reply.messages.append(mav.mission_ack_encode(*source, mavlink.MAV_MISSION_INVALID_SEQUENCE,
                                                             mission_type))
            else:
                item = self.items[seq]
                encode = item.encode_int if kind == "MISSION_REQUEST_INT" else item.encode_float
                reply.messages.append(encode(mav, source, current=seq == self.current))
        elif kind == "MISSION_CLEAR_ALL":
            if mission_type in (MISSION, mavlink.MAV_MISSION_TYPE_ALL):
                self._upload = None
                self.replace([])
                reply.mission_changed = True
                reply.texts.append((mavlink.MAV_SEVERITY_INFO, f"mission cleared by {source[0]}/{source[1]}"))
            reply.messages.append(mav.mission_ack_encode(*source, mavlink.MAV_MISSION_ACCEPTED, mission_type))
        elif kind == "MISSION_SET_CURRENT":
            if self.set_current(int(msg.seq)):
                reply.current_changed = True
            reply.messages.append(self.mission_current(mav))
        elif kind == "MISSION_ACK":
            pass  # the end of a download
        else:
            return None
        return reply

    def set_current(self, seq: int) -> bool:
        """Make item ``seq`` current; False (nothing changes) for a sequence number the mission lacks."""
        if not 0 <= seq < len(self.items):
            return False
        self.current = seq
        return True

    def _receive_item(self, mav, msg, source, wall_s, mission_type, reply: Reply) -> None:
        upload = self._upload
        if upload is None or source != upload.partner or mission_type != MISSION:
            reply.messages.append(mav.mission_ack_encode(*source, mavlink.MAV_MISSION_DENIED, mission_type))
            return
        expected = len(upload.items)
        if int(msg.seq) != expected:  # a repeat, or one ahead: ask for the one expected again
            if int(msg.seq) > expected:
                reply.messages.append(mav.mission_request_int_encode(*source, expected, MISSION))
            return
        item = MissionItem.decode(msg)
        problem = item_problem(item, self.origin)
        if problem is not None:
            self._upload = None
            result, text = problem
            reply.texts.append((mavlink.MAV_SEVERITY_WARNING, f"mission refused: {text}"))
            reply.messages.append(mav.mission_ack_encode(*source, result, MISSION))
            return
        upload.items.append(item)
        if len(upload.items) < upload.count:
            upload.asked_wall_s, upload.tries = wall_s, 1
            reply.messages.append(mav.mission_request_int_encode(*source, len(upload.items), MISSION))
            return
        self._upload = None
        self.replace(upload.items)
        reply.mission_changed = True
        reply.texts.append((mavlink.MAV_SEVERITY_INFO,
                            f"mission of {len(self.items)} items from {source[0]}/{source[1]} accepted"))
        reply.messages.append(mav.mission_ack_encode(*source, mavlink.MAV_MISSION_ACCEPTED, MISSION))

    def tick(self, mav, wall_s: float) -> tuple[tuple[int, int] | None, Reply]:
        """Retry an unanswered item request, or give the upload up: ``(partner, reply)``."""
        upload = self._upload
        reply = Reply()
        if upload is None or wall_s - upload.asked_wall_s < self.retry_s:
            return None, reply
        if upload.tries >= self.retries:
            self._upload = None
            reply.texts.append((mavlink.MAV_SEVERITY_WARNING,
                                f"mission upload abandoned: item {len(upload.items)} never came"))
            reply.messages.append(mav.mission_ack_encode(*upload.partner, mavlink.MAV_MISSION_OPERATION_CANCELLED,
                                                         MISSION))
            return upload.partner, reply
        upload.tries += 1
        upload.asked_wall_s = wall_s
        reply.messages.append(mav.mission_request_int_encode(*upload.partner, len(upload.items), MISSION))
        return upload.partner, reply


def _fields(item: MissionItem) -> tuple:
    return (item.seq, item.command, item.frame, item.param1, item.param2, item.param3, item.param4, item.lat_e7,
            item.lon_e7, item.alt_m, item.autocontinue)
