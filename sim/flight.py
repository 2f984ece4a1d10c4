"""One SITL flight: JSBSim truth, sensors, the vehicle's MAVLink endpoint, lockstep or real time.

The loop advances in frames (the greatest common divisor of the sensor and control periods, 100 ms
by default). At the start of each frame, at sim time ``t``:

1. echo the acceleration that was in force over the previous frame (POSITION_TARGET_LOCAL_NED),
   then send the sensor readings due at ``t`` (ALTITUDE, LOCAL_POSITION_NED), and the 1 Hz
   HEARTBEAT;
2. in lockstep, wait (up to ``link.lockstep_timeout_s`` of wall time) until the companion has
   answered the newest reading that reached it with a setpoint stamped at least as new, so results
   do not depend on machine speed (with the link-fault layer, "reached" and "answered" are what
   went on the wire before the faults: the sim waits for the companion's computation, never for a
   packet the layer dropped or holds); at a control tick, log the truth;
3. drain the socket and act on what arrived; stop if the companion reports the estimate inside
   the target set ``C``, if the vehicle hit the ground, or at the time limit;
4. let the autopilot choose the acceleration (setpoint, or the failsafe's brake and hold), let
   JSBSim integrate the frame, and add the frame's process noise ``ξ ~ N(0, (δ/Δ) diag(σp², σv²))``
   to the state (see :mod:`sim.disturbance`);
5. in real time, wait until the wall clock reaches the frame's end over ``sim.realtime_factor``; in
   lockstep with ``sim.lockstep_max_speed``, likewise over that cap (lockstep, but never faster), and over
   :data:`CATCH_UP_SPEED` while the sim flies around a companion that missed a deadline.

A companion that misses a lockstep deadline is flown around: the sim stops waiting until the
companion answers again (at most :data:`CATCH_UP_SPEED` times real time meanwhile, so that it can
catch up), and the failsafes do their work in sim time. In ``LAND`` (a failsafe's, a
ground station's or RETURN's last leg) the vehicle is on the ground within ``TOUCHDOWN_M`` of it
(``end_reason = "landed"``): it stays there, telemetry going on, until it is disarmed (a
MAV_CMD_COMPONENT_ARM_DISARM, or ``COM_DISARM_LAND`` seconds after touchdown, 2 s by default, as PX4),
and the flight ends then.

With ``[link.faults]`` the vehicle's endpoint runs both directions through :mod:`sim.link_faults`
on the fault clock: sim time in lockstep; in real time, the wall time since the start times the
real-time factor, so that delays are timed between frames too.
"""

from __future__ import annotations

import contextlib
import logging
import math
import select
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dualnav.link.contract import mavlink
from dualnav.link.mission_items import MissionItem
from dualnav.missions import Mission, seed_streams
from dualnav.sim.autopilot import LAND, Autopilot
from dualnav.sim.disturbance import draw_process_noise
from dualnav.sim.jsbsim_plant import JSBSimPlant
from dualnav.sim.link_faults import FaultyChannel
from dualnav.sim.mavlink_endpoint import UdpEndpoint
from dualnav.sim.sensors import altimeter_reading, height_above_terrain, velocity_reading
from dualnav.link.log_files import RowLog, WriteFailures
from dualnav.link.tlog import TlogWriter
from dualnav.link.signing import load_signing_key, setup_signing
from dualnav.link.signing_state import SigningStateFile
from dualnav.sim.vehicle import OBSERVER_MSGIDS, SetpointTap, VehicleProtocol
from dualnav.terrain.terrain_map import GeodeticOrigin

__all__ = ["Flight", "FlightOutcome", "true_start_state", "mission_items", "TRUTH_COLUMNS", "ESTIMATE_COLUMNS",
           "CATCH_UP_SPEED", "frame_pace",
           "TOUCHDOWN_M"]

#: Height above the terrain at which a landing vehicle is on the ground, m.
TOUCHDOWN_M = 1.0

log = logging.getLogger(__name__)


TRUTH_COLUMNS = ("t_s", "north_m", "east_m", "down_m", "vn_m_s", "ve_m_s", "vd_m_s",
                 "un_m_s2", "ue_m_s2", "ud_m_s2", "autopilot_mode", "height_above_terrain_m")

