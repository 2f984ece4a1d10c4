"""The vehicle's autopilot logic: which acceleration is in force, and the setpoint-loss failsafe.

The plant (``sim.jsbsim_plant``) turns an acceleration ``u`` into force so that ``v' = u - c v``;
this module decides ``u``:

- offboard: the latest accepted setpoint, clamped to ``||u|| <= U_max``
  (``clamp_norm(u) = u · min(1, U_max/||u||)``), while it is at most ``setpoint_timeout_s`` old;
- failsafe (no valid setpoint for ``setpoint_timeout_s`` of sim time, as PX4's ``COM_OF_LOSS_T``):
  brake, ``u = -k_v v``, until ``||v|| < v_hold``, then hold the point reached,
  ``u = -k_p (p - p_hold) - k_d v``, both clamped to ``U_max``;
- a fresh setpoint ends the failsafe and control resumes.

Transitions are returned as events for the vehicle to log and announce (STATUSTEXT).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["clamp_norm", "brake_command", "hold_command", "Autopilot", "AutopilotEvent"]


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


@dataclass(frozen=True)
class AutopilotEvent:
    """A mode change: ``kind`` is ``"failsafe"`` or ``"resumed"``."""

    time_s: float
    kind: str
    text: str


class Autopilot:
    """Chooses the acceleration in force from the accepted setpoints and the failsafe state."""

    def __init__(self, u_max: float, setpoint_timeout_s: float = 1.0, hold_speed_m_s: float = 0.3):
        self.u_max = float(u_max)
        self.setpoint_timeout_s = float(setpoint_timeout_s)
        self.hold_speed_m_s = float(hold_speed_m_s)
        self.setpoint: np.ndarray | None = None
        self.setpoint_time_s: float | None = None
        self.failsafe = False
        self.failsafe_count = 0
        self._hold_point: np.ndarray | None = None

    def accept_setpoint(self, time_s: float, u_ned: np.ndarray) -> None:
        """Record a validated setpoint received at sim time ``time_s``."""
        self.setpoint = clamp_norm(u_ned, self.u_max)
        self.setpoint_time_s = float(time_s)

    def command(self, time_s: float, state: np.ndarray) -> tuple[np.ndarray, list[AutopilotEvent]]:
        """The acceleration to hold from ``time_s`` on, and any mode changes it caused. state: (6,)."""
        events: list[AutopilotEvent] = []
        fresh = (self.setpoint_time_s is not None
                 and time_s - self.setpoint_time_s <= self.setpoint_timeout_s + 1e-9)
        if fresh and self.failsafe:
            self.failsafe = False
            self._hold_point = None
            events.append(AutopilotEvent(time_s, "resumed", "setpoints resumed: offboard control restored"))
        elif not fresh and not self.failsafe and self.setpoint_time_s is not None:
            self.failsafe = True
            self.failsafe_count += 1
            age = time_s - self.setpoint_time_s
            events.append(AutopilotEvent(time_s, "failsafe",
                                         f"FAILSAFE: no setpoint for {age:.1f} s, braking and holding"))
        if self.setpoint_time_s is None:
            # Before the first setpoint the vehicle holds its start (not a failsafe: it never had control).
            return self._brake_or_hold(state), events
        if self.failsafe:
            return self._brake_or_hold(state), events
        return self.setpoint.copy(), events

    def _brake_or_hold(self, state: np.ndarray) -> np.ndarray:
        position, velocity = np.asarray(state[:3]), np.asarray(state[3:6])
        if self._hold_point is None and np.linalg.norm(velocity) < self.hold_speed_m_s:
            self._hold_point = position.copy()
        if self._hold_point is None:
            return brake_command(velocity, self.u_max)
        return hold_command(position, velocity, self._hold_point, self.u_max)
