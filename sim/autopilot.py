"""The vehicle's autopilot logic: which acceleration is in force, and the failsafes.

The plant (``sim.jsbsim_plant``) turns an acceleration ``u`` into force so that ``v' = u - c v``;
this module decides ``u``. Modes (``truth.csv``'s ``autopilot_mode`` carries the code; the HEARTBEAT shows
them as PX4's modes, ``sim.vehicle.PX4_MODE_OF``: Offboard, Hold for both failsafe holds, Land):

- ``OFFBOARD`` (0): the latest accepted setpoint, clamped to ``||u|| <= U_max``
  (``clamp_norm(u) = u · min(1, U_max/||u||)``), while it is at most ``setpoint_timeout_s`` old;
- ``SETPOINT_LOSS`` (1): no valid setpoint for ``setpoint_timeout_s`` of sim time (PX4's
  ``COM_OF_LOSS_T``): brake, ``u = -k_v v``, until ``||v|| < v_hold``, then hold the point reached,
  ``u = -k_p (p - p_hold) - k_d v``, both clamped to ``U_max``;
- ``COMPANION_LOST`` (2): no companion HEARTBEAT for ``heartbeat_timeout_s`` of sim time: brake and
  hold as above;
- ``LAND`` (3): ``land_after_s`` after the companion was lost (if ``land_on_companion_loss``): hold
  the horizontal position and descend at ``v_land``, ``u_d = c v_land + k_d (v_land - v_d)`` (the
  first term holds the descent rate against the damping), clamped to ``U_max``; the flight ends when
  the vehicle is on the ground.

With ``recovery`` (the mission's ``link.failsafe_recovery``), a fresh setpoint while the companion's
heartbeat is fresh ends any failsafe and control resumes; without it a failsafe is final (it can
still escalate from setpoint loss to companion loss to landing). Transitions are returned as
events for the vehicle to log and announce (STATUSTEXT, and HEARTBEAT ``system_status`` CRITICAL).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["clamp_norm", "brake_command", "hold_command", "land_command", "Autopilot", "AutopilotEvent",
           "OFFBOARD", "SETPOINT_LOSS", "COMPANION_LOST", "LAND", "MODE_NAMES"]

OFFBOARD, SETPOINT_LOSS, COMPANION_LOST, LAND = 0, 1, 2, 3
MODE_NAMES = {OFFBOARD: "offboard", SETPOINT_LOSS: "setpoint-loss hold", COMPANION_LOST: "companion-lost hold",
              LAND: "land"}


def clamp_norm(u: np.ndarray, u_max: float) -> np.ndarray:
    """``u · min(1, U_max/||u||)``: the closest admissible acceleration in the same direction."""
    u = np.asarray(u, dtype=float)
    norm = float(np.linalg.norm(u))
    return u if norm <= u_max else u * (u_max / norm)


def brake_command(velocity: np.ndarray, u_max: float, k_v: float = 0.5) -> np.ndarray:
    """``u = clamp(-k_v v)``: decelerate towards zero velocity."""
    return clamp_norm(-k_v * np.asarray(velocity, dtype=float), u_max)


def hold_command(position: np.ndarray, velocity: np.ndarray, hold_point: np.ndarray, u_max: float,
                 k_p: float = 0.05, k_d: float = 0.5) -> np.ndarray:
    """``u = clamp(-k_p (p - p_hold) - k_d v)``: hold a point (overdamped with the plant's own ``c``)."""
    return clamp_norm(-k_p * (np.asarray(position) - hold_point) - k_d * np.asarray(velocity), u_max)


def land_command(position: np.ndarray, velocity: np.ndarray, hold_point: np.ndarray, u_max: float,
                 land_speed_m_s: float, damping_c: float, k_p: float = 0.05, k_d: float = 0.5) -> np.ndarray:
    """Hold ``(n, e)`` of ``hold_point`` and descend at ``v_land``:
    ``u_ne = -k_p (p - p_hold)_ne - k_d v_ne``, ``u_d = c v_land + k_d (v_land - v_d)``, clamped."""
    position, velocity = np.asarray(position, dtype=float), np.asarray(velocity, dtype=float)
    u = np.empty(3)
    u[:2] = -k_p * (position[:2] - hold_point[:2]) - k_d * velocity[:2]
    u[2] = damping_c * land_speed_m_s + k_d * (land_speed_m_s - velocity[2])
    return clamp_norm(u, u_max)


@dataclass(frozen=True)
class AutopilotEvent:
    """A mode change: ``kind`` is ``"failsafe"`` (entering or escalating one) or ``"resumed"``."""

    time_s: float
    kind: str
    text: str
    mode: int = OFFBOARD


class Autopilot:
    """Chooses the acceleration in force from the accepted setpoints, the companion's heartbeats and
    the failsafe state (all times are sim time)."""

    def __init__(self, u_max: float, setpoint_timeout_s: float = 1.0, hold_speed_m_s: float = 0.3,
                 heartbeat_timeout_s: float = 5.0, land_on_companion_loss: bool = True, land_after_s: float = 60.0,
                 land_speed_m_s: float = 1.0, recovery: bool = True, damping_c: float = 0.1):
        self.u_max = float(u_max)
        self.setpoint_timeout_s = float(setpoint_timeout_s)
        self.hold_speed_m_s = float(hold_speed_m_s)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.land_on_companion_loss = bool(land_on_companion_loss)
        self.land_after_s = float(land_after_s)
        self.land_speed_m_s = float(land_speed_m_s)
        self.recovery = bool(recovery)
        self.damping_c = float(damping_c)
        self.setpoint: np.ndarray | None = None
        self.setpoint_time_s: float | None = None
        self.heartbeat_time_s: float | None = None
        self.mode = OFFBOARD
        self.failsafe_count = 0
        self.mode_counts: dict[str, int] = {}
        self._lost_since_s: float | None = None
        self._hold_point: np.ndarray | None = None

    @property
    def failsafe(self) -> bool:
        return self.mode != OFFBOARD

    def accept_setpoint(self, time_s: float, u_ned: np.ndarray) -> None:
        """Record a validated setpoint received at sim time ``time_s``."""
        self.setpoint = clamp_norm(u_ned, self.u_max)
        self.setpoint_time_s = float(time_s)

    def note_heartbeat(self, time_s: float) -> None:
        """Record a HEARTBEAT from the companion received at sim time ``time_s``."""
        self.heartbeat_time_s = float(time_s)

    def _enter(self, time_s: float, mode: int, text: str, events: list) -> None:
        if self.mode == OFFBOARD:
            self.failsafe_count += 1
        self.mode = mode
        name = MODE_NAMES[mode]
        self.mode_counts[name] = self.mode_counts.get(name, 0) + 1
        events.append(AutopilotEvent(time_s, "failsafe", text, mode))

    def command(self, time_s: float, state: np.ndarray) -> tuple[np.ndarray, list[AutopilotEvent]]:
        """The acceleration to hold from ``time_s`` on, and any mode changes it caused. state: (6,)."""
        events: list[AutopilotEvent] = []
        eps = 1e-9
        fresh = (self.setpoint_time_s is not None
                 and time_s - self.setpoint_time_s <= self.setpoint_timeout_s + eps)
        hb_age = None if self.heartbeat_time_s is None else time_s - self.heartbeat_time_s
        hb_lost = hb_age is not None and hb_age > self.heartbeat_timeout_s + eps
        if self.mode != OFFBOARD and self.recovery and fresh and not hb_lost:
            self.mode = OFFBOARD
            self._hold_point = None
            self._lost_since_s = None
            events.append(AutopilotEvent(time_s, "resumed", "link restored: offboard control resumed", OFFBOARD))
        if hb_lost and self.mode in (OFFBOARD, SETPOINT_LOSS):
            self._lost_since_s = time_s
            self._enter(time_s, COMPANION_LOST, f"FAILSAFE: no companion heartbeat for {hb_age:.1f} s, holding",
                        events)
        elif self.mode == OFFBOARD and self.setpoint_time_s is not None and not fresh:
            age = time_s - self.setpoint_time_s
            self._enter(time_s, SETPOINT_LOSS, f"FAILSAFE: no setpoint for {age:.1f} s, braking and holding", events)
        if (self.mode == COMPANION_LOST and self.land_on_companion_loss
                and time_s - self._lost_since_s >= self.land_after_s - eps):
            self._enter(time_s, LAND, f"FAILSAFE: companion lost for {time_s - self._lost_since_s:.0f} s, landing",
                        events)
        if self.setpoint_time_s is None and self.mode == OFFBOARD:
            # Before the first setpoint the vehicle holds its start (not a failsafe: it never had control).
            return self._brake_or_hold(state), events
        if self.mode == LAND:
            position, velocity = np.asarray(state[:3]), np.asarray(state[3:6])
            if self._hold_point is None:
                self._hold_point = position.copy()
            return land_command(position, velocity, self._hold_point, self.u_max, self.land_speed_m_s,
                                self.damping_c), events
        if self.mode != OFFBOARD:
            return self._brake_or_hold(state), events
        return self.setpoint.copy(), events

    def _brake_or_hold(self, state: np.ndarray) -> np.ndarray:
        position, velocity = np.asarray(state[:3]), np.asarray(state[3:6])
        if self._hold_point is None and np.linalg.norm(velocity) < self.hold_speed_m_s:
            self._hold_point = position.copy()
        if self._hold_point is None:
            return brake_command(velocity, self.u_max)
        return hold_command(position, velocity, self._hold_point, self.u_max)
