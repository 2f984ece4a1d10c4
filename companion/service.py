"""The companion service: MAVLink in, particle filter, policy, MAVLink out.

The loop, in prose: drain the socket; feed each new altimeter reading (ALTITUDE's ``bottom_clearance``,
or a downward DISTANCE_SENSOR) and velocity reading (LOCAL_POSITION_NED's ``vx, vy, vz``, or
VISION_SPEED_ESTIMATE) to the filter (predicting over the true interval between measurement timestamps
with the acceleration the vehicle echoed as in force); when a measurement reaches a control tick (every ``Δ`` of
measurement time), ask the policy for the next acceleration and publish the estimate; after every new measurement time,
(re-)send the setpoint in force, stamped with that time, so the vehicle's lockstep sees its answer.

Offboard control is taken the PX4 way and given up when a ground station takes the vehicle
(:mod:`companion.offboard`): once its setpoint stream has started the companion asks for Offboard
(MAV_CMD_DO_SET_MODE, sent just before its second setpoint), and while the vehicle's HEARTBEAT shows a mode a ground
station chose it stands by: it estimates and publishes, streams ``α(x̂)`` as a keep-alive that is not flown, and runs no
policy.

Stale and duplicated measurements (timestamp not newer than the last one of their kind) are ignored, and a
reading stamped far ahead of the stream's clock is held until the stream confirms the jump
(:mod:`companion.stream_clock`), so one stray reading cannot make the genuine ones after it stale.
``bottom_clearance < 0`` means "no measurement": the filter only predicts. The companion never sends
a non-finite setpoint: a policy result that is not finite falls back to ``α(x̂)``, and if even that
is not finite (a broken estimate) it sends zero acceleration.

Truth never reaches this process: it reads the mission's prior, plant, sensor, filter and policy
settings, never ``[start]``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dualnav.companion.filter_health import (FilterHealthMonitor, HealthSettings, altimeter_nis,
                                              posterior_height_moments, recovery_distribution)
from dualnav.companion.localisation import LocalisationGate, flat_ground_growth_m2_s, time_to_go_s
from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.mavlink_io import CompanionLink
from dualnav.companion.mission_client import MissionDownload
from dualnav.companion.offboard import OffboardControl
from dualnav.companion.particle_filter import ParticleFilter, ParticleFilterError, Posterior
from dualnav.companion.plant_model import PlantModel
from dualnav.companion.stream_clock import StreamClock
from dualnav.companion.policy import make_policy
from dualnav.link.diagnostics import FALLBACK_CAUSES, MODE_CODES
from dualnav.companion.policy_result import PolicyResult
from dualnav.companion.restart import (CheckpointError, bridge_gap, load_checkpoint, save_checkpoint,
                                       save_npz_atomically, widened_prior)
from dualnav.link.contract import AccelerationSetpoint, AltimeterReading, StatustextAssembler, VelocityReading, mavlink
from dualnav.link.flight_modes import do_set_mode_params
from dualnav.link.log_files import WriteFailures
from dualnav.missions import Mission, seed_streams

__all__ = ["CompanionService", "ServiceStats", "build_filter", "build_feedback"]

log = logging.getLogger(__name__)


def build_feedback(mission: Mission) -> StabilisingFeedback:
    """The stabilising feedback and target set from the mission's plant and policy settings."""
    p = mission.plant
    return StabilisingFeedback.from_parameters(mission.target.position_ned_m, p.damping_c, p.control_period_s,
                                               p.u_max_m_s2, mission.policy.r_m, mission.policy.kappa_s)


def build_filter(mission: Mission, terrain, rng: np.random.Generator) -> ParticleFilter:
    """The particle filter of DESIGN section 5 from the mission's prior, plant and filter settings."""
    p, f = mission.plant, mission.filter
    model = PlantModel.from_spec(p)
    return ParticleFilter(model, terrain, f.n_particles, mission.prior.mean, mission.prior.std, rng,
                          sigma_alt_m=mission.sensors.altimeter_sigma_m, resample_threshold=f.resample_threshold,
                          regularise=f.regularise, resampling=f.resampling, jitter_cap=f.jitter_cap,
                          n_acquisition=max(f.n_particles_acquisition, f.n_particles),
                          acquisition_radius_m=f.acquisition_radius_m, acquisition_max_s=f.acquisition_max_s,
                          marginalise_down=f.marginalise_down)


