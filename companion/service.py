"""The companion service: MAVLink in, estimator, policy, MAVLink out.

The loop, in the terms of its parts::

    for reading in readings:                                   # ALTITUDE / DISTANCE_SENSOR, velocity
        posterior = estimator.step(reading, u_in_force)        # companion.estimator
        if ticker.due(reading time):                           # companion.control_ticker
            result = policy.step(posterior, localisation)      # companion.policy
            u = guard.apply(result, posterior)                 # companion.fallback_guard
            publish(u, posterior)                              # setpoint, odometry, diagnostics

Readings are ALTITUDE's ``bottom_clearance`` or a downward DISTANCE_SENSOR, and LOCAL_POSITION_NED's
``vx, vy, vz`` or VISION_SPEED_ESTIMATE; the estimator predicts over the true interval between their
timestamps with the acceleration the vehicle echoed as in force. After every new reading time the
service (re-)sends the setpoint in force, stamped with that time, so the vehicle's lockstep sees its
answer.

Offboard control is taken the PX4 way and given up when a ground station takes the vehicle
(:mod:`dualnav.companion.offboard`): once its setpoint stream has started the companion asks for Offboard
(MAV_CMD_DO_SET_MODE, sent just before its second setpoint), and while the vehicle's HEARTBEAT shows a mode a ground
station chose it stands by: it estimates and publishes, streams ``α(x̂)`` as a keep-alive that is not flown, and runs no
policy. The vehicle's mission (:mod:`dualnav.companion.mission_client`) is downloaded before the first decision and
its current item is the leg flown.

Truth never reaches this process: it reads the mission's prior, plant, sensor, filter and policy
settings, never ``[start]``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dualnav.companion.control_ticker import ControlTicker
from dualnav.companion.cpu_share import CpuBudget, CpuMeter
from dualnav.companion.estimator import Estimator
from dualnav.companion.fallback_guard import FallbackGuard
from dualnav.companion.localisation import LocalisationGate, flat_ground_growth_m2_s, time_to_go_s
from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.mavlink_io import CompanionLink
from dualnav.companion.mission_client import MissionDownload
from dualnav.companion.offboard import OffboardControl
from dualnav.companion.particle_filter import Posterior
from dualnav.companion.policy import make_policy
from dualnav.companion.policy_result import PolicyResult
from dualnav.companion.restart import CheckpointError, load_checkpoint, save_npz_atomically
from dualnav.link.contract import AccelerationSetpoint, AltimeterReading, StatustextAssembler, VelocityReading, mavlink
from dualnav.link.diagnostics import FALLBACK_CAUSES, MODE_CODES
from dualnav.link.flight_modes import do_set_mode_params
from dualnav.link.log_files import WriteFailures
from dualnav.missions import Mission, seed_streams

__all__ = ["CompanionService", "ServiceStats", "build_feedback", "build_localisation_gate"]

log = logging.getLogger(__name__)


def build_feedback(mission: Mission) -> StabilisingFeedback:
    """The stabilising feedback and target set from the mission's plant and policy settings."""
    p = mission.plant
    return StabilisingFeedback.from_parameters(mission.target.position_ned_m, p.damping_c, p.control_period_s,
                                               p.u_max_m_s2, mission.policy.r_m, mission.policy.kappa_s)


def build_localisation_gate(mission: Mission, seek_radius_m: float = float("inf")) -> LocalisationGate:
    """The arrival/seek gate of :mod:`companion.localisation` from the mission's ``[target]`` keys; the
    return margin applies within ``seek_radius_m`` of the target (the dual policy's seek set)."""
    t, p = mission.target, mission.plant
    growth = flat_ground_growth_m2_s(p.sigma_p_m, p.control_period_s) if t.return_margin else 0.0
    return LocalisationGate(t.localised_2sigma_m, t.relocalise_2sigma_m, required=t.require_localised,
                            growth_m2_s=growth,
                            margin_within_s=time_to_go_s(seek_radius_m, p.u_max_m_s2, p.damping_c),
                            time_limit_s=mission.time_limit_s, return_reserve_s=t.return_reserve_s)


def sigma_h_m(posterior: Posterior) -> float:
    """The horizontal position's standard deviation, ``sqrt(P_nn + P_ee)``, m."""
    return float(np.sqrt(max(posterior.cov[0, 0] + posterior.cov[1, 1], 0.0)))


