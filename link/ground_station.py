"""A small scripted ground station (pymavlink), for missions written in Python.

    from dualnav.link.ground_station import GroundStation

    with GroundStation("udpin:127.0.0.1:14550") as gcs:   # the port the sim's --gcs sends to
        gcs.wait_vehicle()
        gcs.wait_mode("Offboard")                          # the companion has control
        gcs.upload_mission([gcs.waypoint(lat, lon, alt) for lat, lon, alt in points])
        for seq in range(len(points)):
            gcs.wait_item_reached(seq)
        gcs.set_mode("Return")

It speaks to any vehicle that follows PX4's conventions (the sim's, or a real PX4): modes by their
ground-station names (:data:`link.flight_modes.FLIGHT_MODES`), the mission protocol with
MISSION_ITEM_INT, COMMAND_LONG with COMMAND_ACK. Every wait takes a timeout in seconds of wall time and
raises :class:`GroundStationError` naming what did not happen; what was heard is kept
(:attr:`GroundStation.texts`, :attr:`GroundStation.reached`, the latest message of each type).
"""

from __future__ import annotations

import logging
import time

from dualnav.link.contract import StatustextAssembler, mavlink
from dualnav.link.flight_modes import do_set_mode_params, flight_mode_name
from dualnav.link.mission_items import MissionItem
from pymavlink import mavutil  # after link.contract, which switches pymavlink to MAVLink 2

__all__ = ["GroundStation", "GroundStationError"]

log = logging.getLogger(__name__)


class GroundStationError(RuntimeError):
    """Something the script waited for did not happen (or the vehicle refused it)."""


