"""Mission items as both sides read them: the MAVLink mission item, where it is in the map's NED frame,
and what this project flies of it.

A mission item travels as MISSION_ITEM_INT (``x, y`` latitude and longitude in 1e-7 degrees, ``z`` the
altitude in metres) or the older MISSION_ITEM (``x, y`` in degrees). Positions are converted to the
local NED frame of the map with its geodetic origin ``(φ0, λ0, h0)`` (:mod:`terrain.terrain_map`, an
equirectangular projection): ``n = M(φ0)(φ - φ0)``, ``e = N(φ0) cos φ0 (λ - λ0)``, and the down
coordinate from the altitude by the item's frame: ``d = h0 - z`` (``MAV_FRAME_GLOBAL``/``_INT``, metres
above mean sea level, the map's datum) or ``d = d_home - z`` (``MAV_FRAME_GLOBAL_RELATIVE_ALT``/``_INT``,
metres above home). Latitude and longitude 0 in a NAV_LAND means "here".

Commands flown: ``NAV_WAYPOINT`` (16: ``param1`` hold time s, ``param2`` acceptance radius m, 0 for the
default), ``NAV_LOITER_TIME`` (19: ``param1`` loiter time s), ``NAV_LAND`` (21) and
``NAV_RETURN_TO_LAUNCH`` (20). Anything else is refused at upload (:func:`item_problem`), with the
reason, rather than skipped in flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dualnav.link.contract import mavlink
from dualnav.terrain.terrain_map import GeodeticOrigin, geodetic_to_local, local_to_geodetic

__all__ = ["MissionItem", "FLOWN_COMMANDS", "GLOBAL_FRAMES", "RELATIVE_FRAMES", "item_problem", "COMMAND_NAMES"]

FLOWN_COMMANDS = frozenset({mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_TIME, mavlink.MAV_CMD_NAV_LAND,
                            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH})
COMMAND_NAMES = {mavlink.MAV_CMD_NAV_WAYPOINT: "waypoint", mavlink.MAV_CMD_NAV_LOITER_TIME: "loiter",
                 mavlink.MAV_CMD_NAV_LAND: "land", mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: "return"}
#: Frames with altitude above mean sea level, and above home.
GLOBAL_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT})
RELATIVE_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})


@dataclass(frozen=True, eq=False)
class MissionItem:
    """One mission item, as MISSION_ITEM_INT carries it (``lat_e7, lon_e7`` in 1e-7 degrees). Two items are
    equal when every field is, NaN (an unused parameter, as PX4's yaw "keep") equal to NaN."""

    seq: int
    command: int
    frame: int
    param1: float
    param2: float
    param3: float
    param4: float
    lat_e7: int
    lon_e7: int
    alt_m: float
    autocontinue: int = 1

    def _key(self) -> tuple:
        return tuple(None if isinstance(v, float) and math.isnan(v) else v for v in (
            self.seq, self.command, self.frame, self.param1, self.param2, self.param3, self.param4, self.lat_e7,
            self.lon_e7, self.alt_m, self.autocontinue))

    def __eq__(self, other) -> bool:
        return isinstance(other, MissionItem) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    @classmethod
    def decode(cls, msg) -> MissionItem:
        """From MISSION_ITEM_INT, or MISSION_ITEM (degrees, rounded to 1e-7)."""
        if msg.get_type() == "MISSION_ITEM":
            lat = round(float(msg.x) * 1e7) if math.isfinite(msg.x) else 0
            lon = round(float(msg.y) * 1e7) if math.isfinite(msg.y) else 0
            frame = {mavlink.MAV_FRAME_GLOBAL: mavlink.MAV_FRAME_GLOBAL_INT,
                     mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT: mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}.get(
                int(msg.frame), int(msg.frame))
        else:
            lat, lon, frame = int(msg.x), int(msg.y), int(msg.frame)
        return cls(int(msg.seq), int(msg.command), frame, float(msg.param1), float(msg.param2), float(msg.param3),
                   float(msg.param4), lat, lon, float(msg.z), int(msg.autocontinue))

    @classmethod
    def at_ned(cls, seq: int, command: int, position_ned, origin: GeodeticOrigin, param1: float = 0.0,
               param2: float = 0.0) -> MissionItem:
        """An item at a local NED point, in ``MAV_FRAME_GLOBAL_INT`` (altitude above mean sea level)."""
        lat, lon = local_to_geodetic(float(position_ned[0]), float(position_ned[1]), origin)
        return cls(seq, command, mavlink.MAV_FRAME_GLOBAL_INT, float(param1), float(param2), 0.0, math.nan,
                   round(float(lat) * 1e7), round(float(lon) * 1e7), origin.alt_m - float(position_ned[2]))

    def encode_int(self, mav, target: tuple[int, int], current: bool = False):
        """MISSION_ITEM_INT to ``target``."""
        return mav.mission_item_int_encode(target[0], target[1], self.seq, self.frame, self.command, int(current),
                                           self.autocontinue, self.param1, self.param2, self.param3, self.param4,
                                           self.lat_e7, self.lon_e7, self.alt_m, mavlink.MAV_MISSION_TYPE_MISSION)

    def encode_float(self, mav, target: tuple[int, int], current: bool = False):
        """MISSION_ITEM (degrees; the older request MISSION_REQUEST is answered with it)."""
        frame = {mavlink.MAV_FRAME_GLOBAL_INT: mavlink.MAV_FRAME_GLOBAL,
                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT}.get(self.frame,
                                                                                                    self.frame)
        return mav.mission_item_encode(target[0], target[1], self.seq, frame, self.command, int(current),
                                       self.autocontinue, self.param1, self.param2, self.param3, self.param4,
                                       self.lat_e7 / 1e7, self.lon_e7 / 1e7, self.alt_m,
                                       mavlink.MAV_MISSION_TYPE_MISSION)

    @property
    def name(self) -> str:
        return COMMAND_NAMES.get(self.command, f"command {self.command}")

    @property
    def has_position(self) -> bool:
        """False for NAV_RETURN_TO_LAUNCH, and for a NAV_LAND at latitude and longitude 0 ("here")."""
        if self.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return False
        return not (self.command == mavlink.MAV_CMD_NAV_LAND and self.lat_e7 == 0 and self.lon_e7 == 0)

    def ned(self, origin: GeodeticOrigin, home_down_m: float) -> np.ndarray:
        """``(n, e, d)`` in the map's frame (module docstring); ``d`` from the frame's altitude reference."""
        north, east = geodetic_to_local(self.lat_e7 / 1e7, self.lon_e7 / 1e7, origin)
        down = origin.alt_m - self.alt_m if self.frame in GLOBAL_FRAMES else home_down_m - self.alt_m
        return np.array([float(north), float(east), float(down)])

    def acceptance_radius_m(self, default_m: float) -> float:
        """NAV_WAYPOINT's ``param2`` when positive, else ``default_m``."""
        if self.command == mavlink.MAV_CMD_NAV_WAYPOINT and math.isfinite(self.param2) and self.param2 > 0:
            return float(self.param2)
        return float(default_m)

    def hold_time_s(self) -> float:
        """How long to stay at the item once there: NAV_WAYPOINT's or NAV_LOITER_TIME's ``param1`` (s)."""
        if self.command in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_TIME):
            return max(0.0, float(self.param1)) if math.isfinite(self.param1) else 0.0
        return 0.0


