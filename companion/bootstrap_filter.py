"""The textbook bootstrap particle filter (Gordon, Salmond and Smith 1993), over the same model objects.

Nothing of what the flown filter (:mod:`dualnav.companion.particle_filter`) adds: no closed-form first
readings, no marginalised down position, no ensemble velocity update, no regularisation, no acquisition
phase. It is the reference the flown filter's additions are measured against (the ``ours-bootstrap``
filter of ``benchmarks/bench_particle_filter.py``, like for like with the ``particles`` library) and
a second filter checked against the Kalman filter on the same linear-Gaussian case.

One cycle, for a reading ``y`` at time ``t``, on N particles ``x_l`` (N, 6) with log-weights ``log w_l``:

1. predict over ``δ = t - t_prev``: ``x_l ← A(δ) x_l + B(δ) u + ξ_l``, ``ξ_l ~ N(0, Q(δ))``
   (:class:`dualnav.companion.plant_model.PlantModel`);
2. reweight: ``log w_l += log p(y | x_l)`` (:mod:`dualnav.companion.observation_models`), normalise;
3. resample (systematic by default) when ``ESS = 1 / Σ w_l² < threshold · N``, weights back to ``1/N``.

The estimate is the weighted mean and covariance. A reading that leaves no usable weight (every
particle off the map, or every product underflowing) is skipped and counted in ``n_degenerate_updates``.
All randomness comes from the ``numpy.random.Generator`` given, prediction noise then resampling.
"""

from __future__ import annotations

import numpy as np

from dualnav.companion.observation_models import AltimeterModel, VelocitySensorModel
from dualnav.companion.plant_model import STATE_DIM, PlantModel
from dualnav.companion.resampling import RESAMPLING_SCHEMES, effective_sample_size, normalise_log_weights

__all__ = ["BootstrapFilter"]

#: log of the smallest normal double: a correction whose every ``w_l ρ_l`` is below it is skipped.
_LOG_UNDERFLOW = float(np.log(np.finfo(float).tiny))


class BootstrapFilter:
    """``pf = BootstrapFilter(model, altimeter, N, prior_mean, prior_std, rng)``; then ``pf.update_altitude(t, y, u)``,
    ``pf.update_velocity(t, v, R, u)``; ``pf.mean``, ``pf.cov``, ``pf.ess`` (module docstring).

    Args:
        model: the plant (transition and process noise).
        altimeter: the altimeter's observation model (the map and ``σ``).
        n_particles: N >= 1.
        prior_mean, prior_std: the independent Gaussian prior, (6,) each.
        rng: the only source of randomness.
        resample_threshold: resample when ``ESS < threshold · N``, in [0, 1] (0: never).
        resampling: a scheme of :data:`dualnav.companion.resampling.RESAMPLING_SCHEMES`.
        time_s: the prior's time, s.
    """

    def __init__(self, model: PlantModel, altimeter: AltimeterModel, n_particles: int, prior_mean, prior_std,
                 rng: np.random.Generator, resample_threshold: float = 0.5, resampling: str = "systematic",
                 time_s: float = 0.0):
        if n_particles < 1:
            raise ValueError(f"n_particles: must be >= 1 (got {n_particles})")
        if not 0.0 <= resample_threshold <= 1.0:
            raise ValueError(f"resample_threshold: must be in [0, 1] (got {resample_threshold})")
        if resampling not in RESAMPLING_SCHEMES:
            raise ValueError(f"resampling: unknown scheme {resampling!r} (known: {', '.join(RESAMPLING_SCHEMES)})")
        self.model = model
        self.altimeter = altimeter
        self.velocity = VelocitySensorModel()
        self.n_particles = int(n_particles)
        self.rng = rng
        self.resample_threshold = float(resample_threshold)
        self._resample = RESAMPLING_SCHEMES[resampling]
        self.time_s = float(time_s)
        mean, std = np.asarray(prior_mean, dtype=float), np.asarray(prior_std, dtype=float)
        self.particles = mean + std * rng.standard_normal((self.n_particles, STATE_DIM))
        self.log_weights = np.full(self.n_particles, -np.log(self.n_particles))
        self.weights = np.full(self.n_particles, 1.0 / self.n_particles)
        self.ess = float(self.n_particles)
        self.n_resamples = 0
        self.n_degenerate_updates = 0

    def predict(self, to_time_s: float, u_ned) -> None:
        """``x_l ← A(δ) x_l + B(δ) u + ξ_l``, ``ξ_l ~ N(0, Q(δ))``, ``δ = to_time_s - time_s`` (0: nothing drawn)."""
        dt = float(to_time_s) - self.time_s
        if dt < 0.0:
            raise ValueError(f"to_time_s: {to_time_s} s is before the filter's time {self.time_s} s")
        if dt == 0.0:
            return
        transition, control = self.model.transition(dt)
        factor = np.linalg.cholesky(self.model.process_noise_cov(dt))
        noise = self.rng.standard_normal((self.n_particles, STATE_DIM))
        self.particles = self.particles @ transition.T + control @ np.asarray(u_ned, dtype=float) + noise @ factor.T
        self.time_s = float(to_time_s)

    def update_altitude(self, time_s: float, reading: float, u_ned) -> None:
        """Predict to ``time_s``, reweight by the altimeter reading ``y`` (:class:`AltimeterModel`)."""
        self.predict(time_s, u_ned)
        x = self.particles
        self._correct(self.altimeter.log_likelihood(float(reading), x[:, 0], x[:, 1], x[:, 2]))

    def update_velocity(self, time_s: float, v_ned, cov, u_ned) -> None:
        """Predict to ``time_s``, reweight by the velocity reading ``v`` of covariance ``R`` (3, 3)."""
        self.predict(time_s, u_ned)
        self._correct(self.velocity.log_likelihood(np.asarray(v_ned, dtype=float), self.particles[:, 3:].T, cov))

    def _correct(self, log_likelihood: np.ndarray) -> None:
        candidate = self.log_weights + log_likelihood
        if not float(np.max(candidate)) >= _LOG_UNDERFLOW:
            self.n_degenerate_updates += 1
            return
        weights, log_weights = normalise_log_weights(candidate)
        self.ess = effective_sample_size(weights)
        if self.ess < self.resample_threshold * self.n_particles:
            self.particles = self.particles[self._resample(weights, self.rng, self.n_particles)]
            self.log_weights = np.full(self.n_particles, -np.log(self.n_particles))
            self.weights = np.full(self.n_particles, 1.0 / self.n_particles)
            self.n_resamples += 1
        else:
            self.weights, self.log_weights = weights, log_weights

    @property
    def mean(self) -> np.ndarray:
        """``x̂ = Σ w_l x_l`` (6,)."""
        return self.weights @ self.particles

    @property
    def cov(self) -> np.ndarray:
        """``Σ w_l (x_l - x̂)(x_l - x̂)ᵀ`` (6, 6)."""
        centred = self.particles - self.mean
        return (centred * self.weights[:, None]).T @ centred