#: Sim seconds per wall second a lockstep sim can run at most while it flies on without the companion
#: (measured well under 50 here); bounds how far ahead a reading may be after a silence (companion.stream_clock).
LOCKSTEP_MAX_RATE = 100.0


@dataclass
class ServiceStats:
    """The service's own counters (the readings' are :class:`dualnav.companion.estimator.ReadingCounts`, the
    fallbacks' :class:`dualnav.companion.fallback_guard.FallbackGuard`)."""

    control_steps: int = 0
    setpoints_sent: int = 0
    standby_steps: int = 0  # control ticks while a ground station flew the vehicle (companion.offboard)
    telemetry_losses: int = 0
    implausible_echoes: int = 0
    solve_times_s: list = field(default_factory=list)


class CompanionService:
    """Runs the estimator and the policy against one MAVLink vehicle (module docstring)."""

    def __init__(self, mission: Mission, terrain, link: CompanionLink, policy_name: str | None = None,
                 log_dir: str | Path | None = None, snapshot_every_s: float = 30.0, snapshot_size: int = 1000,
                 resume: bool = False, write_failures: WriteFailures | None = None):
        self.mission = mission
        self.link = link
        self.terrain = terrain
        self.log_dir = Path(log_dir) if log_dir else None
        #: failed writes of snapshots, checkpoints, the tlog and the profile: warnings, published as the
        #: ``log_fail`` diagnostic, never a reason to stop (link.log_files)
        self.write_failures = write_failures if write_failures is not None else WriteFailures(log)
        self._policy_name = policy_name or mission.policy.name
        self.feedback = build_feedback(mission)
        self.policy = make_policy(self._policy_name, mission, self.feedback, terrain)
        self.localisation = build_localisation_gate(mission, getattr(self.policy, "seek_radius_m", float("inf")))
        self._identity = {"mission": mission.name, "seed": int(mission.seed), "policy": self.policy.name,
                          "n_particles": int(mission.filter.n_particles)}
        #: the vehicle's clock from the readings (companion.stream_clock): in real time the vehicle's sim time
        #: runs at most twice the real-time factor; in lockstep at most LOCKSTEP_MAX_RATE times the wall clock
        #: (when the sim flies on without the companion, after a lockstep timeout)
        rate = LOCKSTEP_MAX_RATE if mission.sim.mode == "lockstep" else 2.0 * mission.sim.realtime_factor
        self.estimator = Estimator(mission, terrain, seed_streams(mission.seed)["companion"], clock_rate=rate,
                                   checkpoint=self._read_checkpoint() if resume else None, resuming=resume,
                                   notify=self.link.send_statustext)
        self.ticker = ControlTicker(round(mission.plant.control_period_s * 1000), wait_s=0.25)
        #: "wall": a solve over policy.solve_deadline_s is late and applies alpha; "iterations"
        #: (lockstep by default): only the solver's iteration limit, so load cannot change the flight.
        self.guard = FallbackGuard(mission.plant.u_max_m_s2, mission.policy.resolved_solve_budget(mission.sim.mode),
                                   mission.policy.solve_deadline_s)
        #: the vehicle's mission (companion.mission_client) and the leg flown: (copy version, item) or None
        #: for the mission file's own target
        self.vehicle_mission = MissionDownload()
        self.origin = mission.geodetic_origin(terrain)
        self.home_down_m: float | None = None
        self.leg: tuple[int, int] | None = None
        self.legs_flown = 0
        self.offboard = OffboardControl()
        #: the CPU share of every control period (companion.cpu_share), published as cpu_pct; in real time a
        #: period over companion.cpu_budget_pct is warned about, once per excursion
        self.cpu_meter = CpuMeter()
        self.cpu_budget = CpuBudget(mission.companion.cpu_budget_pct)
        self.u_cmd = np.zeros(3)  # the command in force, as on the wire
        self.u_in_force = np.zeros(3)  # what the vehicle applies, as its echo says
        self.last_meas_ms = -1  # the newest reading time
        self.last_sent_ms = -1  # the newest setpoint's stamp
        self.last_result: PolicyResult | None = None
        self.stats = ServiceStats()
        self._vehicle_texts = StatustextAssembler()
        self.snapshot_every_ms = round(snapshot_every_s * 1000)
        self.snapshot_size = snapshot_size
        self._snap_rng = np.random.default_rng(0)  # subsampling for plots only; never touches the filter
        self._next_snapshot_ms = 0
        self._last_heartbeat = -1e9
        self._last_heartbeat_meas_ms = -1_000_000
        self._last_measurement_wall: float | None = None
        self._telemetry_lost = False
        self._stop = False
        #: wall time by part of the loop, s; "handling" includes "policy" and "checkpoint" (the rest of
        #: it is the filter and the messages). Written to ``log_dir/companion_profile.json`` at the end.
        self.profile_s: dict[str, float] = dict.fromkeys(("wait", "mavlink_in", "handling", "policy", "checkpoint"),
                                                         0.0)
        if self.log_dir is not None:
            self.write_failures.attempt("particles/", (self.log_dir / "particles").mkdir, parents=True, exist_ok=True)

    def _read_checkpoint(self) -> dict | None:
        """The restart checkpoint in ``log_dir`` for this flight, or None (the filter then restarts from the
        prior widened by the elapsed time)."""
        try:
            if self.log_dir is None:
                raise CheckpointError("no --log-dir to read a checkpoint from")
            checkpoint = load_checkpoint(self.log_dir, self._identity)
        except CheckpointError as exc:
            log.warning("resuming without a checkpoint (%s): the filter restarts from the prior widened by "
                        "the elapsed time", exc)
            return None
        log.info("resuming: checkpoint of t=%.1f s found; waiting for the first velocity reading",
                 float(checkpoint["time_s"]))
        return checkpoint

    @property
    def posterior(self) -> Posterior | None:
        """The estimator's newest posterior (None before the first reading)."""
        return self.estimator.posterior

    @property
    def resumed_from(self) -> str | None:
        return self.estimator.resumed_from

    def stop(self) -> None:
        """Ask the loop to finish after the current iteration (signal handlers call this)."""
        self._stop = True

    # ------------------------------------------------------------------ the loop

    def run(self, idle_timeout_s: float | None = None) -> None:
        """Serve until :meth:`stop` (or ``idle_timeout_s`` of wall time without vehicle traffic)."""
        self.download_mission()
        self.link.send_heartbeat()
        self._last_heartbeat = time.monotonic()
        last_traffic = time.monotonic()
        while not self._stop:
            mark = time.perf_counter()
            self.link.wait(0.002 if self.ticker.waiting_since is not None else 0.2)
            waited = time.perf_counter()
            messages = self.link.drain()
            drained = time.perf_counter()
            self.profile_s["wait"] += waited - mark
            self.profile_s["mavlink_in"] += drained - waited
            now = time.monotonic()
            if messages:
                last_traffic = now
            for msg in messages:
                # One message at a time: what the companion sends is then a function of the sequence
                # of messages, not of how the datagrams happened to be batched into one drain.
                if self.handle(msg):
                    self._after_measurements()
            if self.ticker.waiting_since is not None:
                self._after_measurements()
            self.profile_s["handling"] += time.perf_counter() - drained
            self._send_mission(self.vehicle_mission.tick(now))
            self._heartbeat(now)
            self._watch_telemetry(now)
            if idle_timeout_s is not None and now - last_traffic > idle_timeout_s:
                log.info("no traffic from the vehicle for %.0f s: stopping", idle_timeout_s)
                break
        self.finish()

    def download_mission(self) -> None:
        """Before saying it is ready: the vehicle's mission, heart-beating MAV_STATE_BOOT meanwhile (the sim
        starts the flight on the first other heartbeat). Done before the first reading, the download cannot
        race the readings, so a lockstep flight is reproducible, with a faulty link too (whose delays run on
        sim time, which does not run before the flight starts). Gives up after the download's retries: the
        vehicle may keep no missions."""
        copy = self.vehicle_mission
        self._send_mission(copy.start(time.monotonic()))
        last_beat = 0.0
        while not copy.known and not self._stop:
            now = time.monotonic()
            if now - last_beat >= 1.0:
                self.link.send_heartbeat(mavlink.MAV_STATE_BOOT)
                last_beat = now
            self.link.wait(0.05)
            for msg in self.link.drain():
                if self.link.from_vehicle(msg) and msg.get_type() in ("MISSION_COUNT", "MISSION_ITEM_INT",
                                                                       "MISSION_CURRENT", "HOME_POSITION"):
                    self.handle(msg)
            self._send_mission(copy.tick(time.monotonic()))
        if copy.failed:
            log.warning("the vehicle's mission could not be downloaded: flying the mission file's target")
        elif copy.items is not None:  # None: stopped (a signal) before the download completed
            log.info("the vehicle's mission: %d items", len(copy.items))

    def _heartbeat(self, now: float) -> None:
        """One HEARTBEAT per second of measurement time, and one per wall second while no measurement
        arrives: in lockstep the vehicle times the heartbeat-loss failsafe in sim time, which runs at
        any speed, so the heartbeats must follow the sim clock while the sim clock reaches us."""
        meas_due = self.last_meas_ms >= 0 and self.last_meas_ms - self._last_heartbeat_meas_ms >= 1000
        idle = self._last_measurement_wall is None or now - self._last_measurement_wall >= 1.0
        if meas_due or (idle and now - self._last_heartbeat >= 1.0):
            self.link.send_heartbeat()
            self._last_heartbeat = now
            if meas_due:
                self._last_heartbeat_meas_ms = self.last_meas_ms

    def _watch_telemetry(self, now: float) -> None:
        """Warn (STATUSTEXT and log) when the vehicle's readings stop for ``link.telemetry_timeout_s`` of
        wall time, and say when they return; the filter predicts through the gap from the timestamps."""
        last = self._last_measurement_wall
        if last is None:
            return
        silent = now - last
        if not self._telemetry_lost and silent > self.mission.link.telemetry_timeout_s:
            self._telemetry_lost = True
            self.stats.telemetry_losses += 1
            self.link.send_statustext(f"no telemetry for {silent:.1f} s: predicting", 4)
            log.warning("no telemetry from the vehicle for %.1f s (last reading t=%.1f s): predicting, "
                        "waiting for it to return", silent, self.last_meas_ms / 1000)

    def _telemetry_arrived(self, now: float) -> None:
        if self._telemetry_lost and self._last_measurement_wall is not None:
            self._telemetry_lost = False
            self.link.send_statustext(f"telemetry back after {now - self._last_measurement_wall:.1f} s", 5)
        self._last_measurement_wall = now

    def handle(self, msg) -> bool:
        """Act on one message; True when it brought a reading newer than any processed."""
        if not self.link.from_vehicle(msg):
            return False
        kind = msg.get_type()
        if kind == "ALTITUDE":
            return self._reading(AltimeterReading.decode(msg))
        if kind == "LOCAL_POSITION_NED":
            return self._reading(VelocityReading.decode_local_position(msg, self.mission.sensors.velocity_sigma_m_s))
        if kind == "VISION_SPEED_ESTIMATE":
            return self._reading(VelocityReading.decode(msg))
        if kind == "DISTANCE_SENSOR":
            reading = AltimeterReading.decode_distance_sensor(msg)
            return False if reading is None else self._reading(reading)
        if kind == "POSITION_TARGET_LOCAL_NED":
            u = AccelerationSetpoint.decode(msg).u_ned
            if np.all(np.isfinite(u)):
                u_max = self.mission.plant.u_max_m_s2
                if np.linalg.norm(u) > u_max * (1 + 1e-3):  # the vehicle never applies more than U_max
                    self.stats.implausible_echoes += 1
                    u = u * (u_max / np.linalg.norm(u))
                self.u_in_force = u  # float32 on the wire, as wire_setpoint() rounds the command
            return False
        if kind == "STATUSTEXT":
            text = self._vehicle_texts.add(msg)
            if text is not None:
                log.info("vehicle: %s", text)
        elif kind == "HEARTBEAT":
            self._say(self.offboard.on_heartbeat(msg.custom_mode, msg.system_status))
        elif kind in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_CURRENT"):
            self._send_mission(self.vehicle_mission.handle(msg, time.monotonic()))
        elif kind == "HOME_POSITION":
            if np.isfinite(msg.z):
                self.home_down_m = float(msg.z)
        elif kind == "COMMAND_ACK":
            self._say(self.offboard.on_ack(msg.command, msg.result), mavlink.MAV_SEVERITY_WARNING)
        return False

    def _reading(self, reading: AltimeterReading | VelocityReading) -> bool:
        """One reading to the estimator; True when it was used and is newer than any before."""
        est = self.estimator
        was_resuming = est.resuming
        posterior = est.step(reading, self.u_in_force, time.monotonic())
        # the stamps the estimator has taken (a reading the filter refused is in all the same)
        self.ticker.reading("altimeter", est.last_alt_us // 1000)
        self.ticker.reading("velocity", est.last_vel_us // 1000)
        if was_resuming and not est.resuming:
            self.ticker.restart(reading.stamp_us // 1000)
        if posterior is None:
            return False
        self._telemetry_arrived(time.monotonic())
        t_ms = reading.stamp_us // 1000
        if t_ms > self.last_meas_ms:
            self.last_meas_ms = t_ms
            return True
        return False

    def _send_mission(self, messages: list) -> None:
        for kind, args in messages:
            self.link.send_mission(kind, args)

    @property
    def mission_ready(self) -> bool:
        """The vehicle's mission is known (downloaded, with its current item if it has items), or the vehicle
        was given up on: the companion may decide."""
        copy = self.vehicle_mission
        return copy.failed or (copy.items is not None and (not copy.items or copy.vehicle_current is not None))

    def _follow_mission(self) -> None:
        """Fly the vehicle's current mission item (a leg: its own target and target set, the policy rebuilt
        for it), or the mission file's target when the vehicle has no mission item with a position."""
        copy = self.vehicle_mission
        if copy.stale:  # the vehicle has a new plan and it is being downloaded: keep the leg flown until it is in
            return
        items, current = copy.items or [], copy.vehicle_current
        leg = None
        if current is not None and current >= len(items):  # the mission is complete: stay at its last point
            current = max((item.seq for item in items if item.has_position), default=None)
        if current is not None and 0 <= current < len(items) and items[current].has_position:
            leg = (copy.version, current)
        if leg == self.leg:
            return
        if leg is None:
            target = np.asarray(self.mission.target.position_ned_m, dtype=float)
            text = f"flying to the mission file's target ({target[0]:.0f}, {target[1]:.0f}, {target[2]:.0f}) m"
        else:
            assert current is not None  # leg is (version, current)
            item = items[current]
            home_d = self.home_down_m if self.home_down_m is not None else (
                float(self.posterior.mean[2]) if self.posterior is not None else 0.0)
            target = item.ned(self.origin, home_d)
            text = (f"mission leg: item {current} ({item.name}) at ({target[0]:.0f}, {target[1]:.0f}, "
                    f"{target[2]:.0f}) m")
        self.leg = leg
        self.legs_flown += 1
        if np.allclose(target, self.feedback.target):
            return
        leg_mission = self.mission.with_overrides(target__position_ned_m=tuple(float(v) for v in target))
        self.feedback = build_feedback(leg_mission)
        self.policy = make_policy(self._policy_name, leg_mission, self.feedback, self.terrain)
        self.localisation = build_localisation_gate(leg_mission, getattr(self.policy, "seek_radius_m", float("inf")))
        self.link.send_statustext(text, mavlink.MAV_SEVERITY_INFO)

    def _say(self, text: str | None, severity: int = mavlink.MAV_SEVERITY_NOTICE) -> None:
        """An offboard-state sentence (:mod:`companion.offboard`), to the log and as STATUSTEXT."""
        if text is not None:
            self.link.send_statustext(text, severity)

    def write_checkpoint(self) -> None:
        """The filter state to ``log_dir/checkpoint.npz`` (atomic), for a restart after a crash."""
        if self.log_dir is not None:
            self.estimator.save_checkpoint(self.log_dir, self._identity, self.write_failures)

    def _after_measurements(self) -> None:
        """At a control tick, decide once every reading of that tick is in (:mod:`dualnav.companion.control_ticker`);
        then (re-)send the setpoint in force, stamped with the newest reading's time."""
        t_ms = self.last_meas_ms
        if self.posterior is not None and t_ms >= self.ticker.next_ms:
            if not self.mission_ready:  # decide on the vehicle's mission, never before it is known
                self.ticker.wait(time.monotonic())
                return
            if not self.ticker.due(t_ms, time.monotonic()):
                return  # the setpoint in force goes out with the decision, not before it
            self.ticker.ticked(t_ms)
            self._control_step(t_ms)
        if t_ms > self.last_sent_ms and self.posterior is not None:
            # The Offboard request goes just before a setpoint, once a stream exists (PX4 refuses it before):
            # the vehicle then handles it at the sim time of the frame that setpoint answers, whatever the
            # machine's speed, so a lockstep flight stays reproducible.
            if self.last_sent_ms >= 0 and self.offboard.request_due(t_ms):
                self.link.send_command(mavlink.MAV_CMD_DO_SET_MODE, *do_set_mode_params("Offboard"))
            self.link.send_setpoint(t_ms, self.u_cmd)
            self.stats.setpoints_sent += 1
            self.last_sent_ms = t_ms
            if self.offboard.flying:  # in standby the vehicle flies its own mode (its echo says what)
                self.u_in_force = self.u_cmd.copy()

    def _control_step(self, t_ms: int) -> None:
        """One control tick: the leg flown, the localisation gate, the policy behind the guard, then publish."""
        self._follow_mission()
        posterior = self.posterior
        assert posterior is not None  # a tick is decided only once there is one (_after_measurements)
        if not self.offboard.flying:
            self.u_cmd = self.guard.keep_alive(self.feedback.control(posterior.mean))
            self.stats.standby_steps += 1
            self._publish(t_ms, posterior, [("ess", posterior.ess), ("mode", MODE_CODES["standby"]),
                                            ("sigma_h_m", sigma_h_m(posterior)), ("in_target", 0.0)])
            return
        localisation = self._localisation(posterior)
        started = time.perf_counter()
        result = self.policy.step(posterior, localisation)
        self.profile_s["policy"] += time.perf_counter() - started
        control = self.guard.apply(result, posterior, self.feedback, t_ms / 1000, self.policy.name)
        self.u_cmd = control.u_ned
        self.last_result = result
        self.stats.control_steps += 1
        self.stats.solve_times_s.append(result.solve_time_s)
        self._publish(t_ms, posterior, self._diagnostics(posterior, result, control.mode, control.cause,
                                                         localisation))
        if localisation.arrived:
            self.write_snapshot(posterior)

    def _localisation(self, posterior: Posterior):
        """The localisation gate's verdict for this tick (:mod:`dualnav.companion.localisation`)."""
        p = self.mission.plant
        to_go = time_to_go_s(float(np.linalg.norm(np.asarray(posterior.mean[:2]) - self.feedback.target[:2])),
                             p.u_max_m_s2, p.damping_c)
        returning = self.localisation.returning
        localisation = self.localisation.update(posterior.cov, bool(self.feedback.in_target_set(posterior.mean)),
                                                to_go, posterior.time_s)
        if localisation.returning and not returning:
            log.info("return deadline at %.0f s: %.0f s to the target, %.0f s left; flying to it with 2σ = %.0f m",
                     posterior.time_s, to_go, self.mission.time_limit_s - posterior.time_s, localisation.two_sigma_m)
        return localisation

    def _diagnostics(self, posterior: Posterior, result: PolicyResult, mode: str, cause: str | None,
                     localisation) -> list[tuple[str, float]]:
        """The NAMED_VALUE_FLOATs of a control tick (the vehicle logs them in diagnostics.csv)."""
        counts = self.estimator.counts
        diagnostics = [("ess", posterior.ess), ("mode", MODE_CODES[mode]),
                       ("s_m", float(self.feedback.s(posterior.mean))), ("sigma_h_m", sigma_h_m(posterior)),
                       ("solve_ms", result.solve_time_s * 1000.0),
                       ("iters", float(result.iterations)), ("solver_ok", 1.0 if result.success else 0.0),
                       ("in_c", 1.0 if localisation.in_target_set else 0.0),
                       ("localised", 1.0 if localisation.localised else 0.0),
                       ("returning", 1.0 if localisation.returning else 0.0),
                       ("in_target", 1.0 if localisation.arrived else 0.0), ("pf_resets", float(counts.filter_resets)),
                       ("late", float(self.guard.deadline_misses)),
                       # readings refused, held as clock jumps, stale; undecodable packets (summary.json)
                       ("refused", float(counts.rejected_readings)), ("held", float(counts.held_readings)),
                       ("stale", float(counts.stale_measurements)),
                       ("bad_pkts", float(getattr(self.link, "bad_packets", 0)))]
        if cause is not None:
            diagnostics.append(("fb_cause", FALLBACK_CAUSES[cause]))
        if self.write_failures.total:
            diagnostics.append(("log_fail", float(self.write_failures.total)))
        # the mission item flown; "in_target" is about it (sent first: the vehicle reads it so)
        if self.leg is not None:
            diagnostics.insert(0, ("leg", float(self.leg[1])))
        return diagnostics

    def _publish(self, t_ms: int, posterior: Posterior, diagnostics: list[tuple[str, float]]) -> None:
        """The estimate (ODOMETRY), the tick's diagnostics with the period's CPU share, the checkpoint and, when
        due, a snapshot."""
        share = self.cpu_meter.tick()
        if share is not None:
            diagnostics = [*diagnostics, ("cpu_pct", share)]
            self._check_cpu_budget(t_ms, share)
        self.link.send_odometry(posterior.time_s, posterior.mean, posterior.cov)
        for name, value in diagnostics:
            self.link.send_named_float(t_ms, name, value)
        started = time.perf_counter()
        self.write_checkpoint()
        self.profile_s["checkpoint"] += time.perf_counter() - started
        if t_ms >= self._next_snapshot_ms:
            self.write_snapshot(posterior)
            self._next_snapshot_ms = t_ms + self.snapshot_every_ms

    def _check_cpu_budget(self, t_ms: int, share: float) -> None:
        """In real time, warn when a period's CPU share goes over ``companion.cpu_budget_pct``: a log line per
        excursion (the first ten, then every hundredth) and a STATUSTEXT for the first."""
        if self.mission.sim.mode != "realtime" or not self.cpu_budget.observe(share):
            return
        n = self.cpu_budget.excursions
        if n <= 10 or n % 100 == 0:
            log.warning("t=%.1f s: the companion used %.0f %% of a core over the last control period (budget %.0f %%; "
                        "%d periods over so far)", t_ms / 1000, share, self.cpu_budget.budget_pct, self.cpu_budget.over)
        if n == 1:
            self.link.send_statustext(f"companion CPU {share:.0f}% > budget {self.cpu_budget.budget_pct:.0f}%",
                                      mavlink.MAV_SEVERITY_WARNING)

    def write_snapshot(self, posterior: Posterior | None = None) -> None:
        """Save a weighted resample of the cloud (for plots) to ``log_dir/particles/t_XXXXXXXXX.npz`` (ms)."""
        posterior = posterior or self.posterior
        if self.log_dir is None or posterior is None:
            return
        particles, weights = posterior.particles, np.asarray(posterior.weights, dtype=float)
        n = min(self.snapshot_size, len(particles))
        idx = self._snap_rng.choice(len(particles), size=n, replace=True, p=weights / weights.sum())
        path = self.log_dir / "particles" / f"t_{int(round(posterior.time_s * 1000)):09d}.npz"
        self.write_failures.attempt("particles/", save_npz_atomically, path, compressed=True,
                                    time_s=posterior.time_s, particles=particles[idx], mean=posterior.mean,
                                    cov=posterior.cov)

    def finish(self) -> None:
        """Final snapshot, counters to the log, the profile to ``companion_profile.json``."""
        self.write_snapshot()
        if self.log_dir is not None:
            import json
            import resource

            profile = {k: round(v, 3) for k, v in self.profile_s.items()}
            profile["filter_and_messages"] = round(self.profile_s["handling"] - self.profile_s["policy"]
                                                   - self.profile_s["checkpoint"], 3)
            profile["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
            self.write_failures.attempt("companion_profile.json", (self.log_dir / "companion_profile.json").write_text,
                                        json.dumps(profile, indent=2) + "\n")
        s, c, g = self.stats, self.estimator.counts, self.guard
        log.info("companion done: %d altimeter and %d velocity updates, %d control steps, %d fallbacks "
                 "(%d late), %d stale, %d no-measurement, %d refused, %d held as clock jumps (%d confirmed), "
                 "%d setpoints, %d filter resets, "
                 "%d telemetry losses, signing refused %s; fallback causes %s", c.altimeter_updates, c.velocity_updates,
                 s.control_steps, g.fallbacks, g.deadline_misses, c.stale_measurements, c.no_measurement,
                 c.rejected_readings, c.held_readings, self.estimator.stream_clock.jumps, s.setpoints_sent,
                 c.filter_resets, s.telemetry_losses, dict(getattr(self.link, "signature_rejections", {})) or "nothing",
                 g.causes or "none")
