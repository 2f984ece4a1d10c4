"""The MAVLink contract between the vehicle (``sim``) and the companion, written once.

Both sides encode and decode every message they exchange through this module, so that units, the
setpoint's type mask, the covariance layouts and the "no measurement" conventions live in one place
(the rest of either side sees SI units, NED and numpy arrays). MAVLink 2 only: importing this module
sets ``MAVLINK20=1`` before pymavlink is imported, and :data:`mavlink` is the ``common`` dialect.

The messages (vehicle ``1/1`` and companion ``1/191`` by default, ``[link]`` in the mission):

============================  ===================  ==============================================
message                       direction            content (:class:`~dataclasses.dataclass` here)
============================  ===================  ==============================================
ALTITUDE                      vehicle → companion  :class:`AltimeterReading`: ``bottom_clearance``
                                                   (m, ``-1`` no measurement) and the same in
                                                   ``altitude_terrain`` (NaN: none); the others are
                                                   NaN ("unknown": the SITL has no barometer, and
                                                   truth must not reach the companion)
LOCAL_POSITION_NED            vehicle → companion  :class:`VelocityReading`: ``vx, vy, vz`` the measured
                                                   NED velocity (m/s) at ``time_boot_ms``; ``x, y, z``
                                                   NaN, unknown (the vehicle's position estimate is
                                                   the companion's own fix: not echoed back; the GCS
                                                   output's LOCAL_POSITION_NED carries it). PX4 and
                                                   ArduPilot both send this message; it has no
                                                   covariance, so the companion takes the velocity σ
                                                   from its mission (``[sensors]``)
DISTANCE_SENSOR               vehicle → GCS        :meth:`AltimeterReading.encode_distance_sensor`: the
                                                   altimeter as a downward radar in cm (0.2-655.35 m);
                                                   the companion accepts it too, as a real PX4 or
                                                   ArduPilot sends it (:meth:`AltimeterReading.
                                                   decode_distance_sensor`), though ALTITUDE, with no
                                                   range limit, is what this vehicle gives it
VISION_SPEED_ESTIMATE         (accepted)           :class:`VelocityReading` with its covariance: the
                                                   companion still accepts it (the earlier contract)
COMMAND_LONG DO_SET_MODE      companion → vehicle  the Offboard request (:mod:`link.flight_modes`)
SET_POSITION_TARGET_LOCAL_NED companion → vehicle  :class:`AccelerationSetpoint`: ``MAV_FRAME_LOCAL_NED``,
                                                   :data:`ACCEL_ONLY_TYPE_MASK`, ``afx, afy, afz``
                                                   (m/s²), ``time_boot_ms`` its stamp
POSITION_TARGET_LOCAL_NED     vehicle → companion  the same, echoed: the acceleration in force
ODOMETRY                      companion → vehicle  :class:`EstimateOdometry`: the filter's mean and
                                                   covariance (upper triangles, row-major, of the
                                                   pose and velocity blocks; orientation NaN)
NAMED_VALUE_FLOAT             companion → vehicle  :class:`Diagnostic` (names and codes:
                                                   :mod:`link.diagnostics`)
STATUSTEXT                    both                 :func:`statustext_chunks`: texts longer than 50
                                                   characters go as MAVLink 2 chunks (``id``,
                                                   ``chunk_seq``), reassembled by
                                                   :class:`StatustextAssembler`
============================  ===================  ==============================================

Every timestamp is the vehicle's time since the start of the flight (sim time), in the field's unit.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

__all__ = [
    "mavlink",
    "ACCEL_ONLY_TYPE_MASK",
    "DISTANCE_SENSOR_RANGE_CM",
    "STATUSTEXT_CHUNK",
    "float32_field",
    "uint_field",
    "text_field",
    "covariance_upper_triangle",
    "covariance_from_upper_triangle",
    "AltimeterReading",
    "VelocityReading",
    "AccelerationSetpoint",
    "EstimateOdometry",
    "Diagnostic",
    "statustext_chunks",
    "next_statustext_id",
    "VEHICLE_STATUSTEXT_IDS",
    "COMPANION_STATUSTEXT_IDS",
    "StatustextAssembler",
]

#: ``type_mask`` that ignores position, velocity, yaw and yaw rate: acceleration only (bits 0-5, 10, 11).
ACCEL_ONLY_TYPE_MASK = 3135
#: Characters of one STATUSTEXT ``text`` field.
STATUSTEXT_CHUNK = 50

_FLOAT32_MAX = float(np.finfo(np.float32).max)


def float32_field(value: float) -> float:
    """A value as a MAVLink ``float`` field can carry it: beyond the float32 range it becomes ±inf
    (``struct`` would raise), NaN stays NaN."""
    value = float(value)
    if math.isfinite(value) and abs(value) > _FLOAT32_MAX:
        return math.copysign(math.inf, value)
    return value


def uint_field(value: int, bits: int) -> int:
    """A stamp as an unsigned MAVLink field of ``bits`` bits can carry it (clipped to its range)."""
    return min(max(int(value), 0), (1 << bits) - 1)


def text_field(value) -> str:
    """A ``char[]`` field as text: bytes decoded as ASCII (errors replaced), trailing NULs removed."""
    text = value if isinstance(value, str) else bytes(value).decode("ascii", "replace")
    return text.split("\x00", 1)[0]


def covariance_upper_triangle(cov: np.ndarray) -> list[float]:
    """The 21 floats of a 6 × 6 covariance's upper triangle, row-major, as ODOMETRY carries them."""
    cov = np.asarray(cov, dtype=float)
    return [float32_field(v) for v in cov[np.triu_indices(6)]]


