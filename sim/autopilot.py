"""The vehicle's autopilot logic: which acceleration is in force, the commanded modes and the failsafes.

The plant (``sim.jsbsim_plant``) turns an acceleration ``u`` into force so that ``v' = u - c v``;
this module decides ``u``. Modes (``truth.csv``'s ``autopilot_mode`` carries the code; the HEARTBEAT shows
them as PX4's modes, ``sim.vehicle.PX4_MODE_OF``):

- ``HOLD`` (4, PX4's Hold): the mode the vehicle starts in, and the one a ground station selects to
  take control: brake, ``u = -k_v v``, until ``||v|| < v_hold``, then hold the point reached,
  ``u = -k_p (p - p_hold) - k_d v``, both clamped to ``U_max``; or, after a reposition
  (:meth:`Autopilot.reposition`, MAV_CMD_DO_REPOSITION), fly to the given point on the position estimate
  as RETURN does and hold there;
- ``OFFBOARD`` (0): the latest accepted setpoint, clamped to ``||u|| <= U_max``
  (``clamp_norm(u) = u · min(1, U_max/||u||)``). Entered only the PX4 way (:meth:`Autopilot.request_mode`):
  the companion streams setpoints, then asks for OFFBOARD (MAV_CMD_DO_SET_MODE); without a setpoint at
  most ``setpoint_timeout_s`` old the request is refused. Setpoints that arrive in any other mode are
  kept (they are the stream a later OFFBOARD request needs) but not flown;
- ``RETURN`` (5, PX4's Return): fly to the home point on the vehicle's position estimate (the
  companion's fix, :meth:`Autopilot.note_estimate`, dead-reckoned with the vehicle's velocity since it was
  stamped) at the higher of the current and the home altitude, at ``cruise_speed_m_s``:
  ``u_ne = c v_ne + k_v (v* - v_ne)`` with ``v* = min(v_cruise, k_p ||p_home - p̂||) (p_home - p̂)/||·||``,
  ``u_d = c v_d + k_v (k_p (d* - d̂) - v_d)``, clamped; within ``acceptance_radius_m`` of home it lands.
  Refused without a fresh estimate; if the estimate goes stale on the way, it lands where it is;
- ``MISSION`` (6, PX4's Mission): the autopilot flies the uploaded mission itself, on the same position
  estimate and with the same controller as RETURN, to :attr:`Autopilot.mission_goal`, which the vehicle
  sets item by item (:mod:`sim.vehicle`); no dual control here: the companion only estimates. Refused
  without a fresh estimate; if the estimate goes stale it lands where it is;
- ``LAND`` (3): hold the horizontal position and descend at ``v_land``,
  ``u_d = c v_land + k_d (v_land - v_d)`` (the first term holds the descent rate against the damping),
  clamped to ``U_max``; the flight ends when the vehicle is on the ground;
- failsafes, in OFFBOARD only (in the other modes the autopilot, not the companion, flies):
  ``SETPOINT_LOSS`` (1): no valid setpoint for ``setpoint_timeout_s`` of sim time (PX4's
  ``COM_OF_LOSS_T``): brake and hold as in HOLD; ``COMPANION_LOST`` (2): no companion HEARTBEAT for
  ``heartbeat_timeout_s``: brake and hold; then ``LAND`` ``land_after_s`` after the companion was lost
  (if ``land_on_companion_loss``).

With ``recovery`` (the mission's ``link.failsafe_recovery``), a fresh setpoint while the companion's
heartbeat is fresh ends a failsafe and control returns to the companion; without it a failsafe is final
(it can still escalate from setpoint loss to companion loss to landing, and a ground station can still
select HOLD, RETURN or LAND). A mode a ground station selected is never left on the companion's
account: only an OFFBOARD request gives it control back. Transitions are returned as events for the
vehicle to log and announce (STATUSTEXT, and HEARTBEAT ``system_status`` CRITICAL in a failsafe).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["clamp_norm", "brake_command", "hold_command", "land_command", "return_command", "Autopilot",
           "AutopilotEvent", "ModeRequest", "OFFBOARD", "SETPOINT_LOSS", "COMPANION_LOST", "LAND", "HOLD", "RETURN",
           "MISSION", "MODE_NAMES", "FAILSAFE_MODES"]

OFFBOARD, SETPOINT_LOSS, COMPANION_LOST, LAND, HOLD, RETURN, MISSION = 0, 1, 2, 3, 4, 5, 6
MODE_NAMES = {OFFBOARD: "offboard", SETPOINT_LOSS: "setpoint-loss hold", COMPANION_LOST: "companion-lost hold",
              LAND: "land", HOLD: "hold", RETURN: "return", MISSION: "mission"}
#: The modes only a failsafe enters (LAND is also a mode a ground station selects).
FAILSAFE_MODES = frozenset({SETPOINT_LOSS, COMPANION_LOST})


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


def return_command(position: np.ndarray, velocity: np.ndarray, goal: np.ndarray, u_max: float, damping_c: float,
                   cruise_speed_m_s: float, k_p: float = 0.05, k_v: float = 0.5) -> np.ndarray:
    """Fly to ``goal`` (n, e, d) at most at ``v_cruise``: a velocity command
    ``v* = min(v_cruise, k_p ||g - p||) (g - p)/||g - p||`` (horizontal; vertically ``k_p (g_d - p_d)``)
    tracked with the damping compensated, ``u = c v + k_v (v* - v)``, clamped to ``U_max``."""
    position, velocity, goal = (np.asarray(a, dtype=float) for a in (position, velocity, goal))
    offset = goal[:2] - position[:2]
    distance = float(np.linalg.norm(offset))
    v_star = np.zeros(3)
    if distance > 0.0:
        v_star[:2] = offset * (min(cruise_speed_m_s, k_p * distance) / distance)
    v_star[2] = float(np.clip(k_p * (goal[2] - position[2]), -cruise_speed_m_s, cruise_speed_m_s))
    return clamp_norm(damping_c * velocity + k_v * (v_star - velocity), u_max)


@dataclass(frozen=True)
class AutopilotEvent:
    """A mode change: ``kind`` is ``"failsafe"`` (entering or escalating one), ``"resumed"`` (a failsafe
    ended, the companion flies again) or ``"mode"`` (a commanded change, or the autopilot's own step such as
    RETURN landing at home)."""

    time_s: float
    kind: str
    text: str
    mode: int = OFFBOARD


@dataclass(frozen=True)
class ModeRequest:
    """The outcome of :meth:`Autopilot.request_mode`: ``accepted``, and why not (``problem``)."""

    accepted: bool
    problem: str = ""


class Autopilot:
    """Chooses the acceleration in force from the mode, the accepted setpoints, the companion's heartbeats
    and estimates, and the failsafe state (all times are sim time)."""

    def __init__(self, u_max: float, setpoint_timeout_s: float = 1.0, hold_speed_m_s: float = 0.3,
                 heartbeat_timeout_s: float = 5.0, land_on_companion_loss: bool = True, land_after_s: float = 60.0,
                 land_speed_m_s: float = 1.0, recovery: bool = True, damping_c: float = 0.1,
                 cruise_speed_m_s: float = 10.0, acceptance_radius_m: float = 10.0, estimate_stale_s: float = 5.0):
        self.u_max = float(u_max)
        self.setpoint_timeout_s = float(setpoint_timeout_s)
        self.hold_speed_m_s = float(hold_speed_m_s)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.land_on_companion_loss = bool(land_on_companion_loss)
        self.land_after_s = float(land_after_s)
        self.land_speed_m_s = float(land_speed_m_s)
        self.recovery = bool(recovery)
        self.damping_c = float(damping_c)
        self.cruise_speed_m_s = float(cruise_speed_m_s)
        self.acceptance_radius_m = float(acceptance_radius_m)
        self.estimate_stale_s = float(estimate_stale_s)
        self.setpoint: np.ndarray | None = None
        self.setpoint_time_s: float | None = None
        self.heartbeat_time_s: float | None = None
        self.estimate_time_s: float | None = None
        self.estimate_position: np.ndarray | None = None
        self.home: np.ndarray | None = None
        self.mode = HOLD
        self.failsafe_count = 0
        self.mode_counts: dict[str, int] = {}
        self._failsafe = False
        self._recoverable = False
        self._lost_since_s: float | None = None
        self._hold_point: np.ndarray | None = None
        self._return_goal: np.ndarray | None = None
        #: MISSION's goal (n, e, d), set by the vehicle from the current mission item (None: hold)
        self.mission_goal: np.ndarray | None = None
        #: HOLD's goal after a reposition (None: hold where the vehicle stopped)
        self.hold_goal: np.ndarray | None = None

    @property
    def failsafe(self) -> bool:
        """In a failsafe (a hold or a landing the autopilot chose because the companion failed)."""
        return self._failsafe

    def accept_setpoint(self, time_s: float, u_ned: np.ndarray) -> None:
        """Record a validated setpoint received at sim time ``time_s``."""
        self.setpoint = clamp_norm(u_ned, self.u_max)
        self.setpoint_time_s = float(time_s)

    def note_heartbeat(self, time_s: float) -> None:
        """Record a HEARTBEAT from the companion received at sim time ``time_s``."""
        self.heartbeat_time_s = float(time_s)

    def note_estimate(self, time_s: float, position_ned: np.ndarray) -> None:
        """Record the companion's position fix (ODOMETRY) stamped ``time_s``: the vehicle's position estimate."""
        position = np.asarray(position_ned, dtype=float)
        if position.shape == (3,) and np.all(np.isfinite(position)) and math.isfinite(time_s):
            if self.estimate_time_s is None or time_s >= self.estimate_time_s:
                self.estimate_time_s, self.estimate_position = float(time_s), position.copy()
            if self.home is None:  # as PX4: home is where the position estimate first put the vehicle
                self.home = position.copy()

    def set_home(self, position_ned: np.ndarray) -> None:
        """The home point RETURN flies to (by default the first position estimate, :meth:`note_estimate`)."""
        self.home = np.asarray(position_ned, dtype=float).copy()

    def _setpoint_fresh(self, time_s: float) -> bool:
        return (self.setpoint_time_s is not None
                and time_s - self.setpoint_time_s <= self.setpoint_timeout_s + 1e-9)

    def estimate_fresh(self, time_s: float) -> bool:
        """Is there a position estimate at most ``estimate_stale_s`` old?"""
        return self.estimate_time_s is not None and time_s - self.estimate_time_s <= self.estimate_stale_s + 1e-9

    def position_estimate(self, time_s: float, velocity: np.ndarray) -> np.ndarray | None:
        """``p̂ = p_fix + v (t - t_fix)``: the companion's fix dead-reckoned with the vehicle's velocity."""
        if not self.estimate_fresh(time_s):
            return None
        assert self.estimate_time_s is not None and self.estimate_position is not None  # fresh: both noted
        return self.estimate_position + np.asarray(velocity, dtype=float) * (time_s - self.estimate_time_s)

    def request_mode(self, time_s: float, mode: int) -> ModeRequest:
        """A mode change asked for over MAVLink (MAV_CMD_DO_SET_MODE, NAV_LAND, NAV_RETURN_TO_LAUNCH):
        OFFBOARD needs a setpoint at most ``setpoint_timeout_s`` old (and, in a failsafe, ``recovery``);
        RETURN needs a home and a fresh position estimate; HOLD and LAND are always granted. A granted
        request ends any failsafe; the caller announces it."""
        if mode == OFFBOARD:
            if not self._setpoint_fresh(time_s):
                return ModeRequest(False, "no offboard setpoint stream")
            if self._failsafe and self._recoverable and not self.recovery:
                return ModeRequest(False, "failsafe is final (link.failsafe_recovery is off)")
        elif mode in (RETURN, MISSION):
            if mode == RETURN and self.home is None:
                return ModeRequest(False, "no home position")
            if not self.estimate_fresh(time_s):
                return ModeRequest(False, "no position estimate")
        elif mode not in (HOLD, LAND):
            return ModeRequest(False, f"mode {mode} is not one this vehicle flies")
        if mode != self.mode or self._failsafe:
            self._set_mode(mode)
        return ModeRequest(True)

    def reposition(self, time_s: float, goal_ned: np.ndarray) -> ModeRequest:
        """MAV_CMD_DO_REPOSITION: HOLD at ``goal_ned`` (n, e, d), flown to on the position estimate; refused
        without a fresh estimate."""
        goal = np.asarray(goal_ned, dtype=float)
        if goal.shape != (3,) or not np.all(np.isfinite(goal)):
            return ModeRequest(False, "the position is not finite")
        if not self.estimate_fresh(time_s):
            return ModeRequest(False, "no position estimate")
        self._set_mode(HOLD)
        self._hold_point = None
        self.hold_goal = goal.copy()
        return ModeRequest(True)

    def _set_mode(self, mode: int) -> None:
        self.hold_goal = None
        if mode != self.mode:
            self._hold_point = None
            self._return_goal = None
        self.mode = mode
        self._failsafe = False
        self._lost_since_s = None

    def _enter(self, time_s: float, mode: int, text: str, events: list, recoverable: bool = True) -> None:
        """Enter (or escalate) a failsafe; ``recoverable``: the companion's failure caused it, so with
        ``recovery`` its return ends it (a failsafe in a ground station's mode is not the companion's)."""
        if not self._failsafe:
            self.failsafe_count += 1
            self._recoverable = recoverable
        self.mode = mode
        self._failsafe = True
        name = MODE_NAMES[mode]
        self.mode_counts[name] = self.mode_counts.get(name, 0) + 1
        events.append(AutopilotEvent(time_s, "failsafe", text, mode))

    def command(self, time_s: float, state: np.ndarray) -> tuple[np.ndarray, list[AutopilotEvent]]:
        """The acceleration to hold from ``time_s`` on, and any mode changes it caused. state: (6,)."""
        events: list[AutopilotEvent] = []
        eps = 1e-9
        fresh = self._setpoint_fresh(time_s)
        hb_age = None if self.heartbeat_time_s is None else time_s - self.heartbeat_time_s
        hb_lost = hb_age is not None and hb_age > self.heartbeat_timeout_s + eps
        if self._failsafe and self._recoverable and self.recovery and fresh and not hb_lost:
            self._set_mode(OFFBOARD)
            events.append(AutopilotEvent(time_s, "resumed", "link restored: offboard control resumed", OFFBOARD))
        if self.mode == OFFBOARD or (self._failsafe and self._recoverable):
            if hb_lost and self.mode in (OFFBOARD, SETPOINT_LOSS):
                self._lost_since_s = time_s
                self._enter(time_s, COMPANION_LOST, f"FAILSAFE: no companion heartbeat for {hb_age:.1f} s, holding",
                            events)
            elif self.mode == OFFBOARD and not fresh:
                age = math.inf if self.setpoint_time_s is None else time_s - self.setpoint_time_s
                self._enter(time_s, SETPOINT_LOSS, f"FAILSAFE: no setpoint for {age:.1f} s, braking and holding",
                            events)
            if self.mode == COMPANION_LOST and self.land_on_companion_loss:
                lost_since_s = self._lost_since_s
                assert lost_since_s is not None  # set on entering COMPANION_LOST, cleared only on leaving it
                if time_s - lost_since_s >= self.land_after_s - eps:
                    self._enter(time_s, LAND, f"FAILSAFE: companion lost for {time_s - lost_since_s:.0f} s, "
                                "landing", events)
        position, velocity = np.asarray(state[:3], dtype=float), np.asarray(state[3:6], dtype=float)
        if self.mode == RETURN:
            u = self._return(time_s, position, velocity, events)
            if u is not None:
                return u, events
        if self.mode == MISSION:
            estimate = self.position_estimate(time_s, velocity)
            if estimate is None:
                self._enter(time_s, LAND, "FAILSAFE: no position estimate in the mission, landing", events,
                            recoverable=False)
            elif self.mission_goal is not None:
                return return_command(estimate, velocity, self.mission_goal, self.u_max, self.damping_c,
                                      self.cruise_speed_m_s), events
        if self.mode == LAND:
            if self._hold_point is None:
                self._hold_point = position.copy()
            return land_command(position, velocity, self._hold_point, self.u_max, self.land_speed_m_s,
                                self.damping_c), events
        if self.mode == OFFBOARD:
            assert self.setpoint is not None  # OFFBOARD is entered only with a fresh setpoint
            return self.setpoint.copy(), events
        if self.mode == HOLD and self.hold_goal is not None:
            estimate = self.position_estimate(time_s, velocity)
            if estimate is not None:
                return return_command(estimate, velocity, self.hold_goal, self.u_max, self.damping_c,
                                      self.cruise_speed_m_s), events
            self.hold_goal = None  # the estimate went stale: hold where the vehicle is
        return self._brake_or_hold(state), events

    def _return(self, time_s: float, position: np.ndarray, velocity: np.ndarray, events: list) -> np.ndarray | None:
        """RETURN's acceleration, or None after it handed over to LAND (at home, or without an estimate)."""
        estimate = self.position_estimate(time_s, velocity)
        if estimate is None:
            self._enter(time_s, LAND, "FAILSAFE: no position estimate on the way home, landing", events,
                        recoverable=False)
            return None
        if self._return_goal is None:
            assert self.home is not None  # RETURN is granted only with a home, which is never unset
            self._return_goal = np.array([self.home[0], self.home[1], min(self.home[2], estimate[2])])
        if np.linalg.norm(self._return_goal[:2] - estimate[:2]) <= self.acceptance_radius_m:
            self._set_mode(LAND)
            events.append(AutopilotEvent(time_s, "mode", "Return: at home (estimate), landing", LAND))
            return None
        return return_command(estimate, velocity, self._return_goal, self.u_max, self.damping_c, self.cruise_speed_m_s)

    def _brake_or_hold(self, state: np.ndarray) -> np.ndarray:
        position, velocity = np.asarray(state[:3]), np.asarray(state[3:6])
        if self._hold_point is None and np.linalg.norm(velocity) < self.hold_speed_m_s:
            self._hold_point = position.copy()
        if self._hold_point is None:
            return brake_command(velocity, self.u_max)
        return hold_command(position, velocity, self._hold_point, self.u_max)