def build_localisation_gate(mission: Mission, seek_radius_m: float = float("inf")) -> LocalisationGate:
    """The arrival/seek gate of :mod:`companion.localisation` from the mission's ``[target]`` keys; the
    return margin applies within ``seek_radius_m`` of the target (the dual policy's seek set)."""
    t, p = mission.target, mission.plant
    growth = flat_ground_growth_m2_s(p.sigma_p_m, p.control_period_s) if t.return_margin else 0.0
    return LocalisationGate(t.localised_2sigma_m, t.relocalise_2sigma_m, required=t.require_localised,
                            growth_m2_s=growth,
                            margin_within_s=time_to_go_s(seek_radius_m, p.u_max_m_s2, p.damping_c),
                            time_limit_s=mission.time_limit_s, return_reserve_s=t.return_reserve_s)


def build_health_monitor(mission: Mission) -> FilterHealthMonitor | None:
    """The filter-health monitor from the mission's ``filter.health_*`` keys (None if ``health_check`` is off)."""
    f = mission.filter
    if not f.health_check:
        return None
    return FilterHealthMonitor(HealthSettings(**{name[len("health_"):]: getattr(f, name)
                                                 for name in HealthSettings.mission_keys()}))


def wire_setpoint(u: np.ndarray, u_max: float) -> np.ndarray:
    """The acceleration exactly as it will travel: clamped to ``||u|| <= U_max (1 - 1e-6)``, then
    rounded to float32 (the field type of SET_POSITION_TARGET_LOCAL_NED).

    The filter predicts with this value until the vehicle's echo arrives, and the echo carries the
    same bits (the small margin keeps float32 rounding from pushing the norm over ``U_max``, which
    would make the vehicle clamp it), so the prediction does not depend on which of the two came
    first: a lockstep flight is bit-reproducible.
    """
    u = np.asarray(u, dtype=float)
    limit = u_max * (1.0 - 1e-6)
    norm = float(np.linalg.norm(u))
    if norm > limit:
        u = u * (limit / norm)
    return u.astype(np.float32).astype(float)


def _is_covariance(cov: np.ndarray) -> bool:
    """Finite, symmetric and positive definite (else the mission's sensor sigma is used instead)."""
    if not np.all(np.isfinite(cov)) or not np.allclose(cov, cov.T, rtol=1e-6, atol=1e-12):
        return False
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return False
    return True


#: Largest altimeter reading taken as a measurement, m (radar altimeters reach a few km).
MAX_CLEARANCE_M = 100_000.0
#: Largest speed taken as a velocity measurement, m/s.
MAX_SPEED_M_S = 1000.0
#: Sim seconds per wall second a lockstep sim can run at most while it flies on without the companion
#: (measured well under 50 here); bounds how far ahead a reading may be after a silence (companion.stream_clock).
LOCKSTEP_MAX_RATE = 100.0


@dataclass
class ServiceStats:
    """Counters the service keeps (logged at the end, published where useful)."""

    altimeter_updates: int = 0
    velocity_updates: int = 0
    no_measurement: int = 0
    stale_measurements: int = 0
    rejected_readings: int = 0
    control_steps: int = 0
    fallbacks: int = 0
    policy_failures: int = 0
    setpoints_sent: int = 0
    standby_steps: int = 0  # control ticks while a ground station flew the vehicle (companion.offboard)
    telemetry_losses: int = 0
    skipped_while_resuming: int = 0
    held_readings: int = 0  # stamped ahead of the stream's clock and not confirmed (companion.stream_clock)
    implausible_echoes: int = 0
    filter_resets: int = 0
    deadline_misses: int = 0
    fallback_causes: dict = field(default_factory=dict)
    solve_times_s: list = field(default_factory=list)


