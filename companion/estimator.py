"""The estimator: one reading in, the posterior out.

``posterior = estimator.step(reading, u_in_force, wall_s)`` assimilates one altimeter or velocity reading
(:class:`dualnav.link.contract.AltimeterReading`, :class:`~dualnav.link.contract.VelocityReading`) into
the particle filter (:mod:`dualnav.companion.particle_filter`), predicting over the true interval since
the last reading with the acceleration the vehicle echoed as in force, and returns the posterior after
it, or ``None`` when the reading was not used. Everything a reading can meet on its way in lives here,
in this order:

1. **plausibility**: a timestamp a setpoint's ``uint32`` milliseconds can echo, a clearance under
   :data:`MAX_CLEARANCE_M`, a speed under :data:`MAX_SPEED_M_S` (else refused);
2. **the stream's clock** (:mod:`dualnav.companion.stream_clock`): a reading stamped far ahead of the
   stream is held until the stream confirms the jump;
3. **resumption** after a restart (:mod:`dualnav.companion.restart`): readings are skipped until the
   first usable velocity reading re-initialises the filter, from the checkpoint moved over the gap, or
   from the prior widened by the elapsed time;
4. **staleness**: a reading not newer than the last of its kind, or older than the filter's time (a
   reading of the other sensor already used), is ignored;
5. **the update**, with the **health check** (:mod:`dualnav.companion.filter_health`) on altimeter
   readings: predict to the reading, its NIS against the predicted cloud, the update, the monitor's
   verdict, and on "lost" a re-initialisation from the widened distribution.

``bottom_clearance < 0`` (or NaN) means "no measurement": the filter only predicts. A non-finite velocity
is no measurement either and is not used. A reading the filter refuses (:class:`ParticleFilterError`)
is counted and dropped: it never stops the companion.

What happened to every reading is counted in :attr:`Estimator.counts`; sentences worth a STATUSTEXT
(the filter lost, the filter resumed) go to the ``notify(text, severity)`` callback.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dualnav.companion.filter_health import (FilterHealthMonitor, HealthSettings, altimeter_nis,
                                              recovery_distribution)
from dualnav.companion.particle_filter import ParticleFilter, ParticleFilterError, Posterior
from dualnav.companion.plant_model import PlantModel
from dualnav.companion.restart import bridge_gap, save_checkpoint, widened_prior
from dualnav.companion.stream_clock import StreamClock
from dualnav.link.contract import AltimeterReading, VelocityReading
from dualnav.link.log_files import WriteFailures
from dualnav.missions import Mission

__all__ = ["Estimator", "ReadingCounts", "build_filter", "build_health_monitor", "MAX_CLEARANCE_M", "MAX_SPEED_M_S",
           "is_covariance"]

log = logging.getLogger(__name__)

#: Largest altimeter reading taken as a measurement, m (radar altimeters reach a few km).
MAX_CLEARANCE_M = 100_000.0
#: Largest speed taken as a velocity measurement, m/s.
MAX_SPEED_M_S = 1000.0


def build_filter(mission: Mission, terrain, rng: np.random.Generator) -> ParticleFilter:
    """The particle filter (docs/design.md, "Particle filter") from the mission's prior, plant and filter
    settings."""
    p, f = mission.plant, mission.filter
    model = PlantModel.from_spec(p)
    return ParticleFilter(model, terrain, f.n_particles, mission.prior.mean, mission.prior.std, rng,
                          sigma_alt_m=mission.sensors.altimeter_sigma_m, resample_threshold=f.resample_threshold,
                          regularise=f.regularise, resampling=f.resampling, jitter_cap=f.jitter_cap,
                          n_acquisition=max(f.n_particles_acquisition, f.n_particles),
                          acquisition_radius_m=f.acquisition_radius_m, acquisition_max_s=f.acquisition_max_s,
                          marginalise_down=f.marginalise_down, threads=f.threads)


def build_health_monitor(mission: Mission) -> FilterHealthMonitor | None:
    """The filter-health monitor from the mission's ``filter.health_*`` keys (None if ``health_check`` is off)."""
    f = mission.filter
    if not f.health_check:
        return None
    return FilterHealthMonitor(HealthSettings(**{name[len("health_"):]: getattr(f, name)
                                                 for name in HealthSettings.mission_keys()}))


