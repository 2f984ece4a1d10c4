"""Who flies the vehicle: the companion's view of offboard control, as a PX4 companion must keep it.

PX4 flies a companion's setpoints only in its Offboard mode, and enters that mode only when asked
(MAV_CMD_DO_SET_MODE) while a setpoint stream is already arriving. A ground station or pilot may switch
to another mode at any time (Hold, Return, Land); the companion must then stop flying and wait until
Offboard is given back. :class:`OffboardControl` is that state machine, fed with the vehicle's HEARTBEATs
and the COMMAND_ACKs of its requests (no I/O here; :mod:`companion.service` sends what it says):

- ``acquiring`` (from the start): the companion runs its policy and streams setpoints; once the stream
  has started (just before its second setpoint, so that the vehicle handles the request at a sim time set
  by the setpoint it comes with), and again every ``retry_ms`` of measurement time while the vehicle is
  not in Offboard, it asks for Offboard (:meth:`request_due`). A HEARTBEAT showing Offboard makes it ``in_control``.
- ``in_control``: the vehicle flies the companion's setpoints. A HEARTBEAT in another mode with
  ``system_status`` CRITICAL is the vehicle's own failsafe (a setpoint or heartbeat loss), which the
  setpoints it keeps receiving may end, so nothing changes; in another mode with any other status, a
  ground station has taken control: ``standby``. So does a vehicle on the ground (status STANDBY).
- ``standby``: the filter runs and the estimate is still sent (the vehicle flies its modes on it), but the
  policy does not; the setpoint stream goes on with ``α(x̂)`` as a keep-alive, so that Offboard can be
  given back (PX4 refuses it without a stream), and is not flown. A HEARTBEAT showing Offboard again:
  ``in_control``. The companion never asks for Offboard back itself.

Every change is returned as a sentence for the companion to log and send as STATUSTEXT.
"""

from __future__ import annotations

from dualnav.link.contract import mavlink
from dualnav.link.flight_modes import FLIGHT_MODES, flight_mode_name

__all__ = ["OffboardControl", "ACQUIRING", "IN_CONTROL", "STANDBY"]

ACQUIRING, IN_CONTROL, STANDBY = "acquiring", "in_control", "standby"


class OffboardControl:
    """The companion's offboard state (module docstring). ``flying``: the policy runs."""

    def __init__(self, retry_ms: int = 1000):
        self.retry_ms = int(retry_ms)
        self.state = ACQUIRING
        self.vehicle_mode: str | None = None
        self.requests = 0
        self.refusals = 0
        self.handovers = 0  # times a ground station took control away
        self._last_request_ms: int | None = None

    @property
    def flying(self) -> bool:
        return self.state != STANDBY

    def request_due(self, t_ms: int) -> bool:
        """Should the companion ask for Offboard now (it has just sent a setpoint stamped ``t_ms``)?"""
        if self.state != ACQUIRING or self.vehicle_mode == "Offboard":
            return False
        if self._last_request_ms is not None and t_ms - self._last_request_ms < self.retry_ms:
            return False
        self._last_request_ms = int(t_ms)
        self.requests += 1
        return True

    def on_heartbeat(self, custom_mode: int, system_status: int) -> str | None:
        """The vehicle's HEARTBEAT; a sentence when the state changes."""
        mode = flight_mode_name(int(custom_mode))
        self.vehicle_mode = mode
        offboard = int(custom_mode) == FLIGHT_MODES["Offboard"]
        if self.state == ACQUIRING and offboard:
            self.state = IN_CONTROL
            return "vehicle in Offboard: the companion flies it"
        if self.state != STANDBY and system_status == mavlink.MAV_STATE_STANDBY:
            self.state = STANDBY
            return f"vehicle on the ground ({mode}): the companion stands by"
        if self.state == IN_CONTROL and not offboard and system_status != mavlink.MAV_STATE_CRITICAL:
            self.state = STANDBY
            self.handovers += 1
            return f"vehicle switched to {mode}: control taken away, the companion stands by"
        if self.state == STANDBY and offboard:
            self.state = IN_CONTROL
            return "Offboard given back: the companion flies again"
        return None

    def on_ack(self, command: int, result: int) -> str | None:
        """A COMMAND_ACK from the vehicle; a sentence when it refused the Offboard request."""
        if command != mavlink.MAV_CMD_DO_SET_MODE or result == mavlink.MAV_RESULT_ACCEPTED:
            return None
        self.refusals += 1
        return f"the vehicle refused Offboard (MAV_RESULT {result}); asking again in {self.retry_ms / 1000:g} s"