def covariance_from_upper_triangle(values) -> np.ndarray:
    """The symmetric 6 × 6 matrix of 21 upper-triangle floats (row-major)."""
    upper = np.zeros((6, 6))
    upper[np.triu_indices(6)] = np.asarray(values, dtype=float)
    return upper + np.triu(upper, 1).T


def _usec(time_s: float) -> int:
    return uint_field(round(float(time_s) * 1e6), 64)


#: DISTANCE_SENSOR's range (cm) for the altimeter: ``uint16`` centimetres stop at 655.35 m.
DISTANCE_SENSOR_RANGE_CM = (20, 65535)


@dataclass(frozen=True)
class AltimeterReading:
    """The radar altimeter: height above the terrain ``clearance_m`` (None: no measurement), stamped
    ``stamp_us`` (µs of sim time, the field's exact value; :attr:`time_s` in seconds)."""

    stamp_us: int
    clearance_m: float | None

    @classmethod
    def at(cls, time_s: float, clearance_m: float | None) -> AltimeterReading:
        return cls(_usec(time_s), clearance_m)

    @property
    def time_s(self) -> float:
        return self.stamp_us / 1e6

    def encode(self, mav):
        clearance_m = self.clearance_m
        if clearance_m is not None and math.isfinite(clearance_m) and clearance_m >= 0:
            measured, clearance = True, float32_field(clearance_m)
        else:
            measured, clearance = False, -1.0
        nan = float("nan")
        return mav.altitude_encode(uint_field(self.stamp_us, 64), nan, nan, nan, nan, clearance if measured else nan,
                                   clearance)

    @classmethod
    def decode(cls, msg) -> AltimeterReading:
        """``bottom_clearance < 0`` or non-finite: no measurement (None)."""
        value = float(msg.bottom_clearance)
        return cls(int(msg.time_usec), value if math.isfinite(value) and value >= 0 else None)

    def encode_distance_sensor(self, mav):
        """DISTANCE_SENSOR (downward radar, ``MAV_SENSOR_ROTATION_PITCH_270``, cm), or None outside its range
        (:data:`DISTANCE_SENSOR_RANGE_CM`). ``covariance`` is 255, "unknown": a uint8 of cm² cannot carry a
        2 m σ, which is why ALTITUDE stays the companion's reading."""
        if self.clearance_m is None or not math.isfinite(self.clearance_m):
            return None
        distance_cm = round(self.clearance_m * 100.0)
        low, high = DISTANCE_SENSOR_RANGE_CM
        if not low <= distance_cm <= high:
            return None
        return mav.distance_sensor_encode(uint_field(self.stamp_us // 1000, 32), low, high, distance_cm,
                                          mavlink.MAV_DISTANCE_SENSOR_RADAR, 0, mavlink.MAV_SENSOR_ROTATION_PITCH_270,
                                          255)

    @classmethod
    def decode_distance_sensor(cls, msg) -> AltimeterReading | None:
        """A downward DISTANCE_SENSOR as a reading (None: another orientation, not an altimeter); a distance
        outside the sensor's own ``[min_distance, max_distance]`` is no measurement."""
        if int(msg.orientation) != mavlink.MAV_SENSOR_ROTATION_PITCH_270:
            return None
        distance = int(msg.current_distance)
        valid = int(msg.min_distance) <= distance <= int(msg.max_distance)
        return cls(int(msg.time_boot_ms) * 1000, distance / 100.0 if valid else None)


@dataclass(frozen=True)
class VelocityReading:
    """The NED velocity (m/s, (3,)) and its covariance ((3, 3), m²/s², as sent: not checked), stamped
    ``stamp_us`` (µs of sim time; :attr:`time_s` in seconds)."""

    stamp_us: int
    velocity_ned: np.ndarray
    cov: np.ndarray

    @classmethod
    def isotropic(cls, time_s: float, velocity_ned, sigma_m_s: float) -> VelocityReading:
        """A reading at ``time_s`` whose three axes have the standard deviation ``sigma_m_s``."""
        return cls(_usec(time_s), np.asarray(velocity_ned, dtype=float), float(sigma_m_s) ** 2 * np.eye(3))

    @property
    def time_s(self) -> float:
        return self.stamp_us / 1e6

    def encode(self, mav):
        cov = [float32_field(v) for v in np.asarray(self.cov, dtype=float).reshape(9)]
        return mav.vision_speed_estimate_encode(uint_field(self.stamp_us, 64), *map(float32_field, self.velocity_ned),
                                                cov)

    @classmethod
    def decode(cls, msg) -> VelocityReading:
        """VISION_SPEED_ESTIMATE (the earlier contract's velocity message)."""
        return cls(int(msg.usec), np.array([msg.x, msg.y, msg.z], dtype=float),
                   np.asarray(msg.covariance, dtype=float).reshape(3, 3))

    def encode_local_position(self, mav, position_ned=None):
        """LOCAL_POSITION_NED: this velocity in ``vx, vy, vz``, stamped in ms (the stamp must be whole ms),
        ``position_ned`` (the vehicle's position estimate) in ``x, y, z``, NaN when there is none."""
        if self.stamp_us % 1000:
            raise ValueError(f"LOCAL_POSITION_NED is stamped in ms; {self.stamp_us} µs is not whole")
        position = [float("nan")] * 3 if position_ned is None else [float32_field(v) for v in position_ned]
        return mav.local_position_ned_encode(uint_field(self.stamp_us // 1000, 32), *position,
                                             *map(float32_field, self.velocity_ned))

    @classmethod
    def decode_local_position(cls, msg, sigma_m_s: float) -> VelocityReading:
        """LOCAL_POSITION_NED's velocity, with the covariance ``σ² I`` (the message has none)."""
        return cls(int(msg.time_boot_ms) * 1000, np.array([msg.vx, msg.vy, msg.vz], dtype=float),
                   float(sigma_m_s) ** 2 * np.eye(3))


@dataclass(frozen=True)
class AccelerationSetpoint:
    """An acceleration setpoint ``u_ned`` (m/s², (3,)) stamped ``stamp_ms``, addressed to ``target``
    (system, component; 0 is a broadcast)."""

    stamp_ms: int
    u_ned: np.ndarray
    target: tuple[int, int] = (0, 0)

    def encode(self, mav):
        """SET_POSITION_TARGET_LOCAL_NED; raises ValueError for a non-finite or misshapen ``u_ned``."""
        u = np.asarray(self.u_ned, dtype=float)
        if u.shape != (3,) or not np.all(np.isfinite(u)):
            raise ValueError(f"refusing to send a non-finite setpoint {u!r}")
        nan = float("nan")
        return mav.set_position_target_local_ned_encode(
            uint_field(self.stamp_ms, 32), self.target[0], self.target[1], mavlink.MAV_FRAME_LOCAL_NED,
            ACCEL_ONLY_TYPE_MASK, nan, nan, nan, nan, nan, nan, float(u[0]), float(u[1]), float(u[2]), nan, nan)

    def encode_echo(self, mav):
        """POSITION_TARGET_LOCAL_NED: the vehicle's echo of the acceleration in force."""
        nan = float("nan")
        return mav.position_target_local_ned_encode(
            uint_field(self.stamp_ms, 32), mavlink.MAV_FRAME_LOCAL_NED, ACCEL_ONLY_TYPE_MASK,
            nan, nan, nan, nan, nan, nan, *map(float32_field, self.u_ned), nan, nan)

    @staticmethod
    def refusal(msg, vehicle: tuple[int, int]) -> str | None:
        """Why a SET_POSITION_TARGET_LOCAL_NED is not an acceleration setpoint for ``vehicle``
        (None: it is one): the addressee, the frame, the type mask, non-finite accelerations."""
        if msg.target_system not in (0, vehicle[0]) or msg.target_component not in (0, vehicle[1]):
            return f"addressed to {msg.target_system}/{msg.target_component}"
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
            return f"frame {msg.coordinate_frame} is not MAV_FRAME_LOCAL_NED"
        if msg.type_mask != ACCEL_ONLY_TYPE_MASK:
            return f"type_mask {msg.type_mask} is not {ACCEL_ONLY_TYPE_MASK}"
        if not all(math.isfinite(v) for v in (msg.afx, msg.afy, msg.afz)):
            return "non-finite acceleration"
        return None

    @classmethod
    def decode(cls, msg) -> AccelerationSetpoint:
        """Either message (the setpoint or its echo); the echo has no addressee (0, 0)."""
        target = (getattr(msg, "target_system", 0), getattr(msg, "target_component", 0))
        return cls(int(msg.time_boot_ms), np.array([msg.afx, msg.afy, msg.afz], dtype=float), target)


@dataclass(frozen=True)
class EstimateOdometry:
    """The companion's estimate: mean ``(n, e, d, vn, ve, vd)`` ((6,), m and m/s) and covariance ((6, 6)).

    ODOMETRY in ``MAV_FRAME_LOCAL_NED``: the pose covariance's position block and the velocity
    covariance's linear block carry ``cov``'s diagonal blocks (their cross terms are not carried);
    orientation is not estimated, its variances are NaN (the field's "unknown" convention applies to
    the first element only, so the position block stays usable)."""

    time_s: float
    mean: np.ndarray
    cov: np.ndarray

    def encode(self, mav):
        mean, cov = np.asarray(self.mean, dtype=float), np.asarray(self.cov, dtype=float)
        pose = np.zeros((6, 6))
        pose[:3, :3] = cov[:3, :3]
        pose[3:, 3:] = np.eye(3) * float("nan")
        vel = np.zeros((6, 6))
        vel[:3, :3] = cov[3:, 3:]
        vel[3:, 3:] = np.eye(3) * float("nan")
        return mav.odometry_encode(
            _usec(self.time_s), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED,
            *map(float32_field, mean[:3]), [1.0, 0.0, 0.0, 0.0], *map(float32_field, mean[3:6]),
            float("nan"), float("nan"), float("nan"),
            covariance_upper_triangle(pose), covariance_upper_triangle(vel), 0, mavlink.MAV_ESTIMATOR_TYPE_NAIVE, 0)

    @classmethod
    def decode(cls, msg) -> EstimateOdometry:
        mean = np.array([msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz], dtype=float)
        cov = np.zeros((6, 6))
        cov[:3, :3] = covariance_from_upper_triangle(msg.pose_covariance)[:3, :3]
        cov[3:, 3:] = covariance_from_upper_triangle(msg.velocity_covariance)[:3, :3]
        return cls(msg.time_usec / 1e6, mean, cov)


@dataclass(frozen=True)
class Diagnostic:
    """One named diagnostic value (NAMED_VALUE_FLOAT; names of at most 10 ASCII characters)."""

    stamp_ms: int
    name: str
    value: float

    def encode(self, mav):
        if len(self.name) > 10 or not self.name.isascii():
            raise ValueError(f"NAMED_VALUE_FLOAT name {self.name!r} is not at most 10 ASCII characters")
        value = float32_field(self.value) if math.isfinite(self.value) else float("nan")
        return mav.named_value_float_encode(uint_field(self.stamp_ms, 32), self.name.encode("ascii"), value)

    @classmethod
    def decode(cls, msg) -> Diagnostic:
        return cls(int(msg.time_boot_ms), text_field(msg.name), float(msg.value))


#: STATUSTEXT ``id`` ranges: the vehicle's and the companion's texts come from the same system, and some
#: ground stations (MAVSDK) reassemble chunks by system and ``id`` alone, so the two never share an id.
VEHICLE_STATUSTEXT_IDS, COMPANION_STATUSTEXT_IDS = (1, 32767), (32768, 65535)


def next_statustext_id(previous: int, ids: tuple[int, int]) -> int:
    """The id after ``previous`` in the range ``ids`` (inclusive), wrapping around."""
    low, high = ids
    return low if not low <= previous < high else previous + 1


def statustext_chunks(text: str, message_id: int) -> list[tuple[bytes, int, int]]:
    """``(text, id, chunk_seq)`` of the STATUSTEXTs that carry ``text`` (ASCII, other characters ``?``).

    Up to 50 characters: one message with ``id = 0`` ("the only chunk"). Longer: chunks of 50 with
    ``id = message_id`` (1-65535) and ``chunk_seq`` from 0; the last chunk holds a NUL (MAVLink 2:
    "any null character in the text field is taken to mean this was the last chunk"), so a text whose
    length is a multiple of 50 ends with an empty chunk.
    """
    data = text.encode("ascii", "replace")
    if len(data) <= STATUSTEXT_CHUNK:
        return [(data, 0, 0)]
    if not 1 <= message_id <= 65535:
        raise ValueError(f"message_id: must be in 1..65535 (got {message_id})")
    chunks = [data[i:i + STATUSTEXT_CHUNK] for i in range(0, len(data), STATUSTEXT_CHUNK)]
    if len(chunks[-1]) == STATUSTEXT_CHUNK:
        chunks.append(b"")
    return [(chunk, message_id, seq) for seq, chunk in enumerate(chunks)]


class StatustextAssembler:
    """Reassembles chunked STATUSTEXTs per sender: ``text = assembler.add(msg)`` is the whole text once
    its last chunk arrives (an ``id = 0`` message at once), else None. A missing chunk shows as ``...``;
    a new ``id`` from the same sender drops the unfinished one."""

    def __init__(self):
        self._pending: dict[tuple[int, int], tuple[int, dict[int, str]]] = {}

    def add(self, msg) -> str | None:
        raw = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")
        text = raw.split("\x00", 1)[0]
        message_id = int(getattr(msg, "id", 0) or 0)
        if message_id == 0:
            return text
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        current = self._pending.get(sender)
        if current is not None and current[0] != message_id:
            self._pending.pop(sender)
        _, parts = self._pending.setdefault(sender, (message_id, {}))
        parts[int(getattr(msg, "chunk_seq", 0) or 0)] = text
        last = "\x00" in raw or len(text) < STATUSTEXT_CHUNK
        if not last:
            return None
        self._pending.pop(sender, None)
        return "".join(parts.get(i, "...") for i in range(max(parts) + 1))
