"""The vehicle's telemetry streams and their rates, as ``MAV_CMD_SET_MESSAGE_INTERVAL`` sets them.

A stream is a message the vehicle sends on its own at an interval of sim time (``interval_us``; ``-1``:
off). ``SET_MESSAGE_INTERVAL`` (511) with ``param1`` = the message id and ``param2`` = the interval in µs
(``-1`` off, ``0`` the default) changes it at once (:meth:`TelemetryStreams.set_interval`);
``GET_MESSAGE_INTERVAL`` (510) is answered with ``MESSAGE_INTERVAL``. Intervals are kept to whole
frames: a stream is due at the first frame at least ``interval`` after its last send.

Defaults: SYS_STATUS, EXTENDED_SYS_STATE 1 Hz; LOCAL_POSITION_NED and GLOBAL_POSITION_INT (the position
the vehicle's estimator has, fed by the companion's ODOMETRY, with the measured velocity; none without a
fresh fix) 1 Hz; ATTITUDE (the tilt that makes the acceleration in force) 5 Hz; HOME_POSITION 0.5 Hz;
HIL_STATE_QUATERNION (the SITL's truth, for a ground station to draw next to the estimate) 1 Hz.
DISTANCE_SENSOR goes out with every altimeter reading in its range (not a timed stream). All of these
go to the GCS output only: the companion link carries the sensor readings and nothing of the truth.
"""

from __future__ import annotations

import math

from dualnav.link.contract import mavlink

__all__ = ["DEFAULT_INTERVALS_US", "TelemetryStreams"]

#: Default interval (µs) of each timed stream, by message id.
DEFAULT_INTERVALS_US = {
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1_000_000,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1_000_000,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1_000_000,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1_000_000,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 200_000,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 2_000_000,
    mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION: 1_000_000,
}
#: Shortest interval a stream may be set to (µs): one 100 ms frame of the sim would bound it anyway.
MIN_INTERVAL_US = 10_000


class TelemetryStreams:
    """The timed streams: ``for msgid in streams.due(t_us): send(msgid)``."""

    def __init__(self, defaults: dict[int, int] | None = None):
        self.defaults = dict(DEFAULT_INTERVALS_US if defaults is None else defaults)
        self.intervals_us = dict(self.defaults)
        self._last_us: dict[int, int] = {}

    def set_interval(self, msgid: float, interval_us: float) -> int:
        """``MAV_CMD_SET_MESSAGE_INTERVAL``: the MAV_RESULT. ``interval_us`` -1 stops the stream, 0 restores
        its default, a positive value (at least :data:`MIN_INTERVAL_US`) sets it; an id the vehicle does
        not stream, or a value that is none of these, is DENIED."""
        if not (math.isfinite(msgid) and msgid == int(msgid) and int(msgid) in self.defaults):
            return mavlink.MAV_RESULT_DENIED
        if not math.isfinite(interval_us) or interval_us != int(interval_us):
            return mavlink.MAV_RESULT_DENIED
        key, value = int(msgid), int(interval_us)
        if value == -1:
            self.intervals_us[key] = -1
        elif value == 0:
            self.intervals_us[key] = self.defaults[key]
        elif value >= MIN_INTERVAL_US:
            self.intervals_us[key] = value
        else:
            return mavlink.MAV_RESULT_DENIED
        self._last_us.pop(key, None)
        return mavlink.MAV_RESULT_ACCEPTED

    def interval_us(self, msgid: float) -> int:
        """The interval of ``msgid`` (µs; ``-1`` off or not a stream of the vehicle's), for MESSAGE_INTERVAL."""
        if not (math.isfinite(msgid) and msgid == int(msgid)):
            return -1
        return self.intervals_us.get(int(msgid), -1)

    def due(self, t_us: int) -> list[int]:
        """The streams to send at sim time ``t_us`` (each then counts as sent), in id order."""
        out = []
        for msgid, interval in sorted(self.intervals_us.items()):
            if interval < 0:
                continue
            last = self._last_us.get(msgid)
            if last is None or t_us - last >= interval:
                self._last_us[msgid] = t_us
                out.append(msgid)
        return out
