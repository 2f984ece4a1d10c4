"""The vehicle's MAVLink behaviour (system 1, component 1): a PX4, as ground stations and companions see one.

To the companion link and the GCS output: HEARTBEAT (1 Hz of sim time and at every mode change; as
PX4's, ``MAV_AUTOPILOT_PX4`` with its ``custom_mode`` encoding of Hold, Offboard, Return and Land,
:mod:`link.flight_modes`; ``base_mode`` armed until disarmed; ``system_status`` ACTIVE, CRITICAL in a
failsafe, STANDBY on the ground, EMERGENCY after a crash), ALTITUDE (``bottom_clearance``, -1 = no
measurement), POSITION_TARGET_LOCAL_NED (echo of the acceleration in force), STATUSTEXT (events, in
MAVLink 2 chunks). To the companion: the velocity reading as LOCAL_POSITION_NED (position unknown).
To the GCS output only: the timed streams of :mod:`sim.telemetry` (SYS_STATUS, EXTENDED_SYS_STATE,
LOCAL_POSITION_NED and GLOBAL_POSITION_INT with the companion's fix, HOME_POSITION, ATTITUDE, and the
SITL truth in HIL_STATE_QUATERNION), DISTANCE_SENSOR, and the companion's ODOMETRY, NAMED_VALUE_FLOAT and
STATUSTEXT forwarded (not its HEARTBEAT: :meth:`VehicleProtocol.handle_link`).

Answers: TIMESYNC; the parameter protocol (:mod:`sim.parameters`); MISSION_REQUEST_LIST; COMMAND_LONG
and COMMAND_INT with exactly one COMMAND_ACK (:meth:`VehicleProtocol._command`: modes, arming,
REQUEST_MESSAGE, message intervals), SET_MODE.

Modes (:mod:`sim.autopilot`): the vehicle starts in Hold; the companion gets Offboard by streaming
setpoints and then asking (MAV_CMD_DO_SET_MODE); a ground station's Hold, Return or Land takes control
away from it at once. SET_POSITION_TARGET_LOCAL_NED is accepted only from the configured companion ids,
addressed to this vehicle, in ``MAV_FRAME_LOCAL_NED`` with ``type_mask = 3135`` (acceleration only),
finite accelerations, and a stamp anchored to the vehicle's clock (not after now plus
:data:`SETPOINT_FUTURE_TOLERANCE_MS`, not before ``FS_SP_TIMEOUT`` ago, not before the setpoint in
force); anything else is rejected with a (rate-limited) STATUSTEXT and counted, and the vehicle keeps
flying on what it had.

Every MAVLink timestamp is sim time since the start of the flight.
"""

from __future__ import annotations

import functools
import logging
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dualnav.link.contract import (ACCEL_ONLY_TYPE_MASK, AccelerationSetpoint, AltimeterReading, Diagnostic,
                                    EstimateOdometry, VEHICLE_STATUSTEXT_IDS, StatustextAssembler, VelocityReading,
                                    float32_field, mavlink, next_statustext_id, statustext_chunks, text_field,
                                    uint_field)
from dualnav.link.flight_modes import FLIGHT_MODES, flight_mode_name, heartbeat_base_mode, px4_custom_mode
from dualnav.link.mission_items import MissionItem
from dualnav.sim.autopilot import COMPANION_LOST, HOLD, LAND, MISSION, OFFBOARD, RETURN, SETPOINT_LOSS, Autopilot
from dualnav.sim.mission_protocol import MissionStore
from dualnav.sim.mavlink_endpoint import UdpEndpoint, parse_datagram
from dualnav.sim.parameters import Parameter, ParameterTable
from dualnav.sim.telemetry import TelemetryStreams
from dualnav.terrain.terrain_map import GeodeticOrigin, geodetic_to_local, local_to_geodetic

__all__ = ["VehicleProtocol", "CompanionView", "SetpointTap", "OBSERVER_MSGIDS", "ACCEL_ONLY_TYPE_MASK",
           "VEHICLE_PARAMS"]

log = logging.getLogger(__name__)


@dataclass
class CompanionView:
    """What the vehicle side has heard from the companion (for lockstep, progress and the summary)."""

    heartbeat_wall_s: float | None = None
    heartbeat_count: int = 0
    #: heartbeats whose ``system_status`` is not MAV_STATE_BOOT (a booting companion heart-beats while it builds)
    ready_count: int = 0
    system_status: int | None = None
    texts: list = field(default_factory=list)  # (wall_s, text) of the companion's STATUSTEXTs
    last_setpoint_stamp_ms: int = -1
    answered_stamp_ms: int = -1  # newest stamp of a setpoint from the companion, flown or too old to fly
    in_target: bool = False  # arrived at the last target: the flight ends
    in_target_stamp_ms: int = -1
    leg: int | None = None  # the mission item the companion flies (its "leg" diagnostic)
    estimates: list = field(default_factory=list)  # (t_s, mean (6,), cov (6,6))
    diagnostics: dict = field(default_factory=dict)  # latest NAMED_VALUE_FLOAT by name
    diagnostics_log: list = field(default_factory=list)  # (t_s, name, value)


def odometry_to_arrays(msg) -> tuple[float, np.ndarray, np.ndarray]:
    """ODOMETRY (331) -> ``(t_s, mean (6,), cov (6,6))`` (:class:`link.contract.EstimateOdometry`)."""
    estimate = EstimateOdometry.decode(msg)
    return estimate.time_s, estimate.mean, estimate.cov


class SetpointTap:
    """Watches the datagrams from the companion as they arrive, before the fault layer: the newest
    setpoint stamp the companion has *sent* (``stamp_ms``), whatever the link then does to it.

    Lockstep waits on this, so that the sim waits for the companion's computation but never for a
    packet the fault layer has dropped or is still delaying. It has its own parser (and, with
    signing, its own signature check), so it accepts exactly what the vehicle would.
    """

    def __init__(self, companion_ids: tuple[int, int], setup_signing=None):
        self.companion_ids = companion_ids
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True
        if setup_signing is not None:
            setup_signing(self.mav)
        self.stamp_ms = -1

    def __call__(self, data: bytes) -> None:
        for msg in parse_datagram(self.mav, data).messages:
            if (msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                    and (msg.get_srcSystem(), msg.get_srcComponent()) == self.companion_ids):
                self.stamp_ms = max(self.stamp_ms, int(msg.time_boot_ms))