def is_covariance(cov: np.ndarray) -> bool:
    """Finite, symmetric (to ``1e-6`` relative) and positive definite (a Cholesky factor exists)."""
    if not np.all(np.isfinite(cov)) or not np.allclose(cov, cov.T, rtol=1e-6, atol=1e-12):
        return False
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return False
    return True


@dataclass
class ReadingCounts:
    """What became of the readings (logged at the end; ``rejected_readings``, ``held_readings`` and
    ``stale_measurements`` are published as diagnostics and land in ``summary.json``)."""

    altimeter_updates: int = 0
    velocity_updates: int = 0
    no_measurement: int = 0
    stale_measurements: int = 0
    rejected_readings: int = 0
    held_readings: int = 0  # stamped ahead of the stream's clock and not confirmed (companion.stream_clock)
    skipped_while_resuming: int = 0
    filter_resets: int = 0


class Estimator:
    """The particle filter behind the checks every reading meets (module docstring).

    Args:
        mission: prior, plant, sensor and filter settings (never ``[start]``: truth stays with the vehicle).
        terrain: the map the altimeter is matched against.
        rng: the filter's random stream (the mission's ``companion`` stream).
        clock_rate: the stream clock's bound on the vehicle's sim seconds per wall second.
        checkpoint: a restart checkpoint to resume from (:func:`dualnav.companion.restart.load_checkpoint`).
        resuming: the companion was restarted: skip readings until a velocity reading re-initialises the
            filter (from ``checkpoint`` if given and not newer than the reading, else from the widened prior).
        notify: ``notify(text, severity)`` for sentences the ground should see.
    """

    def __init__(self, mission: Mission, terrain, rng: np.random.Generator, clock_rate: float | None = None,
                 checkpoint: dict | None = None, resuming: bool = False,
                 notify: Callable[[str, int], None] | None = None):
        self.mission = mission
        self.terrain = terrain
        self._rng = rng
        self.filter = build_filter(mission, terrain, rng)
        self.health = build_health_monitor(mission)
        self.stream_clock = StreamClock(rate=clock_rate)
        self.counts = ReadingCounts()
        self.posterior: Posterior | None = None
        self.last_alt_us = -1
        self.last_vel_us = -1
        self.resuming = bool(resuming)
        self.resumed_from: str | None = None
        self._checkpoint = checkpoint
        self._notify = notify or (lambda text, severity: None)
        self._last_valid_cov: np.ndarray | None = None  # the previous reading's covariance, if it passed

    def step(self, reading: AltimeterReading | VelocityReading, u_in_force: np.ndarray,
             wall_s: float) -> Posterior | None:
        """Assimilate one reading (``wall_s``: the wall clock, for the stream clock); the posterior after it,
        or None when the reading was refused, held, skipped while resuming, stale or no measurement of
        velocity."""
        if not self._plausible(reading):
            self.counts.rejected_readings += 1
            return None
        if not self.stream_clock.admit(reading.stamp_us // 1000, wall_s):
            self.counts.held_readings += 1  # a jump ahead of the stream's clock, not (yet) confirmed
            return None
        if isinstance(reading, AltimeterReading):
            return self._altimeter(reading, u_in_force)
        return self._velocity(reading, u_in_force)

    # ------------------------------------------------------------------ the two readings

    def _altimeter(self, reading: AltimeterReading, u_in_force: np.ndarray) -> Posterior | None:
        if self.resuming:
            self.counts.skipped_while_resuming += 1
            return None
        if reading.stamp_us <= self.last_alt_us:
            self.counts.stale_measurements += 1
            return None
        t_s = reading.time_s
        if t_s < self.filter.time_s:  # older than a reading of the other sensor already used
            self.counts.stale_measurements += 1
            return None
        self.last_alt_us = reading.stamp_us
        if reading.clearance_m is None:
            self.counts.no_measurement += 1
            if t_s > self.filter.time_s:
                self.filter.predict(t_s, u_in_force)
            self.posterior = self.filter.posterior()
            return self.posterior
        try:
            self._update_altitude(t_s, float(reading.clearance_m), u_in_force)
        except (ParticleFilterError, np.linalg.LinAlgError) as exc:
            self.counts.rejected_readings += 1
            log.warning("altimeter reading at t=%.3f s refused: %s", t_s, exc)
            return None
        self.counts.altimeter_updates += 1
        return self.posterior

    def _velocity(self, reading: VelocityReading, u_in_force: np.ndarray) -> Posterior | None:
        if self.resuming and not self._resume(reading):
            self.counts.skipped_while_resuming += 1
            return None
        if reading.stamp_us <= self.last_vel_us:
            self.counts.stale_measurements += 1
            return None
        v, cov = reading.velocity_ned, reading.cov
        if not np.all(np.isfinite(v)):
            self.counts.no_measurement += 1
            return None
        if reading.time_s < self.filter.time_s:
            self.counts.stale_measurements += 1
            return None
        cov = 0.5 * (cov + cov.T)
        if self._last_valid_cov is None or not np.array_equal(cov, self._last_valid_cov):
            # the check costs ~0.1 ms; a sensor's covariance seldom changes from one reading to the next
            if is_covariance(cov):
                self._last_valid_cov = cov
            else:
                cov = np.eye(3) * self.mission.sensors.velocity_sigma_m_s ** 2
        self.last_vel_us = reading.stamp_us
        try:
            self.posterior = self.filter.update_velocity(reading.time_s, v, cov, u_in_force)
        except (ParticleFilterError, np.linalg.LinAlgError) as exc:  # a refused reading must not stop us
            self.counts.rejected_readings += 1
            log.warning("velocity reading at t=%.3f s refused: %s", reading.time_s, exc)
            return None
        self.counts.velocity_updates += 1
        return self.posterior

    def _update_altitude(self, t_s: float, reading: float, u_in_force: np.ndarray) -> None:
        """Altimeter update with the health check: the reading's NIS against the predicted cloud, the ESS
        and skipped updates feed the monitor; on a verdict the cloud is redrawn from the widened
        distribution (the reason goes to the log and a STATUSTEXT)."""
        pf = self.filter
        if self.health is None:
            self.posterior = pf.update_altitude(t_s, reading, u_in_force)
            return
        skipped = pf.n_degenerate_updates
        self.posterior = pf.update_altitude(t_s, reading, u_in_force)
        y_hat, var_y = pf.predicted_reading  # the predicted cloud's, from the update's own pass
        verdict = self.health.observe(t_s, altimeter_nis(reading, y_hat, var_y, pf.sigma_alt_m), self.posterior.ess,
                                      self.posterior.n_particles, pf.n_degenerate_updates > skipped)
        if verdict is None:
            return
        f = self.mission.filter
        mean, std = recovery_distribution(self.posterior.mean, self.posterior.cov, self.mission.prior.std,
                                          self.terrain, factor=f.health_widen_factor)
        self.posterior = pf.reinitialise(t_s, mean, std)
        self.counts.filter_resets += 1
        log.warning("t=%.1f s: filter lost (%s): re-initialised from the widened distribution (horizontal std "
                    "%.0f m, down %.0f m)", t_s, verdict.reason, max(std[0], std[1]), std[2])
        self._notify(f"filter lost ({verdict.criterion}): re-initialised", 4)

    def _plausible(self, reading: AltimeterReading | VelocityReading) -> bool:
        """Readings a real vehicle can send: a timestamp that a setpoint's ``uint32`` milliseconds can
        echo (under 49.7 days), a clearance under :data:`MAX_CLEARANCE_M`, a speed under
        :data:`MAX_SPEED_M_S`. Anything else is refused (counted in ``rejected_readings``); "no
        measurement" (a negative or NaN clearance, a non-finite velocity) is handled later."""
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
            count = self.counts.rejected_readings + 1
            if count in (1, 10, 100) or count % 1000 == 0:
                log.warning("implausible %s refused (x%d)", kind, count)
        return ok

    # ------------------------------------------------------------------ restart

    def _resume(self, reading: VelocityReading) -> bool:
        """Re-initialise the filter after a restart from the first usable velocity reading (see
        :mod:`dualnav.companion.restart`); True when done (the reading is then assimilated as usual)."""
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
        self.resuming = False
        self.posterior = self.filter.posterior()
        self._notify(text, 5)
        return True

    def save_checkpoint(self, folder: Path, identity: dict, failures: WriteFailures) -> None:
        """The filter state to ``folder/checkpoint.npz`` (atomic), for a restart after a crash; a failed
        write is counted in ``failures``, never raised."""
        failures.attempt("checkpoint.npz", save_checkpoint, folder, self.filter.state_dict(), identity)