class GroundStation:
    """A pymavlink connection as system 255, component 190 (MAV_COMP_ID_MISSIONPLANNER), to vehicle 1/1."""

    def __init__(self, url: str, vehicle: tuple[int, int] = (1, 1), system_id: int = 255, component_id: int = 190):
        self.conn = mavutil.mavlink_connection(url, source_system=system_id, source_component=component_id,
                                               dialect="common")
        self.vehicle = vehicle
        self.latest: dict[str, object] = {}
        self.texts: list[tuple[int, str]] = []  # (component, text) of every STATUSTEXT
        self.reached: list[int] = []  # MISSION_ITEM_REACHED sequence numbers, in order
        self.mode: str | None = None  # the vehicle's flight mode, from its HEARTBEAT
        self._assembler = StatustextAssembler()

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.conn.close()

    # ------------------------------------------------------------------ receiving

    def _note(self, msg) -> None:
        kind = msg.get_type()
        self.latest[kind] = msg
        if kind == "STATUSTEXT":
            text = self._assembler.add(msg)
            if text is not None:
                self.texts.append((msg.get_srcComponent(), text))
                log.info("%s: %s", "companion" if msg.get_srcComponent() == 191 else "vehicle", text)
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.vehicle:
            return
        if kind == "HEARTBEAT":
            self.mode = flight_mode_name(msg.custom_mode)
        elif kind == "MISSION_ITEM_REACHED":
            self.reached.append(int(msg.seq))
            log.info("mission item %d reached", msg.seq)

    def receive(self, timeout_s: float = 0.1):
        """One message (None after ``timeout_s``), noted."""
        msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if msg is not None and msg.get_type() != "BAD_DATA":
            self._note(msg)
            return msg
        return None

    def wait_for(self, predicate, timeout_s: float, what: str):
        """Receive until ``predicate(msg)`` is true of a message from the vehicle (returned)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            msg = self.receive(min(0.2, max(end - time.monotonic(), 0.01)))
            if msg is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == self.vehicle and predicate(msg):
                return msg
        raise GroundStationError(f"timed out after {timeout_s:g} s waiting for {what}")

    def wait_vehicle(self, timeout_s: float = 60.0) -> None:
        """The vehicle's first HEARTBEAT."""
        self.wait_for(lambda m: m.get_type() == "HEARTBEAT", timeout_s, "the vehicle's HEARTBEAT")

    def wait_mode(self, name: str, timeout_s: float = 60.0) -> None:
        """A HEARTBEAT in flight mode ``name`` ("Offboard", "Hold", "Mission", "Return", "Land")."""
        if self.mode == name:
            return
        self.wait_for(lambda m: m.get_type() == "HEARTBEAT" and flight_mode_name(m.custom_mode) == name, timeout_s,
                      f"flight mode {name}")

    def wait_item_reached(self, seq: int, timeout_s: float = 600.0) -> None:
        """MISSION_ITEM_REACHED of item ``seq`` (at once if it was already heard)."""
        if seq in self.reached:
            return
        self.wait_for(lambda m: m.get_type() == "MISSION_ITEM_REACHED" and int(m.seq) == seq, timeout_s,
                      f"MISSION_ITEM_REACHED {seq}")

    # ------------------------------------------------------------------ commands

    def command(self, command: int, *params: float, timeout_s: float = 5.0) -> int:
        """COMMAND_LONG; the MAV_RESULT of its COMMAND_ACK."""
        values = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(*self.vehicle, command, 0, *values)
        ack = self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s,
                            f"COMMAND_ACK of command {command}")
        return int(ack.result)

    def set_mode(self, name: str, timeout_s: float = 5.0) -> None:
        """MAV_CMD_DO_SET_MODE to the PX4 mode ``name``; raises if the vehicle refuses it."""
        result = self.command(mavlink.MAV_CMD_DO_SET_MODE, *do_set_mode_params(name), timeout_s=timeout_s)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise GroundStationError(f"the vehicle refused mode {name} (MAV_RESULT {result})")

    # ------------------------------------------------------------------ missions

    @staticmethod
    def waypoint(lat_deg: float, lon_deg: float, alt_m: float, acceptance_m: float = 0.0, hold_s: float = 0.0,
                 relative_alt: bool = False) -> MissionItem:
        """A NAV_WAYPOINT item (altitude above mean sea level, or above home with ``relative_alt``)."""
        frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if relative_alt else mavlink.MAV_FRAME_GLOBAL_INT
        return MissionItem(0, mavlink.MAV_CMD_NAV_WAYPOINT, frame, float(hold_s), float(acceptance_m), 0.0,
                           float("nan"), round(lat_deg * 1e7), round(lon_deg * 1e7), float(alt_m))

    def upload_mission(self, items: list[MissionItem], timeout_s: float = 10.0) -> None:
        """The mission protocol's upload: MISSION_COUNT, each MISSION_REQUEST_INT answered with its
        MISSION_ITEM_INT, until the vehicle's MISSION_ACK; raises unless it is ACCEPTED."""
        items = [MissionItem(seq, *(getattr(item, f) for f in ("command", "frame", "param1", "param2", "param3",
                                                                 "param4", "lat_e7", "lon_e7", "alt_m",
                                                                 "autocontinue")))
                 for seq, item in enumerate(items)]
        self.conn.mav.mission_count_send(*self.vehicle, len(items), mavlink.MAV_MISSION_TYPE_MISSION)
        while True:
            msg = self.wait_for(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"),
                                timeout_s, "the vehicle's mission requests")
            if msg.get_type() == "MISSION_ACK":
                if msg.type != mavlink.MAV_MISSION_ACCEPTED:
                    raise GroundStationError(f"the vehicle refused the mission (MAV_MISSION_RESULT {msg.type})")
                return
            item = items[int(msg.seq)]
            encode = item.encode_int if msg.get_type() == "MISSION_REQUEST_INT" else item.encode_float
            self.conn.mav.send(encode(self.conn.mav, self.vehicle))

    def download_mission(self, timeout_s: float = 10.0) -> list[MissionItem]:
        """The vehicle's mission: MISSION_REQUEST_LIST, then each item with MISSION_REQUEST_INT."""
        self.conn.mav.mission_request_list_send(*self.vehicle, mavlink.MAV_MISSION_TYPE_MISSION)
        count = self.wait_for(lambda m: m.get_type() == "MISSION_COUNT", timeout_s, "MISSION_COUNT").count
        items = []
        for seq in range(count):
            self.conn.mav.mission_request_int_send(*self.vehicle, seq, mavlink.MAV_MISSION_TYPE_MISSION)
            msg = self.wait_for(lambda m, seq=seq: m.get_type() == "MISSION_ITEM_INT" and m.seq == seq, timeout_s,
                                f"MISSION_ITEM_INT {seq}")
            items.append(MissionItem.decode(msg))
        self.conn.mav.mission_ack_send(*self.vehicle, mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_TYPE_MISSION)
        return items