#: The PX4 flight mode (:mod:`link.flight_modes`) the HEARTBEAT shows for each autopilot mode: the two
#: failsafe holds are PX4's Hold (the STATUSTEXT says which, and ``system_status`` is CRITICAL).
PX4_MODE_OF = {OFFBOARD: "Offboard", SETPOINT_LOSS: "Hold", COMPANION_LOST: "Hold", LAND: "Land", HOLD: "Hold",
               RETURN: "Return", MISSION: "Mission"}
#: The autopilot mode a MAV_CMD_DO_SET_MODE (or SET_MODE) of a PX4 mode asks for.
MODE_OF_PX4 = {"Offboard": OFFBOARD, "Hold": HOLD, "Return": RETURN, "Land": LAND, "Mission": MISSION}
#: The mission-protocol messages (:mod:`sim.mission_protocol`).
MISSION_MESSAGES = frozenset({"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST",
                              "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
                              "MISSION_ACK"})
#: How far (ms) a setpoint's stamp may be ahead of the vehicle's clock (one 100 ms frame; it answers a
#: reading the vehicle sent, so in the contract it never is).
SETPOINT_FUTURE_TOLERANCE_MS = 100
#: A mission item counts as reached within this height of it (m) and its acceptance radius horizontally.
MISSION_VERTICAL_ACCEPTANCE_M = 10.0
#: The geodetic origin of the NED frame when the flight gives none (unit tests).
DEFAULT_ORIGIN = GeodeticOrigin(45.0, 6.0, 0.0)
#: PX4's magic ``param2`` of MAV_CMD_COMPONENT_ARM_DISARM: force (disarm in the air, i.e. kill the motors).
FORCE_ARM_DISARM = 21196

#: Unsigned requests the vehicle answers on the GCS output when signing is on (they change nothing):
#: HEARTBEAT, TIMESYNC, PARAM_REQUEST_READ, PARAM_REQUEST_LIST, MISSION_REQUEST_LIST.
OBSERVER_MSGIDS = frozenset({0, 111, 20, 21, 43})

#: The parameters a ground station sees, in index order (:func:`vehicle_parameters`).
VEHICLE_PARAMS = ("FS_SP_TIMEOUT", "FS_HB_TIMEOUT", "FS_LAND_AFTER", "COM_DISARM_LAND", "U_MAX", "DAMPING_C")


GRAVITY_M_S2 = 9.80665