class CompanionService:
    """Runs the filter and the policy against one MAVLink vehicle."""

    def __init__(self, mission: Mission, terrain, link: CompanionLink, policy_name: str | None = None,
                 log_dir: str | Path | None = None, snapshot_every_s: float = 30.0, snapshot_size: int = 1000,
                 resume: bool = False, write_failures: WriteFailures | None = None):
        self.mission = mission
        self.link = link
        rng = seed_streams(mission.seed)["companion"]
        self._rng = rng
        self.filter = build_filter(mission, terrain, rng)
        self.feedback = build_feedback(mission)
        self.terrain = terrain
        self.health = build_health_monitor(mission)
        self._policy_name = policy_name or mission.policy.name
        self.policy = make_policy(self._policy_name, mission, self.feedback, terrain)
        self.localisation = build_localisation_gate(mission, getattr(self.policy, "seek_radius_m", float("inf")))
        #: the vehicle's mission (companion.mission_client) and the leg flown: (copy version, item) or None
        #: for the mission file's own target
        self.vehicle_mission = MissionDownload()
        self.origin = mission.geodetic_origin(terrain)
        self.home_down_m: float | None = None
        self.leg: tuple[int, int] | None = None
        self.legs_flown = 0
        #: "wall": a solve over policy.solve_deadline_s is late and applies alpha; "iterations"
        #: (lockstep by default): only the solver's iteration limit, so load cannot change the flight.
        self.solve_budget = mission.policy.resolved_solve_budget(mission.sim.mode)
        self.control_period_ms = round(mission.plant.control_period_s * 1000)
        self.u_cmd = np.zeros(3)
        self.u_in_force = np.zeros(3)
        self.last_alt_us = -1
        self.last_vel_us = -1
        self._vehicle_texts = StatustextAssembler()
        self.offboard = OffboardControl()
        #: the vehicle's clock from the readings (companion.stream_clock): in real time the vehicle's sim time
        #: runs at most twice the real-time factor; in lockstep at most LOCKSTEP_MAX_RATE times the wall clock
        #: (when the sim flies on without the companion, after a lockstep timeout)
        rate = LOCKSTEP_MAX_RATE if mission.sim.mode == "lockstep" else 2.0 * mission.sim.realtime_factor
        self.stream_clock = StreamClock(rate=rate)
        self.last_meas_ms = -1
        self.last_sent_ms = -1
        self.next_control_ms = 0
        self.last_result: PolicyResult | None = None
        self.posterior: Posterior | None = None
        self.stats = ServiceStats()
        self.log_dir = Path(log_dir) if log_dir else None
        #: failed writes of snapshots, checkpoints, the tlog and the profile: warnings, published as the
        #: ``log_fail`` diagnostic, never a reason to stop (link.log_files)
        self.write_failures = write_failures if write_failures is not None else WriteFailures(log)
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
        self._control_due_since: float | None = None  # wall time a tick's first reading arrived
        self.readings_wait_s = 0.25
        self._alt_period_ms = round(1000 / mission.sensors.altimeter_rate_hz)
        self._vel_period_ms = round(1000 / mission.sensors.velocity_rate_hz)
        if self.log_dir is not None:
            self.write_failures.attempt("particles/", (self.log_dir / "particles").mkdir, parents=True, exist_ok=True)
        self._identity = {"mission": mission.name, "seed": int(mission.seed), "policy": self.policy.name,
                          "n_particles": int(mission.filter.n_particles)}
        self._resuming = bool(resume)
        self.resumed_from: str | None = None
        self._checkpoint: dict | None = None
        if resume:
            try:
                if self.log_dir is None:
                    raise CheckpointError("no --log-dir to read a checkpoint from")
                self._checkpoint = load_checkpoint(self.log_dir, self._identity)
                log.info("resuming: checkpoint of t=%.1f s found; waiting for the first velocity reading",
                         float(self._checkpoint["time_s"]))
            except CheckpointError as exc:
                log.warning("resuming without a checkpoint (%s): the filter restarts from the prior widened by "
                            "the elapsed time", exc)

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
            self.link.wait(0.002 if self._control_due_since is not None else 0.2)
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
            if self._control_due_since is not None:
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
        else:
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
        """Act on one message; True when it brought a measurement newer than any processed."""
        if not self.link.from_vehicle(msg):
            return False
        kind = msg.get_type()
        if kind == "ALTITUDE":
            return self._handle_altimeter(AltimeterReading.decode(msg))
        if kind == "LOCAL_POSITION_NED":
            sigma = self.mission.sensors.velocity_sigma_m_s
            return self._handle_velocity(VelocityReading.decode_local_position(msg, sigma))
        if kind == "VISION_SPEED_ESTIMATE":
            return self._handle_velocity(VelocityReading.decode(msg))
        if kind == "DISTANCE_SENSOR":
            reading = AltimeterReading.decode_distance_sensor(msg)
            return False if reading is None else self._handle_altimeter(reading)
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

    def _handle_altimeter(self, reading: AltimeterReading) -> bool:
        if not self._plausible(reading):
            self.stats.rejected_readings += 1
            return False
        if not self.stream_clock.admit(reading.stamp_us // 1000, time.monotonic()):
            self.stats.held_readings += 1  # a jump ahead of the stream's clock, not (yet) confirmed
            return False
        if self._resuming:
            self.stats.skipped_while_resuming += 1
            return False
        if reading.stamp_us <= self.last_alt_us:
            self.stats.stale_measurements += 1
            return False
        t_s = reading.time_s
        if t_s < self.filter.time_s:  # older than a reading of the other sensor already used
            self.stats.stale_measurements += 1
            return False
        self.last_alt_us = reading.stamp_us
        if reading.clearance_m is None:
            self.stats.no_measurement += 1
            self._predict(t_s)
        else:
            try:
                self._update_altitude(t_s, float(reading.clearance_m))
            except (ParticleFilterError, np.linalg.LinAlgError) as exc:
                self.stats.rejected_readings += 1
                log.warning("altimeter reading at t=%.3f s refused: %s", t_s, exc)
                return False
            self.stats.altimeter_updates += 1
        return self._note_time(reading.stamp_us // 1000)

    def _handle_velocity(self, reading: VelocityReading) -> bool:
        if not self._plausible(reading):
            self.stats.rejected_readings += 1
            return False
        if not self.stream_clock.admit(reading.stamp_us // 1000, time.monotonic()):
            self.stats.held_readings += 1  # a jump ahead of the stream's clock, not (yet) confirmed
            return False
        if self._resuming and not self._resume(reading):
            self.stats.skipped_while_resuming += 1
            return False
        if reading.stamp_us <= self.last_vel_us:
            self.stats.stale_measurements += 1
            return False
        v, cov = reading.velocity_ned, reading.cov
        if not np.all(np.isfinite(v)):
            self.stats.no_measurement += 1
            return False
        if reading.time_s < self.filter.time_s:
            self.stats.stale_measurements += 1
            return False
        cov = 0.5 * (cov + cov.T)
        if not _is_covariance(cov):
            cov = np.eye(3) * self.mission.sensors.velocity_sigma_m_s ** 2
        self.last_vel_us = reading.stamp_us
        try:
            self.posterior = self.filter.update_velocity(reading.time_s, v, cov, self.u_in_force)
        except (ParticleFilterError, np.linalg.LinAlgError) as exc:  # a refused reading must not stop us
            self.stats.rejected_readings += 1
            log.warning("velocity reading at t=%.3f s refused: %s", reading.time_s, exc)
            return False
        self.stats.velocity_updates += 1
        return self._note_time(reading.stamp_us // 1000)

    def _update_altitude(self, t_s: float, reading: float) -> None:
        """Altimeter update with the health check of :mod:`companion.filter_health`: the reading's NIS
        against the predicted cloud, the ESS and skipped updates feed the monitor; on a verdict the
        cloud is redrawn from the widened distribution (the reason goes to the log and a STATUSTEXT)."""
        pf = self.filter
        if self.health is None:
            self.posterior = pf.update_altitude(t_s, reading, self.u_in_force)
            return
        pf.predict(t_s, self.u_in_force)
        y_hat, var_y = posterior_height_moments(pf.posterior(), self.terrain)
        skipped = pf.n_degenerate_updates
        self.posterior = pf.update_altitude(t_s, reading, self.u_in_force)
        verdict = self.health.observe(t_s, altimeter_nis(reading, y_hat, var_y, pf.sigma_alt_m), self.posterior.ess,
                                      self.posterior.n_particles, pf.n_degenerate_updates > skipped)
        if verdict is None:
            return
        f = self.mission.filter
        mean, std = recovery_distribution(self.posterior.mean, self.posterior.cov, self.mission.prior.std,
                                          self.terrain, factor=f.health_widen_factor)
        self.posterior = pf.reinitialise(t_s, mean, std)
        self.stats.filter_resets += 1
        log.warning("t=%.1f s: filter lost (%s): re-initialised from the widened distribution (horizontal std "
                    "%.0f m, down %.0f m)", t_s, verdict.reason, max(std[0], std[1]), std[2])
        self.link.send_statustext(f"filter lost ({verdict.criterion}): re-initialised", 4)

    def _plausible(self, reading: AltimeterReading | VelocityReading) -> bool:
        """Readings a real vehicle can send: a timestamp that a setpoint's ``uint32`` milliseconds can
        echo (under 49.7 days), a clearance under :data:`MAX_CLEARANCE_M`, a speed under
        :data:`MAX_SPEED_M_S`. Anything else is refused (counted in ``rejected_readings``); "no
        measurement" (a negative or NaN clearance, a non-finite velocity) is handled by the caller."""
        if isinstance(reading, AltimeterReading):
            ok = reading.clearance_m is None or reading.clearance_m <= MAX_CLEARANCE_M
            kind = "altimeter reading"
        else:
            v = reading.velocity_ned
            ok = not np.all(np.isfinite(v)) or float(np.sqrt(v @ v)) <= MAX_SPEED_M_S
            kind = "velocity reading"
        if reading.stamp_us // 1000 >= 2**32 - 1:
            ok = False
        if not ok:
            count = self.stats.rejected_readings + 1
            if count in (1, 10, 100) or count % 1000 == 0:
                log.warning("implausible %s refused (x%d)", kind, count)
        return ok

    def _resume(self, reading: VelocityReading) -> bool:
        """Re-initialise the filter after a restart from the first usable velocity reading (see
        :mod:`companion.restart`); True when done (the reading is then assimilated as usual)."""
        v = reading.velocity_ned
        t_s = reading.time_s
        if not np.all(np.isfinite(v)) or t_s <= 0:
            return False
        m, p = self.mission, self.mission.plant
        if self._checkpoint is not None:
            state = dict(self._checkpoint)
            t0 = float(state["time_s"])
            if t_s >= t0:
                particles = np.asarray(state["state"], dtype=float).T  # (N, 6)
                weights = np.exp(np.asarray(state["log_weights"], dtype=float) - np.max(state["log_weights"]))
                moved = bridge_gap(particles, weights, v, t_s - t0, p.sigma_p_m, p.control_period_s, self._rng)
                state["state"] = moved.T
                state["time_s"] = np.asarray(t_s)
                self.filter.load_state_dict(state)
                self.resumed_from = "checkpoint"
                text = f"resumed from checkpoint: gap {t_s - t0:.1f} s"
            else:
                self._checkpoint = None
        if self._checkpoint is None:
            v_max = p.u_max_m_s2 / p.damping_c
            mean, std = widened_prior(m.prior.mean, m.prior.std, t_s, v_max, v, m.sensors.velocity_sigma_m_s)
            self.filter.reinitialise(t_s, mean, std)
            self.resumed_from = "widened prior"
            text = f"resumed from prior widened by {t_s:.0f} s"
        self._resuming = False
        self.next_control_ms = (reading.stamp_us // 1000 // self.control_period_ms) * self.control_period_ms
        self.posterior = self.filter.posterior()
        self.link.send_statustext(text, 5)
        return True

    def write_checkpoint(self) -> None:
        """The filter state to ``log_dir/checkpoint.npz`` (atomic), for a restart after a crash."""
        if self.log_dir is None:
            return
        self.write_failures.attempt("checkpoint.npz", save_checkpoint, self.log_dir, self.filter.state_dict(),
                                    self._identity)

    def _predict(self, t_s: float) -> None:
        if t_s > self.filter.time_s:
            self.filter.predict(t_s, self.u_in_force)
        self.posterior = self.filter.posterior()

    def _note_time(self, t_ms: int) -> bool:
        self._telemetry_arrived(time.monotonic())
        if t_ms > self.last_meas_ms:
            self.last_meas_ms = t_ms
            return True
        return False

    def _readings_complete(self, t_ms: int) -> bool:
        """Have both sensors' readings due at ``t_ms`` been processed? (Both are sent at a tick.)"""
        altitude_due = t_ms % self._alt_period_ms == 0
        velocity_due = t_ms % self._vel_period_ms == 0
        return ((not altitude_due or self.last_alt_us // 1000 >= t_ms)
                and (not velocity_due or self.last_vel_us // 1000 >= t_ms))

    def _after_measurements(self) -> None:
        """At a control tick, decide once every reading of that tick is in; then (re-)send the setpoint.

        Waiting for both sensors' readings of the tick (up to ``readings_wait_s`` of wall time, in
        case one was lost) makes the decision independent of how the datagrams were batched, so a
        lockstep flight is reproducible.
        """
        t_ms = self.last_meas_ms
        if t_ms >= self.next_control_ms and self.posterior is not None:
            if not self.mission_ready:  # decide on the vehicle's mission, never before it is known
                if self._control_due_since is None:
                    self._control_due_since = time.monotonic()
                return
            if t_ms == self.next_control_ms and not self._readings_complete(t_ms):
                now = time.monotonic()
                if self._control_due_since is None:
                    self._control_due_since = now
                if now - self._control_due_since < self.readings_wait_s:
                    return
            self._control_due_since = None
            self._control_step(t_ms)
            self.next_control_ms = (t_ms // self.control_period_ms + 1) * self.control_period_ms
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

    def _fallback_cause(self, result: PolicyResult, late: bool, u: np.ndarray) -> str | None:
        """Why this step must apply ``α(x̂)`` instead of the policy's control (None: it need not)."""
        if late:
            return "deadline"
        if not result.success:
            return result.cause if result.cause in FALLBACK_CAUSES else "solver_error"
        if u.shape != (3,) or not np.all(np.isfinite(u)):
            return "bound"
        return None

    def _control_step(self, t_ms: int) -> None:
        self._follow_mission()
        if not self.offboard.flying:
            self._standby_step(t_ms)
            return
        posterior = self.posterior
        p = self.mission.plant
        to_go = time_to_go_s(float(np.linalg.norm(np.asarray(posterior.mean[:2]) - self.feedback.target[:2])),
                             p.u_max_m_s2, p.damping_c)
        returning = self.localisation.returning
        localisation = self.localisation.update(posterior.cov, bool(self.feedback.in_target_set(posterior.mean)),
                                                to_go, posterior.time_s)
        if localisation.returning and not returning:
            log.info("return deadline at %.0f s: %.0f s to the target, %.0f s left; flying to it with 2σ = %.0f m",
                     posterior.time_s, to_go, self.mission.time_limit_s - posterior.time_s, localisation.two_sigma_m)
        started = time.perf_counter()
        result = self.policy.step(posterior, localisation)
        self.profile_s["policy"] += time.perf_counter() - started
        u = np.asarray(result.u_ned, dtype=float)
        mode = result.mode
        late = self.solve_budget == "wall" and result.solve_time_s > self.mission.policy.solve_deadline_s
        if late:
            self.stats.deadline_misses += 1
        cause = self._fallback_cause(result, late, u)
        if cause is not None:
            self.stats.fallbacks += 1
            if not result.success:
                self.stats.policy_failures += 1
            self.stats.fallback_causes[cause] = self.stats.fallback_causes.get(cause, 0) + 1
            count = self.stats.fallback_causes[cause]
            if count <= 10 or count % 100 == 0:
                log.warning("t=%.1f s: %s fallback to alpha (%s; %s, %d iterations, %.0f ms)%s", t_ms / 1000,
                            self.policy.name, cause, result.status or "-", result.iterations,
                            result.solve_time_s * 1000, f" [{count} so far]" if count > 10 else "")
            u = self.feedback.control(posterior.mean)
            mode = "fallback"
            if not np.all(np.isfinite(u)):
                log.error("t=%.1f s: estimate is not finite; commanding zero acceleration", t_ms / 1000)
                u = np.zeros(3)
        self.u_cmd = wire_setpoint(u, self.mission.plant.u_max_m_s2)
        self.last_result = result
        self.stats.control_steps += 1
        self.stats.solve_times_s.append(result.solve_time_s)
        in_target = localisation.arrived
        self.link.send_odometry(posterior.time_s, posterior.mean, posterior.cov)
        sigma_h = float(np.sqrt(max(posterior.cov[0, 0] + posterior.cov[1, 1], 0.0)))
        diagnostics = [("ess", posterior.ess), ("mode", MODE_CODES[mode]),
                       ("s_m", float(self.feedback.s(posterior.mean))),
                       ("sigma_h_m", sigma_h), ("solve_ms", result.solve_time_s * 1000.0),
                       ("iters", float(result.iterations)), ("solver_ok", 1.0 if result.success else 0.0),
                       ("in_c", 1.0 if localisation.in_target_set else 0.0),
                       ("localised", 1.0 if localisation.localised else 0.0),
                       ("returning", 1.0 if localisation.returning else 0.0),
                       ("in_target", 1.0 if in_target else 0.0), ("pf_resets", float(self.stats.filter_resets)),
                       ("late", float(self.stats.deadline_misses)),
                       # readings refused, held as clock jumps, stale; undecodable packets (summary.json)
                       ("refused", float(self.stats.rejected_readings)), ("held", float(self.stats.held_readings)),
                       ("stale", float(self.stats.stale_measurements)),
                       ("bad_pkts", float(getattr(self.link, "bad_packets", 0)))]
        if cause is not None:
            diagnostics.append(("fb_cause", FALLBACK_CAUSES[cause]))
        if self.write_failures.total:
            diagnostics.append(("log_fail", float(self.write_failures.total)))
        # the mission item flown; "in_target" is about it (sent first: the vehicle reads it so)
        if self.leg is not None:
            diagnostics.insert(0, ("leg", float(self.leg[1])))
        for name, value in diagnostics:
            self.link.send_named_float(t_ms, name, value)
        started = time.perf_counter()
        self.write_checkpoint()
        self.profile_s["checkpoint"] += time.perf_counter() - started
        if t_ms >= self._next_snapshot_ms:
            self.write_snapshot(posterior)
            self._next_snapshot_ms = t_ms + self.snapshot_every_ms
        if in_target:
            self.write_snapshot(posterior)

    def _standby_step(self, t_ms: int) -> None:
        """A control tick while a ground station flies the vehicle: estimate, publish, keep the stream alive
        with ``α(x̂)`` (not flown), but no policy (:mod:`companion.offboard`)."""
        posterior = self.posterior
        u = self.feedback.control(posterior.mean)
        self.u_cmd = wire_setpoint(u if np.all(np.isfinite(u)) else np.zeros(3), self.mission.plant.u_max_m_s2)
        self.stats.standby_steps += 1
        self.link.send_odometry(posterior.time_s, posterior.mean, posterior.cov)
        sigma_h = float(np.sqrt(max(posterior.cov[0, 0] + posterior.cov[1, 1], 0.0)))
        for name, value in (("ess", posterior.ess), ("mode", MODE_CODES["standby"]), ("sigma_h_m", sigma_h),
                            ("in_target", 0.0)):
            self.link.send_named_float(t_ms, name, value)
        self.write_checkpoint()
        if t_ms >= self._next_snapshot_ms:
            self.write_snapshot(posterior)
            self._next_snapshot_ms = t_ms + self.snapshot_every_ms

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
        s = self.stats
        log.info("companion done: %d altimeter and %d velocity updates, %d control steps, %d fallbacks "
                 "(%d late), %d stale, %d no-measurement, %d refused, %d held as clock jumps (%d confirmed), "
                 "%d setpoints, %d filter resets, "
                 "%d telemetry losses, signing refused %s; fallback causes %s", s.altimeter_updates, s.velocity_updates,
                 s.control_steps, s.fallbacks, s.deadline_misses, s.stale_measurements, s.no_measurement,
                 s.rejected_readings, s.held_readings, self.stream_clock.jumps, s.setpoints_sent, s.filter_resets,
                 s.telemetry_losses, dict(getattr(self.link, "signature_rejections", {})) or "nothing",
                 s.fallback_causes or "none")