#: ``estimates.csv``: the companion's published estimate (ODOMETRY) and the covariance entries shown.
ESTIMATE_COLUMNS = ("t_s", "north_m", "east_m", "down_m", "vn_m_s", "ve_m_s", "vd_m_s",
                    "var_nn_m2", "cov_ne_m2", "var_ee_m2", "var_dd_m2")


def truth_row_text(row) -> str:
    """One ``truth.csv`` line: floats with 6 decimals, integers (the autopilot mode) as they are."""
    return ",".join(f"{v:.6f}" if isinstance(v, float) else str(v) for v in row)


def estimate_row_text(t_s: float, mean, cov) -> str:
    """One ``estimates.csv`` line (:data:`ESTIMATE_COLUMNS`): time with 3 decimals, the rest ``%.6g``."""
    cov = np.asarray(cov, dtype=float).reshape(6, 6)
    row = [t_s, *np.asarray(mean, dtype=float)[:6], cov[0, 0], cov[0, 1], cov[1, 1], cov[2, 2]]
    return ",".join(f"{v:.6g}" if i else f"{v:.3f}" for i, v in enumerate(row))


_WAYPOINT_COMMANDS = {"waypoint": mavlink.MAV_CMD_NAV_WAYPOINT, "loiter": mavlink.MAV_CMD_NAV_LOITER_TIME,
                      "land": mavlink.MAV_CMD_NAV_LAND, "return": mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH}


def mission_items(mission: Mission, origin: GeodeticOrigin) -> list[MissionItem]:
    """The mission file's ``[[waypoints]]`` as the MAVLink mission items the vehicle starts with."""
    items = []
    for seq, waypoint in enumerate(mission.waypoints):
        command = _WAYPOINT_COMMANDS[waypoint.kind]
        if waypoint.position_ned_m is None:
            items.append(MissionItem(seq, command, mavlink.MAV_FRAME_GLOBAL_INT, 0.0, 0.0, 0.0, 0.0, 0, 0, 0.0))
        else:
            items.append(MissionItem.at_ned(seq, command, waypoint.position_ned_m, origin, param1=waypoint.hold_s,
                                            param2=waypoint.acceptance_m))
    return items


def true_start_state(mission: Mission, rng: np.random.Generator) -> np.ndarray:
    """The true initial state (6,): explicit, or ``mean + std · ε`` drawn from the prior."""
    if mission.start.sample_from_prior:
        return mission.prior.mean + mission.prior.std * rng.standard_normal(6)
    assert mission.start.position_ned_m is not None  # given unless drawn from the prior (missions.validation)
    return np.array(mission.start.position_ned_m + mission.start.velocity_ned_m_s, dtype=float)


#: Sim seconds per wall second, at most, while a lockstep flight flies around a companion that missed its
#: deadline: unpaced, the sim ran ahead faster than the companion could answer (each of its setpoints then
#: stamped too long ago to fly), so lockstep never re-engaged; the companion needs well under 0.2 s of wall
#: time per sim second (ten readings and a control step).
CATCH_UP_SPEED = 5.0


def frame_pace(mode: str, realtime_factor: float, lockstep_max_speed: float | None,
               flying_around: bool) -> float | None:
    """Sim seconds per wall second for the next frame (None: as fast as the companion answers): the real-time
    factor in real time; in lockstep ``sim.lockstep_max_speed`` (None: no cap), and at most
    :data:`CATCH_UP_SPEED` while flying around a companion that missed a lockstep deadline."""
    if mode != "lockstep":
        return realtime_factor
    if flying_around:
        return CATCH_UP_SPEED if lockstep_max_speed is None else min(lockstep_max_speed, CATCH_UP_SPEED)
    return lockstep_max_speed


@dataclass
class FlightOutcome:
    """How a flight ended and what it recorded (the summary is built from this)."""

    end_reason: str = "time_limit"
    reached_target: bool = False
    crashed: bool = False
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    truth: list = field(default_factory=list)  # rows of TRUTH_COLUMNS
    landed: bool = False
    lockstep_timeouts: int = 0
    companion_lost_s: float | None = None  # sim time the spawned companion was found dead