def item_problem(item: MissionItem, origin: GeodeticOrigin, extent_m: float = 1e6) -> tuple[int, str] | None:
    """Why the vehicle refuses ``item`` at upload, as ``(MAV_MISSION_RESULT, text)``; None: it is flown."""
    if item.command not in FLOWN_COMMANDS:
        return mavlink.MAV_MISSION_UNSUPPORTED, f"item {item.seq}: command {item.command} is not one this vehicle flies"
    if not item.has_position:
        return None
    if item.frame not in GLOBAL_FRAMES | RELATIVE_FRAMES:
        return (mavlink.MAV_MISSION_UNSUPPORTED_FRAME,
                f"item {item.seq}: frame {item.frame} (use GLOBAL or RELATIVE_ALT)")
    if not (-900_000_000 <= item.lat_e7 <= 900_000_000):
        return mavlink.MAV_MISSION_INVALID_PARAM5_X, f"item {item.seq}: latitude {item.lat_e7 / 1e7} out of range"
    if not (-1_800_000_000 <= item.lon_e7 <= 1_800_000_000):
        return mavlink.MAV_MISSION_INVALID_PARAM6_Y, f"item {item.seq}: longitude {item.lon_e7 / 1e7} out of range"
    if not math.isfinite(item.alt_m):
        return mavlink.MAV_MISSION_INVALID_PARAM7, f"item {item.seq}: altitude is not finite"
    north, east = geodetic_to_local(item.lat_e7 / 1e7, item.lon_e7 / 1e7, origin)
    if math.hypot(float(north), float(east)) > extent_m:
        return (mavlink.MAV_MISSION_INVALID_PARAM5_X,
                f"item {item.seq}: {math.hypot(float(north), float(east)) / 1000:.0f} km from the map origin")
    return None