def tilt_for_acceleration(u_ned: np.ndarray, g: float = GRAVITY_M_S2) -> tuple[float, float]:
    """``(roll, pitch)`` (rad) a multirotor facing north holds to produce the acceleration ``u`` (NED): its
    thrust is along ``f = u - g e_d``, so ``pitch = -atan2(f_n, -f_d)``, ``roll = atan2(f_e, sqrt(f_n² + f_d²))``.
    (The SITL's JSBSim body does not rotate; ATTITUDE shows this, so a ground station's horizon moves.)"""
    f = np.asarray(u_ned, dtype=float) - np.array([0.0, 0.0, g])
    return float(np.arctan2(f[1], np.hypot(f[0], f[2]))), float(-np.arctan2(f[0], -f[2]))


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """``(w, x, y, z)`` of the ZYX Euler angles (MAVLink's attitude quaternion convention)."""
    cr, sr, cp, sp, cy, sy = (f(a / 2) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def _int32(value: int) -> int:
    return max(-2**31, min(2**31 - 1, int(value)))


def _int16(value: int) -> int:
    return max(-2**15, min(2**15 - 1, int(value)))


def _uint16(value: int) -> int:
    return max(0, min(2**16 - 1, int(value)))


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("dualnav")
    except PackageNotFoundError:
        return "0.0.0"


def vehicle_parameters(autopilot: Autopilot, damping_c: float, vehicle: VehicleProtocol) -> ParameterTable:
    """The parameter table of :mod:`sim.parameters`: the failsafe timings set the autopilot's own
    attributes, so a PARAM_SET takes effect at the next frame; ``U_MAX`` and ``DAMPING_C`` are read-only."""
    ap = autopilot

    def set_land_after(value: float) -> None:
        ap.land_on_companion_loss = value >= 0
        if value >= 0:
            ap.land_after_s = value

    table = ParameterTable([
        Parameter("FS_SP_TIMEOUT", lambda: ap.setpoint_timeout_s, lambda v: setattr(ap, "setpoint_timeout_s", v),
                  0.1, 60.0),
        Parameter("FS_HB_TIMEOUT", lambda: ap.heartbeat_timeout_s, lambda v: setattr(ap, "heartbeat_timeout_s", v),
                  0.5, 300.0),
        Parameter("FS_LAND_AFTER", lambda: ap.land_after_s if ap.land_on_companion_loss else -1.0, set_land_after,
                  0.0, 3600.0, also=(-1.0,)),
        Parameter("COM_DISARM_LAND", lambda: vehicle.disarm_after_landing_s,
                  lambda v: setattr(vehicle, "disarm_after_landing_s", v), 0.0, 3600.0, also=(-1.0,)),
        Parameter("U_MAX", lambda: ap.u_max),
        Parameter("DAMPING_C", lambda: float(damping_c)),
    ])
    assert tuple(table.names()) == VEHICLE_PARAMS
    return table


class VehicleProtocol:
    """Handles the vehicle side of the link and of the optional GCS output."""

    def __init__(self, link: UdpEndpoint, autopilot: Autopilot, companion_ids: tuple[int, int],
                 vehicle_ids: tuple[int, int], damping_c: float, gcs: UdpEndpoint | None = None,
                 origin: GeodeticOrigin = DEFAULT_ORIGIN):
        self.link = link
        self.gcs = gcs
        self.origin = origin
        self.autopilot = autopilot
        self.companion_ids = companion_ids
        self.vehicle_ids = vehicle_ids
        self.damping_c = damping_c
        self.companion = CompanionView()
        self.mission = MissionStore(origin)
        self.items_reached: list[tuple[float, int]] = []  # (t_s, seq) of every MISSION_ITEM_REACHED
        self._item_reached_at: float | None = None
        self.rejections: Counter[str] = Counter()
        #: messages with the companion's ids from a second endpoint while the bound one was alive, by sender
        #: ("address:port") and type: who the stray or hostile sender is (:attr:`foreign_endpoint` sums them)
        self.foreign_senders: dict[str, Counter[str]] = {}
        self.companion_endpoint: tuple[str, int] | None = None  # the bound companion's address
        self._companion_seen_s: float | None = None  # sim time of its last accepted setpoint or heartbeat
        self._companion_seen_wall_s = 0.0  # ... and its wall time (the sim clock stands still before the flight)
        self.statustexts: list[tuple[float, str]] = []
        self.crashed = False
        self.landed = False
        self.armed = True  # the flight starts in the air
        #: PX4's COM_DISARM_LAND: disarm this long after touching down (-1: only when told); the flight ends then
        self.disarm_after_landing_s = 2.0
        self._signature_reported: dict[tuple[str, str, str], int] = {}
        self._statustext_id = 0
        self._companion_texts = StatustextAssembler()
        self.parameters = vehicle_parameters(autopilot, damping_c, self)
        self.streams = TelemetryStreams()
        self._altimeter_ok = False
        self._t_s = 0.0
        self._truth: np.ndarray | None = None
        self._velocity: VelocityReading | None = None
        self._u_in_force = np.zeros(3)

    # ------------------------------------------------------------------ sending

    def _both(self, msg, stamp_ms: int | None = None) -> None:
        self.link.send(msg, stamp_ms)
        if self.gcs is not None:
            self.gcs.send(msg)

    def send_heartbeat(self) -> None:
        """HEARTBEAT as PX4 sends it (``MAV_AUTOPILOT_PX4``): ``custom_mode`` the PX4 mode of the autopilot's
        (:data:`PX4_MODE_OF`), ``base_mode`` with the armed flag until disarmed (or crashed); ``system_status``
        ACTIVE, CRITICAL in a failsafe, EMERGENCY after a crash, STANDBY once landed. With a mission, also
        MISSION_CURRENT (the item flown; the companion follows it)."""
        self._both(self._heartbeat_message())
        if len(self.mission):
            self._both(self.mission.mission_current(self.link.mav))
            home = self._stream_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION)
            if home is not None:  # relative-altitude items are measured from it
                self.link.send(home)

    # ------------------------------------------------------------------ the mission

    def load_mission(self, items: list[MissionItem]) -> None:
        """The mission the flight starts with (the mission file's ``[[waypoints]]``)."""
        self.mission.replace(items)

    def _mission_reply(self, t_s: float, from_gcs: bool, reply) -> None:
        for message in reply.messages:
            self._reply(from_gcs, message)
        for severity, text in reply.texts:
            self.send_statustext(t_s, text, severity)
        if reply.mission_changed or reply.current_changed:
            self._item_reached_at = None
            self._both(self.mission.mission_current(self.link.mav))
            if reply.mission_changed and self.autopilot.mode == MISSION and not len(self.mission):
                self._request_mode(t_s, self.vehicle_ids, HOLD)

    def mission_tick(self, wall_s: float) -> None:
        """Retransmit an unanswered item request of an upload in progress (wall time)."""
        partner, reply = self.mission.tick(self.link.mav, wall_s)
        if partner is None:
            return
        from_gcs = partner != self.companion_ids
        self._mission_reply(self._t_s, from_gcs, reply)

    def _reach_item(self, t_s: float, item: MissionItem) -> None:
        """MISSION_ITEM_REACHED of ``item`` (to both outputs), announced."""
        self.items_reached.append((t_s, item.seq))
        self._both(self.link.mav.mission_item_reached_encode(item.seq))
        self.send_statustext(t_s, f"mission: item {item.seq} ({item.name}) reached")

    def _next_item(self, t_s: float) -> None:
        self._item_reached_at = None
        more = self.mission.advance()
        self._both(self.mission.mission_current(self.link.mav))
        if not more:
            self.send_statustext(t_s, "mission complete")
            if self.autopilot.mode == MISSION:
                self._request_mode(t_s, self.vehicle_ids, HOLD)

    def _fly_mission_offboard(self, t_s: float, item: MissionItem) -> None:
        """In Offboard the companion flies the items (each a leg to its target set, :mod:`companion.service`)
        and says when it arrives (:meth:`_companion_arrived`); the vehicle counts the hold time, then makes
        the next item current. A return item hands over to Return, a land-here item to Land."""
        if item.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._reach_item(t_s, item)
            self._next_item(t_s)
            self._request_mode(t_s, self.vehicle_ids, RETURN)
        elif not item.has_position:
            self._reach_item(t_s, item)
            self._request_mode(t_s, self.vehicle_ids, LAND)
        elif self._item_reached_at is not None and item.command != mavlink.MAV_CMD_NAV_LAND:
            if t_s - self._item_reached_at >= item.hold_time_s() - 1e-9:
                last = item.seq == len(self.mission) - 1
                self._next_item(t_s)
                if last:
                    self.companion.in_target = True
                    self.companion.in_target_stamp_ms = max(self.companion.in_target_stamp_ms, round(t_s * 1000))

    def _companion_arrived(self, t_s: float, stamp_ms: int) -> None:
        """The companion's ``in_target``: without a mission item to fly, the flight's end; in Offboard with
        one, the item the companion flies (its ``leg``) is reached if it is the current one, and the flight
        ends after the last."""
        item = self.mission.current_item()
        if item is None:
            self.companion.in_target = True
            self.companion.in_target_stamp_ms = max(self.companion.in_target_stamp_ms, stamp_ms)
            return
        if self.autopilot.mode != OFFBOARD or self.companion.leg != item.seq or self._item_reached_at is not None:
            return
        self._item_reached_at = t_s
        self._reach_item(t_s, item)
        if item.command == mavlink.MAV_CMD_NAV_LAND:
            self._request_mode(t_s, self.vehicle_ids, LAND)
        elif item.seq == len(self.mission) - 1 and item.hold_time_s() == 0:
            self._next_item(t_s)
            self.companion.in_target = True
            self.companion.in_target_stamp_ms = max(self.companion.in_target_stamp_ms, stamp_ms)

    def fly_mission(self, t_s: float) -> None:
        """In MISSION mode, before the autopilot decides: give it the current item's goal, and when the
        position estimate is there (its acceptance radius horizontally, :data:`MISSION_VERTICAL_ACCEPTANCE_M`
        vertically) send MISSION_ITEM_REACHED, hold for the item's time, then make the next item current.
        A NAV_LAND item lands there, NAV_RETURN_TO_LAUNCH returns home; after the last item the vehicle holds."""
        item = self.mission.current_item()
        if self.autopilot.mode == OFFBOARD and item is not None:
            self._fly_mission_offboard(t_s, item)
            return
        if self.autopilot.mode != MISSION:
            return
        if item is None:
            self.autopilot.mission_goal = None
            return
        if item.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._reach_item(t_s, item)
            self._request_mode(t_s, self.vehicle_ids, RETURN)
            self._next_item(t_s)
            return
        if not item.has_position:  # NAV_LAND "here"
            self._reach_item(t_s, item)
            self._request_mode(t_s, self.vehicle_ids, LAND)
            return
        home_d = self._home_down_m()
        goal = item.ned(self.origin, home_d)
        self.autopilot.mission_goal = goal
        if self._item_reached_at is None:
            estimate = self._estimate_at(t_s)
            if estimate is None:
                return
            there = (np.hypot(*(estimate[:2] - goal[:2]))
                     <= item.acceptance_radius_m(self.autopilot.acceptance_radius_m)
                     and abs(estimate[2] - goal[2]) <= MISSION_VERTICAL_ACCEPTANCE_M)
            if not there:
                return
            self._item_reached_at = t_s
            self._reach_item(t_s, item)
            if item.command == mavlink.MAV_CMD_NAV_LAND:
                self._request_mode(t_s, self.vehicle_ids, LAND)
                return
        if t_s - self._item_reached_at >= item.hold_time_s() - 1e-9:
            self._next_item(t_s)

    def send_statustext(self, t_s: float, text: str, severity: int = mavlink.MAV_SEVERITY_INFO,
                        only_to_gcs: bool = False) -> None:
        """STATUSTEXT, in MAVLink 2 chunks when longer than 50 characters (:func:`link.contract.statustext_chunks`);
        ``only_to_gcs``: an answer to the ground station, not sent to the companion."""
        self.statustexts.append((t_s, text))
        log.info("t=%7.1f s  %s", t_s, text)
        self._statustext_id = next_statustext_id(self._statustext_id, VEHICLE_STATUSTEXT_IDS)
        for chunk, message_id, seq in statustext_chunks(text, self._statustext_id):
            message = self.link.mav.statustext_encode(severity, chunk, message_id, seq)
            if only_to_gcs and self.gcs is not None:
                self.gcs.send(message)
            else:
                self._both(message)

    def send_altitude(self, t_s: float, clearance_m: float | None) -> None:
        """ALTITUDE at sim time ``t_s`` (:class:`link.contract.AltimeterReading`); ``clearance_m = None``
        (off the map) goes out as -1: no measurement. To the GCS also DISTANCE_SENSOR, within its range."""
        reading = AltimeterReading.at(t_s, clearance_m)
        self._altimeter_ok = reading.clearance_m is not None
        self._both(reading.encode(self.link.mav), stamp_ms=int(round(t_s * 1000)))
        if self.gcs is not None:
            message = reading.encode_distance_sensor(self.link.mav)
            if message is not None:
                self.gcs.send(message)

    def send_streams(self, t_s: float, truth: np.ndarray | None = None) -> None:
        """The timed telemetry streams due at ``t_s`` (:mod:`sim.telemetry`), to the GCS output;
        ``truth`` (6,): the SITL's true state, for HIL_STATE_QUATERNION (the GCS output only)."""
        self._t_s = t_s
        self._truth = truth
        if self.gcs is None:
            return
        for msgid in self.streams.due(int(round(t_s * 1e6))):
            message = self._stream_message(msgid)
            if message is not None:
                self.gcs.send(message)

    def _stream_message(self, msgid: int):
        """The message of stream ``msgid`` now (None when there is nothing to say: no estimate yet)."""
        mav = self.link.mav
        if msgid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            present = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | mavlink.MAV_SYS_STATUS_SENSOR_LASER_POSITION | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION)
            health = present & ~(0 if self._altimeter_ok else mavlink.MAV_SYS_STATUS_SENSOR_LASER_POSITION)
            # No geofence: never breached. (MAVProxy reads a GEOFENCE health bit of 0 as "fence breach".)
            health |= mavlink.MAV_SYS_STATUS_GEOFENCE
            if self.crashed:
                health = 0
            drops = sum(getattr(e, "bad_packets", 0) for e in (self.link, self.gcs) if e is not None)
            return mav.sys_status_encode(present, present, health, 0, 65535, -1, -1, 0, min(drops, 65535), 0, 0, 0, 0)
        if msgid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = (mavlink.MAV_LANDED_STATE_ON_GROUND if self.landed or self.crashed
                      else mavlink.MAV_LANDED_STATE_LANDING if self.autopilot.mode == LAND
                      else mavlink.MAV_LANDED_STATE_IN_AIR)
            return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)
        if msgid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            position, velocity = self._position_and_velocity()
            if position is None:
                return None  # as PX4: no local position without a fresh estimate
            return mav.local_position_ned_encode(uint_field(round(self._t_s * 1000), 32),
                                                 *(float32_field(v) for v in (*position, *velocity)))
        if msgid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            position, velocity = self._position_and_velocity()
            if position is None:
                return None
            lat, lon, alt_mm = self._geodetic(position)
            home_d = self._home_down_m()
            return mav.global_position_int_encode(uint_field(round(self._t_s * 1000), 32), lat, lon, alt_mm,
                                                  _int32(round((home_d - position[2]) * 1000)),
                                                  *(_int16(round(v * 100)) for v in velocity), 65535)
        if msgid == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            home = self.autopilot.home
            if home is None:
                return None
            lat, lon, alt_mm = self._geodetic(home)
            return mav.home_position_encode(lat, lon, alt_mm, *map(float32_field, home), [1.0, 0.0, 0.0, 0.0],
                                            0.0, 0.0, 0.0, uint_field(round(self._t_s * 1e6), 64))
        if msgid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            roll, pitch = tilt_for_acceleration(self._u_in_force)
            return mav.attitude_encode(uint_field(round(self._t_s * 1000), 32), roll, pitch, 0.0, 0.0, 0.0, 0.0)
        if msgid == mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
            if self._truth is None:
                return None
            truth = np.asarray(self._truth, dtype=float)
            lat, lon, alt_mm = self._geodetic(truth[:3])
            roll, pitch = tilt_for_acceleration(self._u_in_force)
            return mav.hil_state_quaternion_encode(
                uint_field(round(self._t_s * 1e6), 64), list(euler_to_quaternion(roll, pitch, 0.0)), 0.0, 0.0, 0.0,
                lat, lon, alt_mm, *(_int16(round(v * 100)) for v in truth[3:6]),
                _uint16(round(np.linalg.norm(truth[3:6]) * 100)), _uint16(round(np.linalg.norm(truth[3:6]) * 100)),
                0, 0, 0)
        return None

    def _home_down_m(self) -> float:
        """Home's down coordinate (relative altitudes are measured from it); 0 before home is set."""
        return float(self.autopilot.home[2]) if self.autopilot.home is not None else 0.0

    def _estimate_at(self, t_s: float) -> np.ndarray | None:
        """The position estimate at ``t_s``, dead-reckoned with the newest velocity reading (none: at rest)."""
        velocity = np.zeros(3) if self._velocity is None else self._velocity.velocity_ned
        return self.autopilot.position_estimate(t_s, velocity)

    def _position_and_velocity(self):
        """The vehicle's position estimate (the companion's fix, dead-reckoned with the velocity reading) and
        the velocity reading, now; ``(None, None)`` without a fresh fix."""
        if self._velocity is None:
            return None, None
        velocity = self._velocity.velocity_ned
        position = self.autopilot.position_estimate(self._t_s, velocity)
        return (None, None) if position is None else (position, velocity)

    def _geodetic(self, position_ned) -> tuple[int, int, int]:
        """``(lat·1e7, lon·1e7, altitude AMSL in mm)`` of a local NED point (the map's geodetic origin)."""
        lat, lon = local_to_geodetic(position_ned[0], position_ned[1], self.origin)
        return (_int32(round(float(lat) * 1e7)), _int32(round(float(lon) * 1e7)),
                _int32(round((self.origin.alt_m - float(position_ned[2])) * 1000)))

    def send_velocity(self, t_s: float, velocity_ned: np.ndarray, sigma_m_s: float) -> None:
        """The velocity reading at sim time ``t_s`` to the companion, as LOCAL_POSITION_NED
        (:meth:`link.contract.VelocityReading.encode_local_position`), its position fields unknown (NaN):
        the vehicle's position estimate is the companion's own fix, and it is not echoed back. The GCS gets
        LOCAL_POSITION_NED with that estimate as a timed stream."""
        reading = VelocityReading.isotropic(t_s, velocity_ned, sigma_m_s)
        self._velocity = reading
        self.link.send(reading.encode_local_position(self.link.mav), int(round(t_s * 1000)))

    def send_setpoint_echo(self, t_s: float, u_ned: np.ndarray) -> None:
        """POSITION_TARGET_LOCAL_NED: the acceleration in force from ``t_s`` (the start of the last frame)."""
        self._u_in_force = np.asarray(u_ned, dtype=float)
        self._both(AccelerationSetpoint(int(round(t_s * 1000)),
                                        np.asarray(u_ned, dtype=float)).encode_echo(self.link.mav))

    # ------------------------------------------------------------------ receiving

    def handle_link(self, t_s: float, wall_s: float, messages: list) -> None:
        for msg in messages:
            self._handle(t_s, wall_s, msg, from_gcs=False)
            if self.gcs is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == self.companion_ids:
                kind = msg.get_type()
                # Not its HEARTBEAT (PX4's default: no forwarding): pymavlink-based ground stations (MAVProxy)
                # take the last HEARTBEAT of system 1, whichever component sent it, as the autopilot's, and
                # then neither name its modes as PX4's nor set them.
                if kind in ("ODOMETRY", "NAMED_VALUE_FLOAT", "STATUSTEXT"):
                    self.gcs.forward(msg)

    def handle_gcs(self, t_s: float, wall_s: float, messages: list) -> None:
        for msg in messages:
            self._handle(t_s, wall_s, msg, from_gcs=True)

    def _reply(self, from_gcs: bool, msg) -> None:
        (self.gcs if from_gcs and self.gcs is not None else self.link).send(msg)

    def report_signature_rejections(self, t_s: float) -> None:
        """Announce (STATUSTEXT, rate-limited) packets the signature check refused since the last call."""
        for endpoint in (self.link, self.gcs):
            if endpoint is None:
                continue
            for (reason, kind), count in endpoint.signature_rejections.items():
                reported = self._signature_reported.get((endpoint.name, reason, kind), 0)
                if count == reported:
                    continue
                self._signature_reported[(endpoint.name, reason, kind)] = count
                if any(reported < mark <= count for mark in (1, 10, 100)) or count // 1000 > reported // 1000:
                    self.send_statustext(t_s, f"signing: refused {reason} {kind} (x{count})",
                                         mavlink.MAV_SEVERITY_WARNING)

    def _reject(self, t_s: float, reason: str) -> None:
        self.rejections[reason] += 1
        count = self.rejections[reason]
        if count in (1, 10, 100) or count % 1000 == 0:
            self.send_statustext(t_s, f"rejected setpoint: {reason} (x{count})", mavlink.MAV_SEVERITY_WARNING)

    def _endpoint_refusal(self, t_s: float, wall_s: float, msg) -> str | None:
        """Why a message with the companion's ids must be ignored (None: it comes from the bound companion
        endpoint, or none is bound, or the bound one has been silent for FS_HB_TIMEOUT or its process has
        ended): a second endpoint never takes the link over while the first is alive, and only an accepted
        setpoint or heartbeat binds one (:meth:`_bind`). Silence is timed in sim time and in wall time, the
        longer of the two: before the flight starts the sim clock stands still (a packet bound then would
        otherwise stay alive for ever and lock the genuine companion out), and so it does in a lockstep wait."""
        addr = getattr(msg, "source_addr", None)
        bound = self.companion_endpoint
        if addr is None or bound is None or addr == bound:
            return None
        alive = (self._companion_seen_s is not None
                 and max(t_s - self._companion_seen_s, wall_s - self._companion_seen_wall_s)
                 <= self.autopilot.heartbeat_timeout_s + 1e-9)
        if not alive:
            return None
        return f"a second companion endpoint {addr[0]}:{addr[1]} (bound: {bound[0]}:{bound[1]})"

    def _bind(self, t_s: float, wall_s: float, msg) -> None:
        """An accepted setpoint or heartbeat: its sender is (or stays) the companion endpoint."""
        addr = getattr(msg, "source_addr", None)
        self._companion_seen_s = t_s
        self._companion_seen_wall_s = wall_s
        if addr is None or addr == self.companion_endpoint:
            return
        if self.companion_endpoint is not None:
            self.send_statustext(t_s, f"companion endpoint now {addr[0]}:{addr[1]} (was {self.companion_endpoint[0]}:"
                                 f"{self.companion_endpoint[1]})", mavlink.MAV_SEVERITY_NOTICE)
        self.companion_endpoint = addr
        bind = getattr(self.link, "bind", None)
        if bind is not None:
            bind(addr)

    @property
    def foreign_endpoint(self) -> Counter[str]:
        """Messages with the companion's ids refused from second endpoints, by type (all senders)."""
        return sum(self.foreign_senders.values(), Counter())

    def release_companion_endpoint(self) -> None:
        """The bound companion's process is known to have ended: the next one may bind at once."""
        self._companion_seen_s = None

    def _handle(self, t_s: float, wall_s: float, msg, from_gcs: bool) -> None:
        kind = msg.get_type()
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        from_companion = source == self.companion_ids and not from_gcs
        mav = self.link.mav
        if from_companion:
            refusal = self._endpoint_refusal(t_s, wall_s, msg)
            if refusal is not None:
                addr = msg.source_addr
                self.foreign_senders.setdefault(f"{addr[0]}:{addr[1]}", Counter())[kind] += 1
                total = sum(sum(kinds.values()) for kinds in self.foreign_senders.values())
                if total in (1, 10, 100) or total % 1000 == 0:
                    self.send_statustext(t_s, f"refused {kind} from {refusal} (x{total})", mavlink.MAV_SEVERITY_WARNING)
                return
        if kind == "HEARTBEAT":
            if from_companion:
                self._bind(t_s, wall_s, msg)
                self.companion.heartbeat_wall_s = wall_s
                self.companion.heartbeat_count += 1
                self.companion.system_status = msg.system_status
                if msg.system_status != mavlink.MAV_STATE_BOOT:
                    self.companion.ready_count += 1
                self.autopilot.note_heartbeat(t_s)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._handle_setpoint(t_s, wall_s, msg, from_companion)
        elif kind == "ODOMETRY" and from_companion:
            estimate = odometry_to_arrays(msg)
            self.companion.estimates.append(estimate)
            self.autopilot.note_estimate(estimate[0], estimate[1][:3])
        elif kind == "NAMED_VALUE_FLOAT" and from_companion:
            diagnostic = Diagnostic.decode(msg)
            self.companion.diagnostics[diagnostic.name] = diagnostic.value
            self.companion.diagnostics_log.append((diagnostic.stamp_ms / 1000.0, diagnostic.name, diagnostic.value))
            if diagnostic.name == "leg":
                self.companion.leg = int(diagnostic.value) if math.isfinite(diagnostic.value) else None
            if diagnostic.name == "in_target" and diagnostic.value >= 0.5:
                self._companion_arrived(t_s, diagnostic.stamp_ms)
        elif kind == "STATUSTEXT" and from_companion:
            text = self._companion_texts.add(msg)
            if text is not None:
                self.companion.texts.append((wall_s, text))
                log.info("companion: %s", text)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                # tc1 = 0 marks a request, so a reply at sim time 0 says 1 ns
                self._reply(from_gcs, mav.timesync_encode(max(1, int(round(t_s * 1e9))), msg.ts1))
        elif kind == "PARAM_REQUEST_LIST" and self._for_me(msg):
            for i in range(len(self.parameters)):
                self._reply(from_gcs, self._param_value(i))
        elif kind == "PARAM_REQUEST_READ" and self._for_me(msg):
            index = self.parameters.lookup(text_field(msg.param_id), int(msg.param_index))
            if index is not None:
                self._reply(from_gcs, self._param_value(index))
        elif kind == "PARAM_SET" and self._for_me(msg):
            self._param_set(t_s, from_gcs, text_field(msg.param_id), float(msg.param_value))
        elif kind in MISSION_MESSAGES and self._for_me(msg):
            reply = self.mission.handle(mav, msg, source, wall_s)
            self._mission_reply(t_s, from_gcs, reply)
        elif kind in ("COMMAND_LONG", "COMMAND_INT") and self._for_me(msg):
            self._command(t_s, from_gcs, source, msg)
        elif kind == "SET_MODE" and msg.target_system in (0, self.vehicle_ids[0]):
            # The older message form of DO_SET_MODE; PX4 answers it with DO_SET_MODE's COMMAND_ACK.
            result = self._set_mode(t_s, source, float(msg.base_mode), float(msg.custom_mode), None)
            self._reply(from_gcs, mav.command_ack_encode(mavlink.MAV_CMD_DO_SET_MODE, result, 0, 0, *source))

    def _for_me(self, msg) -> bool:
        """Addressed to this vehicle (or broadcast)? Requests for other systems get no answer."""
        return (msg.target_system in (0, self.vehicle_ids[0])
                and getattr(msg, "target_component", 0) in (0, self.vehicle_ids[1]))

    # ------------------------------------------------------------------ parameters and commands

    def _param_value(self, index: int):
        name = self.parameters.parameters[index].name
        return self.link.mav.param_value_encode(name.encode(), self.parameters.value(index),
                                                mavlink.MAV_PARAM_TYPE_REAL32, len(self.parameters), index)

    def _param_set(self, t_s: float, from_gcs: bool, name: str, value: float) -> None:
        """Exactly one answer (:mod:`sim.parameters`): PARAM_VALUE, or a STATUSTEXT for an unknown name."""
        result = self.parameters.set(name, value)
        if result.index is None:
            self.send_statustext(t_s, f"param set: {result.problem}", mavlink.MAV_SEVERITY_WARNING,
                                 only_to_gcs=from_gcs)
            return
        if result.accepted:
            self.send_statustext(t_s, f"param {name} set to {result.value:g}", only_to_gcs=from_gcs)
        else:
            self.send_statustext(t_s, f"param set: {result.problem}", mavlink.MAV_SEVERITY_WARNING,
                                 only_to_gcs=from_gcs)
        self._reply(from_gcs, self._param_value(result.index))

    def _command(self, t_s: float, from_gcs: bool, source: tuple[int, int], msg) -> None:
        """COMMAND_LONG / COMMAND_INT: exactly one COMMAND_ACK (to the sender), after any message it asked for.

        ``REQUEST_MESSAGE`` (512) of AUTOPILOT_VERSION, HEARTBEAT or a telemetry stream's message, and the
        older ``REQUEST_AUTOPILOT_CAPABILITIES`` (520): the message, then ACCEPTED; a REQUEST_MESSAGE of
        any other message (or of LOCAL_POSITION_NED without an estimate): DENIED;
        ``SET_MESSAGE_INTERVAL`` (511): :meth:`sim.telemetry.TelemetryStreams.set_interval`;
        ``GET_MESSAGE_INTERVAL`` (510): MESSAGE_INTERVAL, then ACCEPTED; ``DO_SET_MODE`` (176), ``NAV_LAND``
        (21), ``NAV_RETURN_TO_LAUNCH`` (20): :meth:`_set_mode`; ``COMPONENT_ARM_DISARM`` (400):
        :meth:`_arm_disarm`; ``DO_REPOSITION`` (192): :meth:`_reposition`; ``MISSION_START`` (300): Mission mode;
        ``DO_SET_MISSION_CURRENT`` (224): the current item; any other command (``REQUEST_PROTOCOL_VERSION`` too:
        pymavlink's ``common`` has no PROTOCOL_VERSION message): UNSUPPORTED."""
        mav = self.link.mav
        command = int(msg.command)
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            wanted = float(msg.param1)
            replies: dict[int, Callable[[], Any]] = {mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
                                                    mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat_message}
            for stream in self.streams.defaults:
                replies[stream] = functools.partial(self._stream_message, stream)
            make = replies.get(int(wanted)) if math.isfinite(wanted) and wanted == int(wanted) else None
            message = None if make is None else make()
            if message is None:
                result = mavlink.MAV_RESULT_DENIED
            else:
                self._reply(from_gcs, message)
                result = mavlink.MAV_RESULT_ACCEPTED
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self.streams.set_interval(float(msg.param1), float(msg.param2))
        elif command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            wanted = float(msg.param1)
            if math.isfinite(wanted) and wanted == int(wanted) and 0 <= wanted < 2**16:
                self._reply(from_gcs, mav.message_interval_encode(int(wanted), self.streams.interval_us(wanted)))
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_DENIED
        elif command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._reply(from_gcs, self._autopilot_version())
            result = mavlink.MAV_RESULT_ACCEPTED
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            result = self._set_mode(t_s, source, float(msg.param1), float(msg.param2), float(msg.param3))
        elif command == mavlink.MAV_CMD_NAV_LAND:
            result = self._request_mode(t_s, source, LAND)
        elif command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = self._request_mode(t_s, source, RETURN)
        elif command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm_disarm(t_s, source, float(msg.param1), float(msg.param2))
        elif command == mavlink.MAV_CMD_DO_REPOSITION:
            result = self._reposition(t_s, source, msg)
        elif command == mavlink.MAV_CMD_MISSION_START:
            result = self._request_mode(t_s, source, MISSION)
        elif command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            seq = float(msg.param1)
            if math.isfinite(seq) and seq == int(seq) and self.mission.set_current(int(seq)):
                self._item_reached_at = None
                self._both(self.mission.mission_current(mav))
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_DENIED
        self._reply(from_gcs, mav.command_ack_encode(command, result, 0, 0, source[0], source[1]))

    def _set_mode(self, t_s: float, source: tuple[int, int], base_mode: float, main: float, sub: float | None) -> int:
        """MAV_CMD_DO_SET_MODE (``param1`` base mode with ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``, ``param2``
        PX4's main mode, ``param3`` its sub mode) or SET_MODE (``sub`` None: ``custom_mode`` whole): the
        MAV_RESULT. A PX4 mode this vehicle does not fly (Position, Manual, ...: it has no RC) is DENIED,
        one it flies but cannot enter now (:meth:`sim.autopilot.Autopilot.request_mode`) TEMPORARILY_REJECTED."""
        values = (base_mode, main) + (() if sub is None else (sub,))
        if not all(math.isfinite(v) and v == int(v) and 0 <= v < 2**32 for v in values):
            return mavlink.MAV_RESULT_DENIED
        if not int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_DENIED  # PX4 flies custom modes only
        if sub is None:
            custom_mode = int(main)
        elif main < 256 and sub < 256:
            custom_mode = px4_custom_mode(int(main), int(sub))
        else:
            return mavlink.MAV_RESULT_DENIED
        name = flight_mode_name(custom_mode)
        if name not in MODE_OF_PX4:
            self.send_statustext(t_s, f"mode change refused: {name} is not a mode this vehicle flies",
                                 mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_DENIED
        return self._request_mode(t_s, source, MODE_OF_PX4[name])

    def _request_mode(self, t_s: float, source: tuple[int, int], mode: int) -> int:
        """Ask the autopilot for ``mode``; announce the change (STATUSTEXT naming who asked, a HEARTBEAT at once)."""
        name = PX4_MODE_OF[mode]
        if self.landed or self.crashed:
            self.send_statustext(t_s, f"mode change to {name} refused: {'landed' if self.landed else 'crashed'}",
                                 mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == MISSION and self.mission.current_item() is None:
            self.send_statustext(t_s, "mode change to Mission refused: no mission (or it is complete)",
                                 mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        before = (self.autopilot.mode, self.autopilot.failsafe)
        outcome = self.autopilot.request_mode(t_s, mode)
        if not outcome.accepted:
            self.send_statustext(t_s, f"mode change to {name} refused: {outcome.problem}", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if (self.autopilot.mode, self.autopilot.failsafe) != before:
            who = ("the companion" if source == self.companion_ids else "the mission" if source == self.vehicle_ids
                   else f"{source[0]}/{source[1]}")
            what = "link restored: offboard control resumed" if before[1] and mode == OFFBOARD else f"mode {name}"
            self.send_statustext(t_s, f"{what} (asked by {who})", mavlink.MAV_SEVERITY_NOTICE)
            self.send_heartbeat()
        return mavlink.MAV_RESULT_ACCEPTED

    def _reposition(self, t_s: float, source: tuple[int, int], msg) -> int:
        """MAV_CMD_DO_REPOSITION (``param5/x`` latitude, ``param6/y`` longitude, ``param7/z`` altitude; NaN keeps
        the current one): Hold there (:meth:`sim.autopilot.Autopilot.reposition`). COMMAND_INT carries
        latitude and longitude in 1e-7 degrees and its frame says the altitude's reference (above mean sea
        level, or above home for the RELATIVE_ALT frames); COMMAND_LONG's altitude is above mean sea level."""
        here = self._estimate_at(t_s)
        if here is None:
            self.send_statustext(t_s, "reposition refused: no position estimate", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if msg.get_type() == "COMMAND_INT":
            lat, lon, frame = msg.x / 1e7, msg.y / 1e7, int(msg.frame)
        else:
            lat, lon, frame = float(msg.param5), float(msg.param6), mavlink.MAV_FRAME_GLOBAL
        alt = float(msg.z) if msg.get_type() == "COMMAND_INT" else float(msg.param7)
        if msg.get_type() == "COMMAND_INT" and msg.x == 0 and msg.y == 0:
            lat = lon = math.nan  # COMMAND_INT has no NaN: 0, 0 keeps the position
        goal = here.copy()
        if math.isfinite(lat) and math.isfinite(lon):
            if not (-90 <= lat <= 90 and -180 <= lon <= 360):
                return mavlink.MAV_RESULT_DENIED
            north, east = geodetic_to_local(lat, lon, self.origin)
            goal[:2] = float(north), float(east)
        if math.isfinite(alt):
            home_d = self._home_down_m()
            relative = frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
            goal[2] = home_d - alt if relative else self.origin.alt_m - alt
        if np.hypot(*(goal[:2] - here[:2])) > 100_000:
            return mavlink.MAV_RESULT_DENIED
        outcome = self.autopilot.reposition(t_s, goal)
        if not outcome.accepted:
            self.send_statustext(t_s, f"reposition refused: {outcome.problem}", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        self.send_statustext(t_s, f"reposition to ({goal[0]:.0f}, {goal[1]:.0f}, {goal[2]:.0f}) m, holding there "
                             f"(asked by {source[0]}/{source[1]})", mavlink.MAV_SEVERITY_NOTICE)
        self.send_heartbeat()
        return mavlink.MAV_RESULT_ACCEPTED

    def _arm_disarm(self, t_s: float, source: tuple[int, int], arm: float, force: float) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM: arming an armed vehicle is ACCEPTED (it changes nothing); disarming
        on the ground is ACCEPTED (and ends the flight); disarming in the air is DENIED, forced or not
        (PX4's forced disarm kills the motors: not simulated). Arming after the flight: DENIED."""
        if arm == 1.0:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            self.send_statustext(t_s, "arming refused: the flight is over", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_DENIED
        if arm != 0.0:
            return mavlink.MAV_RESULT_DENIED
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if not self.landed:
            forced = " (forced disarm, a motor kill, is not simulated)" if force == FORCE_ARM_DISARM else ""
            self.send_statustext(t_s, f"disarming refused: not landed{forced}", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_DENIED
        self.disarm(t_s, f"disarmed by {source[0]}/{source[1]}")
        return mavlink.MAV_RESULT_ACCEPTED

    def disarm(self, t_s: float, why: str) -> None:
        """Disarm (on the ground): say so, and send the HEARTBEAT that shows it."""
        self.armed = False
        self.send_statustext(t_s, why, mavlink.MAV_SEVERITY_NOTICE)
        self.send_heartbeat()

    def _autopilot_version(self):
        """AUTOPILOT_VERSION: MAVLink 2, float parameters, COMMAND_INT, missions as MISSION_ITEM_INT (and the
        older MISSION_ITEM); dualnav's version as the flight software's."""
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT)
        major, minor, patch = (int(x) for x in (_package_version().split(".") + ["0", "0"])[:3])
        version = (major << 24) | (minor << 16) | (patch << 8) | 0xFF  # 0xFF: FIRMWARE_VERSION_TYPE_OFFICIAL
        return self.link.mav.autopilot_version_encode(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)

    def _heartbeat_message(self):
        failsafe = self.autopilot.failsafe
        status = (mavlink.MAV_STATE_EMERGENCY if self.crashed else mavlink.MAV_STATE_STANDBY if self.landed
                  else mavlink.MAV_STATE_CRITICAL if failsafe else mavlink.MAV_STATE_ACTIVE)
        armed = self.armed and not self.crashed
        return self.link.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                              heartbeat_base_mode(armed),
                                              FLIGHT_MODES[PX4_MODE_OF[self.autopilot.mode]], status)

    def _handle_setpoint(self, t_s: float, wall_s: float, msg, from_companion: bool) -> None:
        if not from_companion:
            self._reject(t_s, f"from {msg.get_srcSystem()}/{msg.get_srcComponent()}, not the companion")
            return
        refusal = AccelerationSetpoint.refusal(msg, self.vehicle_ids)
        if refusal is not None:
            self._reject(t_s, refusal)
            return
        setpoint = AccelerationSetpoint.decode(msg)
        # Anchored to the vehicle's clock: a setpoint answers a reading the vehicle sent, so it is never
        # stamped after now, and one stamped before FS_SP_TIMEOUT ago would be stale on arrival. Neither
        # may raise the bar (the newest stamp in force) for the setpoints after it.
        now_ms = round(t_s * 1000)
        if setpoint.stamp_ms > now_ms + SETPOINT_FUTURE_TOLERANCE_MS:
            self._reject(t_s, "stamped ahead of the vehicle's clock")
            return
        # The companion has answered up to here even if too late to fly (lockstep re-engages on it).
        self.companion.answered_stamp_ms = max(self.companion.answered_stamp_ms, setpoint.stamp_ms)
        if now_ms - setpoint.stamp_ms > round(self.autopilot.setpoint_timeout_s * 1000):
            self._reject(t_s, "stamped longer ago than FS_SP_TIMEOUT")
            return
        if setpoint.stamp_ms < self.companion.last_setpoint_stamp_ms:
            self._reject(t_s, "older than the setpoint in force")
            return
        self.autopilot.accept_setpoint(t_s, setpoint.u_ned)
        self.companion.last_setpoint_stamp_ms = max(self.companion.last_setpoint_stamp_ms, setpoint.stamp_ms)
        self._bind(t_s, wall_s, msg)