class Flight:
    """The vehicle side of one flight. ``run()`` flies it; the caller owns the companion process."""

    def __init__(self, mission: Mission, terrain, out_dir: str | Path, port: int = 0,
                 gcs_url: str | None = None):
        self.mission = mission
        self.terrain = terrain
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.streams = seed_streams(mission.seed)
        self.t_s = 0.0
        lk = mission.link
        self.autopilot = Autopilot(mission.plant.u_max_m_s2, lk.setpoint_timeout_s,
                                   heartbeat_timeout_s=lk.heartbeat_timeout_s,
                                   land_on_companion_loss=lk.land_on_companion_loss, land_after_s=lk.land_after_s,
                                   land_speed_m_s=lk.land_speed_m_s, recovery=lk.failsafe_recovery,
                                   damping_c=mission.plant.damping_c)
        self._wall_start: float | None = None
        #: wall time spent in each part of the loop, s (summary.json ``profile_s``)
        self.profile_s: dict[str, float] = dict.fromkeys(
            ("telemetry", "lockstep_wait", "mavlink_in", "autopilot_and_logs", "jsbsim", "realtime_wait"), 0.0)
        key_path = mission.resolve_signing_key_path()
        self.signing_key = None if key_path is None else load_signing_key(key_path)
        # Timestamps and streams of earlier flights with this key (link.signing_state), read now only.
        self.signing_state = None if key_path is None else SigningStateFile(key_path)
        self.faults_to_companion: FaultyChannel | None = None
        self.faults_to_vehicle: FaultyChannel | None = None
        self.tap: SetpointTap | None = None
        if lk.faults.active:
            rng_to_companion, rng_to_vehicle = self.streams["link"].spawn(2)
            self.faults_to_companion = FaultyChannel(lk.faults.to_companion, rng_to_companion, "to companion")
            self.faults_to_vehicle = FaultyChannel(lk.faults.to_vehicle, rng_to_vehicle, "to vehicle")
            key, state = self.signing_key, self.signing_state  # both None or neither (key_path)
            self.tap = SetpointTap((lk.companion_system_id, lk.companion_component_id),
                                   None if key is None or state is None else
                                   lambda mav: setup_signing(mav, key, sign_outgoing=False, state=state.load_only()))
        self.start_state = true_start_state(mission, self.streams["truth_start"])
        self.plant = JSBSimPlant(*self._origin(), self.start_state, mission.plant.damping_c,
                                 dt_s=mission.sim.jsbsim_dt_s)
        self.outcome = FlightOutcome()
        #: failed log writes by file: warnings, never a reason to stop flying (link.log_files)
        self.write_failures = WriteFailures(log)
        # Files and sockets last, and all closed again if any of them cannot be opened.
        with contextlib.ExitStack() as opened:
            self.tlog = opened.enter_context(TlogWriter(self.out_dir / "flight.tlog", failures=self.write_failures))
            self.link = UdpEndpoint(f"udpin:127.0.0.1:{port}", lk.vehicle_system_id, lk.vehicle_component_id,
                                    clock=lambda: self.t_s, tlog=self.tlog, name="companion link",
                                    peer_ids={(lk.companion_system_id, lk.companion_component_id)},
                                    fault_clock=self.fault_clock, learn_peer=False)
            opened.callback(self.link.close)
            self.gcs = None
            if gcs_url:
                self.gcs = UdpEndpoint(gcs_url, lk.vehicle_system_id, lk.vehicle_component_id,
                                       clock=lambda: self.t_s, name="GCS output")
                opened.callback(self.gcs.close)
            if self.signing_key is not None:
                # The companion link: everything signed, nothing unsigned accepted. The GCS output goes
                # out unsigned (an observer without the key can watch); of what comes back, only
                # unsigned requests that change nothing are answered (OBSERVER_MSGIDS), and a wrongly
                # signed packet is refused even of those types (sim.mavlink_endpoint.parse_datagram).
                setup_signing(self.link.mav, self.signing_key, link_id=0, state=self.signing_state)
                if self.gcs is not None:
                    setup_signing(self.gcs.mav, self.signing_key, link_id=1, sign_outgoing=False,
                                  allow_unsigned_callback=lambda mav, msgid: msgid in OBSERVER_MSGIDS,
                                  state=self.signing_state)
            # Written row by row as they come, so that a killed sim keeps them (link.log_files.RowLog).
            self._truth_log = opened.enter_context(RowLog(self.out_dir / "truth.csv", self.write_failures,
                                                          ",".join(TRUTH_COLUMNS)))
            self._estimates_log = opened.enter_context(RowLog(self.out_dir / "estimates.csv", self.write_failures,
                                                              ",".join(ESTIMATE_COLUMNS)))
            self._diagnostics_log = opened.enter_context(RowLog(self.out_dir / "diagnostics.csv",
                                                                self.write_failures, "t_s,name,value"))
            opened.pop_all()
        self._estimates_logged = self._diagnostics_logged = 0
        self.vehicle = VehicleProtocol(self.link, self.autopilot,
                                       (lk.companion_system_id, lk.companion_component_id),
                                       (lk.vehicle_system_id, lk.vehicle_component_id),
                                       mission.plant.damping_c, gcs=self.gcs,
                                       origin=GeodeticOrigin(*self._origin()))
        self.vehicle.load_mission(mission_items(mission, self.vehicle.origin))

    def mission_positions(self) -> np.ndarray:
        """(W, 3): the NED points of the vehicle's mission items that have one, in order (W may be 0)."""
        home = self.autopilot.home
        home_d = float(home[2]) if home is not None else float(self.mission.prior.position_ned_m[2])
        points = [item.ned(self.vehicle.origin, home_d) for item in self.vehicle.mission.items if item.has_position]
        return np.array(points).reshape(-1, 3)

    def final_target(self) -> np.ndarray:
        """Where the flight is going: the last mission item with a position, else the mission file's target."""
        points = self.mission_positions()
        return points[-1] if len(points) else np.array(self.mission.target.position_ned_m, dtype=float)

    @property
    def port(self) -> int:
        """The UDP port the vehicle listens on for the companion (127.0.0.1)."""
        return self.link.port

    def _origin(self) -> tuple[float, float, float]:
        """The geodetic origin (lat, lon, alt) of the map's NED frame (:meth:`missions.Mission.geodetic_origin`)."""
        origin = self.mission.geodetic_origin(self.terrain)
        return (origin.lat_deg, origin.lon_deg, origin.alt_m)

    # ------------------------------------------------------------------ helpers

    def fault_clock(self) -> float:
        """The link-fault layer's clock, s: sim time in lockstep; in real time, the wall time since the
        start times the real-time factor (never behind the frame's sim time)."""
        if self.mission.sim.mode == "lockstep" or self._wall_start is None:
            return self.t_s
        return max(self.t_s, (time.monotonic() - self._wall_start) * self.mission.sim.realtime_factor)

    def answered_stamp_ms(self) -> int:
        """The newest setpoint stamp the companion has sent (before the fault layer, if any)."""
        stamp = max(self.vehicle.companion.last_setpoint_stamp_ms, self.vehicle.companion.answered_stamp_ms)
        return stamp if self.tap is None else max(stamp, self.tap.stamp_ms)

    def poll(self, timeout_s: float = 0.0) -> None:
        """Wait up to ``timeout_s`` for traffic (or the fault layer's next release), then drain both
        sockets and act on it."""
        fds = [self.link.fileno()] + ([self.gcs.fileno()] if self.gcs else [])
        release = self.link.next_release_s()
        if release is not None and self.mission.sim.mode == "realtime":
            timeout_s = min(timeout_s, max(0.0, (release - self.fault_clock()) / self.mission.sim.realtime_factor))
        if timeout_s > 0:
            select.select(fds, [], [], timeout_s)
        wall = time.monotonic()
        self.vehicle.handle_link(self.t_s, wall, self.link.poll())
        if self.gcs is not None:
            self.vehicle.handle_gcs(self.t_s, wall, self.gcs.poll())
        if self.signing_key is not None:
            self.vehicle.report_signature_rejections(self.t_s)
            assert self.signing_state is not None  # both come from the key file
            self.signing_state.tick()

    def _write_truth(self, row) -> None:
        self.outcome.truth.append(row)
        self._truth_log.write_line(truth_row_text(row))

    def log_companion_series(self) -> None:
        """Append what the companion published since the last call to ``estimates.csv`` and
        ``diagnostics.csv`` (``t_s,name,value``): what the vehicle received, in a form a campaign or a
        notebook reads without a tlog parser."""
        companion = self.vehicle.companion
        for t, mean, cov in companion.estimates[self._estimates_logged:]:
            self._estimates_log.write_line(estimate_row_text(t, mean, cov))
        self._estimates_logged = len(companion.estimates)
        for t, name, value in companion.diagnostics_log[self._diagnostics_logged:]:
            self._diagnostics_log.write_line(f"{t:.3f},{name},{value:.6g}")
        self._diagnostics_logged = len(companion.diagnostics_log)

    # ------------------------------------------------------------------ the loop

    def run(self, alive=lambda: True, progress=None, on_frame=None) -> FlightOutcome:
        """Fly until the target set, a crash, a landing or the time limit; returns the outcome (logs stay
        open). ``on_frame(flight, t_s)`` is called at the start of every frame (the runner schedules
        companion crashes there)."""
        m = self.mission
        alt_ms = round(1000 / m.sensors.altimeter_rate_hz)
        vel_ms = round(1000 / m.sensors.velocity_rate_hz)
        ctrl_ms = round(m.plant.control_period_s * 1000)
        frame_ms = math.gcd(math.gcd(alt_ms, vel_ms), ctrl_ms)
        frame_s = frame_ms / 1000.0
        limit_ms = round(m.time_limit_s * 1000)
        lockstep = m.sim.mode == "lockstep"
        lockstep_engaged = lockstep
        rng_process = self.streams["process_noise"]
        rng_alt = self.streams["altimeter"]
        rng_vel = self.streams["velocity_sensor"]
        noise_scale = math.sqrt(frame_s / m.plant.control_period_s)
        sigma_p_frame, sigma_v_frame = m.plant.sigma_p_m * noise_scale, m.plant.sigma_v_m_s * noise_scale
        u = np.zeros(3)
        u_prev_frame_start = None
        wall_start = self._wall_start = time.monotonic()
        # The fault layer acts from the first frame on (the connection handshake before it is clean).
        self.link.faults_out, self.link.faults_in = self.faults_to_companion, self.faults_to_vehicle
        self.link.tap = self.tap
        t_ms = 0
        landed_at_s = math.inf
        last_heartbeat_s = -1
        companion_running = True
        clock = time.perf_counter
        pace_origin: tuple[float, int, float | None] = (wall_start, 0, None)  # (wall, t_ms) it counts from, pace
        prof = self.profile_s
        while True:
            mark = clock()
            self.t_s = t = t_ms / 1000.0
            state = self.plant.state
            if on_frame is not None:
                on_frame(self, t)
            # 1. telemetry due now
            if u_prev_frame_start is not None:
                self.vehicle.send_setpoint_echo(u_prev_frame_start, u)
            if t_ms % alt_ms == 0:
                self.vehicle.send_altitude(t, altimeter_reading(state, self.terrain, m.sensors.altimeter_sigma_m,
                                                                rng_alt))
            if t_ms % vel_ms == 0:
                self.vehicle.send_velocity(t, velocity_reading(state, m.sensors.velocity_sigma_m_s, rng_vel),
                                           m.sensors.velocity_sigma_m_s)
            if t_ms // 1000 != last_heartbeat_s:
                last_heartbeat_s = t_ms // 1000
                self.vehicle.send_heartbeat()
            self.vehicle.send_streams(t, state)
            hat = height_above_terrain(state, self.terrain)
            prof["telemetry"] += clock() - mark
            mark = clock()
            if (not self.vehicle.landed and self.autopilot.mode == LAND and math.isfinite(hat)
                    and hat <= TOUCHDOWN_M):
                self.vehicle.landed = True
                self.outcome.landed = True
                self.outcome.end_reason = "landed"
                landed_at_s = t
                self.vehicle.send_statustext(t, f"LANDED at t={t:.1f} s", severity=2)
                self.vehicle.send_heartbeat()
            if self.vehicle.landed and self.vehicle.armed:
                disarm_after = self.vehicle.disarm_after_landing_s
                if disarm_after >= 0 and t - landed_at_s >= disarm_after - 1e-9:
                    self.vehicle.disarm(t, f"disarmed {disarm_after:g} s after landing (COM_DISARM_LAND)")
            if self.vehicle.landed and not self.vehicle.armed:
                self._write_truth([t, *map(float, state), *map(float, u), int(self.autopilot.mode), hat])
                break
            if not self.vehicle.landed and math.isfinite(hat) and hat < 0.0:
                self.vehicle.crashed = True
                self.outcome.crashed = True
                self.outcome.end_reason = "crash"
                self.vehicle.send_statustext(t, f"CRASH: hit the ground at t={t:.1f} s",
                                             severity=0)
                self._write_truth([t, *map(float, state), *map(float, u), int(self.autopilot.mode), hat])
                self.vehicle.send_heartbeat()
                break
            control_tick = t_ms % ctrl_ms == 0
            # 2. lockstep wait (every frame), truth (control ticks)
            running = alive()
            if companion_running and not running:
                companion_running = False
                self.vehicle.release_companion_endpoint()  # its process ended: the next one may bind at once
                self.outcome.companion_lost_s = t
                self.vehicle.send_statustext(t, "companion process has exited", severity=2)
            elif running and not companion_running:
                companion_running = True
                self.vehicle.send_statustext(t, "companion process is running again", severity=5)
            needed_ms = self.link.delivered_stamp_ms
            if lockstep_engaged and running:
                deadline = time.monotonic() + m.link.lockstep_timeout_s
                while self.answered_stamp_ms() < needed_ms:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0 or not alive():
                        self.outcome.lockstep_timeouts += 1
                        lockstep_engaged = False
                        log.warning("t=%.1f s: no answer from the companion within %.1f s (wall); "
                                    "flying on without lockstep until it answers", t,
                                    m.link.lockstep_timeout_s)
                        break
                    self.poll(min(remaining, 0.05))
            elif lockstep and running and not lockstep_engaged and self.answered_stamp_ms() >= needed_ms - ctrl_ms:
                lockstep_engaged = True
                log.info("t=%.1f s: companion answering again, lockstep re-engaged", t)
            prof["lockstep_wait"] += clock() - mark
            mark = clock()
            # 3. traffic and end conditions
            self.poll(0.0)
            self.log_companion_series()
            prof["mavlink_in"] += clock() - mark
            mark = clock()
            if self.vehicle.companion.in_target:
                self.outcome.reached_target = True
                self.outcome.end_reason = "target_set"
            if self.vehicle.landed and not self.vehicle.armed:  # disarmed by a command just now
                self._write_truth([t, *map(float, state), *map(float, u), int(self.autopilot.mode), hat])
                break
            # 4. the mission item in force, the autopilot decides; JSBSim integrates the frame (not on the ground)
            self.vehicle.mission_tick(time.monotonic())
            self.vehicle.fly_mission(t)
            u, events = self.autopilot.command(t, state)
            if self.vehicle.landed:
                u = np.zeros(3)
            for event in events:
                self.vehicle.send_statustext(t, event.text, severity=2 if event.kind == "failsafe" else 6)
                self.vehicle.send_heartbeat()
            if control_tick:
                self._write_truth([t, *map(float, state), *map(float, u), int(self.autopilot.mode), hat])
                if progress is not None:
                    progress(self, t, state)
            if self.outcome.reached_target:
                self.vehicle.send_statustext(t, f"arrival: estimate inside the target set"
                                             f"{' and localised' if m.target.require_localised else ''} at t={t:.1f} s")
                break
            if t_ms >= limit_ms:
                self.vehicle.send_statustext(t, f"time limit {m.time_limit_s:.0f} s reached")
                break
            prof["autopilot_and_logs"] += clock() - mark
            mark = clock()
            if not self.vehicle.landed:
                self.plant.step(u, frame_s)
                xi_p, xi_v = draw_process_noise(rng_process, sigma_p_frame, sigma_v_frame)
                self.plant.perturb(np.concatenate([xi_p, xi_v]))
            prof["jsbsim"] += clock() - mark
            mark = clock()
            u_prev_frame_start = t
            t_ms += frame_ms
            pace = frame_pace(m.sim.mode, m.sim.realtime_factor, m.sim.lockstep_max_speed,
                              flying_around=lockstep and companion_running and not lockstep_engaged)
            if pace != pace_origin[2]:  # a new pace counts from the end of this frame
                pace_origin = (wall_start, 0, pace) if t_ms == frame_ms else (time.monotonic(), t_ms, pace)
            if pace is not None:  # real time at its factor; lockstep no faster than its cap
                target_wall = pace_origin[0] + ((t_ms - pace_origin[1]) / 1000.0) / pace
                while (remaining := target_wall - time.monotonic()) > 0:
                    self.poll(remaining)
                prof["realtime_wait"] += clock() - mark
        self.outcome.sim_time_s = self.t_s
        self.outcome.wall_time_s = time.monotonic() - wall_start
        self.poll(0.0)
        self.log_companion_series()
        return self.outcome

    def close(self) -> None:
        """Write out and close every log; close the sockets; save the signing state."""
        self.log_companion_series()
        for row_log in (self._truth_log, self._estimates_log, self._diagnostics_log):
            row_log.close()
        self.tlog.close()
        self.link.close()
        if self.gcs is not None:
            self.gcs.close()
        if self.signing_state is not None:
            self.signing_state.close()
