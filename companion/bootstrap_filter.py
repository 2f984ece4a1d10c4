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

Two implementations of the same cycle (``kernels``): ``"numpy"``, the reference, on the (N, 6) cloud, and
``"numba"`` (the default), the compiled kernels of :mod:`dualnav.companion.filter_kernels` on a state-major
(6, N) cloud (:attr:`BootstrapFilter.particles` is its transpose view): the prediction, the terrain lookup
(the map's own B-spline when the altimeter's terrain is a :class:`dualnav.terrain.TerrainMap`, else its
``elevation``) and the log weights in one blocked pass, then the normalisation with the weighted mean and
covariance, systematic ancestors and the gather. Same equations and the same distribution; the random
streams differ (the kernels' normals come from their own ziggurat on the same generator's raw words, and
the systematic resampling's one uniform is its ``random()``), so the two paths give different clouds
for one seed, each reproducible.
"""

from __future__ import annotations

import numpy as np

from dualnav.companion import filter_kernels
from dualnav.companion.kernel_normals import BorrowedStream, lendable, standard_normals
from dualnav.companion.observation_models import AltimeterModel, VelocitySensorModel
from dualnav.companion.plant_model import STATE_DIM, PlantModel, kept_interval
from dualnav.companion.resampling import RESAMPLING_SCHEMES, effective_sample_size, normalise_log_weights
from dualnav.terrain.spline_kernels import grid_parameters

__all__ = ["BootstrapFilter"]

#: log of the smallest normal double: a correction whose every ``w_l ρ_l`` is below it is skipped.
_LOG_UNDERFLOW = float(np.log(np.finfo(float).tiny))

#: The implementations of the cycle (module docstring).
KERNELS = ("numba", "numpy")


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
        kernels: ``"numba"`` (compiled) or ``"numpy"`` (the reference); module docstring.
    """

    def __init__(self, model: PlantModel, altimeter: AltimeterModel, n_particles: int, prior_mean, prior_std,
                 rng: np.random.Generator, resample_threshold: float = 0.5, resampling: str = "systematic",
                 time_s: float = 0.0, kernels: str = "numba"):
        if n_particles < 1:
            raise ValueError(f"n_particles: must be >= 1 (got {n_particles})")
        if not 0.0 <= resample_threshold <= 1.0:
            raise ValueError(f"resample_threshold: must be in [0, 1] (got {resample_threshold})")
        if resampling not in RESAMPLING_SCHEMES:
            raise ValueError(f"resampling: unknown scheme {resampling!r} (known: {', '.join(RESAMPLING_SCHEMES)})")
        if kernels not in KERNELS:
            raise ValueError(f"kernels: expected one of {', '.join(KERNELS)} (got {kernels!r})")
        self.model = model
        self.altimeter = altimeter
        self.velocity = VelocitySensorModel()
        self.n_particles = int(n_particles)
        self.rng = rng
        self.resample_threshold = float(resample_threshold)
        self._resample = RESAMPLING_SCHEMES[resampling]
        self.time_s = float(time_s)
        self.kernels = kernels
        self._compiled = kernels == "numba"
        self.resampling = resampling
        terrain = altimeter.terrain
        self._spline = None  # the compiled lookup's map: (coefficients, grid parameters) of a TerrainMap
        if self._compiled and hasattr(terrain, "bspline_coefficients") and hasattr(terrain, "spacing_m"):
            self._spline = (np.ascontiguousarray(terrain.bspline_coefficients), grid_parameters(terrain))
        mean, std = np.asarray(prior_mean, dtype=float), np.asarray(prior_std, dtype=float)
        particles = mean + std * rng.standard_normal((self.n_particles, STATE_DIM))
        # numpy: the (N, 6) cloud; numba: the (6, N) cloud (the same draws), particles its transpose
        self._cloud = np.ascontiguousarray(particles.T) if self._compiled else particles
        self.log_weights = np.full(self.n_particles, -np.log(self.n_particles))
        self.weights = np.full(self.n_particles, 1.0 / self.n_particles)
        self.ess = float(self.n_particles)
        self.n_resamples = 0
        self.n_degenerate_updates = 0
        self._moments: tuple[np.ndarray, np.ndarray] | None = None  # compiled: (mean, cov) of the current cloud
        self._terms_for_dt: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None  # see _transition_terms

    def _transition_terms(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``A(δ)``, ``B(δ)`` and ``L`` with ``L Lᵀ = Q(δ)`` for ``δ = dt`` rounded to the nanosecond, kept for the
        next call with the same rounded interval (:func:`dualnav.companion.plant_model.kept_interval`; building them
        took about 50 µs a cycle, a third of the cycle at N = 10³)."""
        dt = kept_interval(dt)
        if self._terms_for_dt is None or self._terms_for_dt[0] != dt:
            transition, control = self.model.transition(dt)
            factor = np.linalg.cholesky(self.model.process_noise_cov(dt))
            self._terms_for_dt = (dt, np.ascontiguousarray(transition), control, np.ascontiguousarray(factor))
        return self._terms_for_dt[1], self._terms_for_dt[2], self._terms_for_dt[3]

    @property
    def particles(self) -> np.ndarray:
        """The cloud, (N, 6) (on the compiled path a transpose view of the (6, N) state)."""
        return self._cloud.T if self._compiled else self._cloud

    def predict(self, to_time_s: float, u_ned) -> None:
        """``x_l ← A(δ) x_l + B(δ) u + ξ_l``, ``ξ_l ~ N(0, Q(δ))``, ``δ = to_time_s - time_s`` (0: nothing drawn)."""
        dt = float(to_time_s) - self.time_s
        if dt < 0.0:
            raise ValueError(f"to_time_s: {to_time_s} s is before the filter's time {self.time_s} s")
        if dt == 0.0:
            return
        transition, control, factor = self._transition_terms(dt)
        if self._compiled:
            a, drift, noise_map, normals = self._prediction_terms(transition, control, factor, u_ned)
            predicted = np.empty((STATE_DIM, self.n_particles))
            filter_kernels.predict(self._cloud, a, drift, noise_map, normals, predicted)
            self._cloud = predicted
            self._moments = None
            self.time_s = float(to_time_s)
            return
        noise = self.rng.standard_normal((self.n_particles, STATE_DIM))
        self._cloud = self._cloud @ transition.T + control @ np.asarray(u_ned, dtype=float) + noise @ factor.T
        self.time_s = float(to_time_s)

    def _prediction_terms(self, transition: np.ndarray, control: np.ndarray, factor: np.ndarray, u_ned,
                          draw: bool = True) -> tuple:
        """The compiled prediction's ``A``, ``B u``, noise map ``G = L`` (all six rows get noise) and the (6, N)
        standard normals (:func:`dualnav.companion.filter_kernels.predict`; with ``draw`` False an empty (6, 0):
        the kernel draws them)."""
        normals = np.empty((STATE_DIM, self.n_particles if draw else 0))
        if draw:
            standard_normals(self.rng, normals)
        return (np.ascontiguousarray(transition), np.ascontiguousarray(control @ np.asarray(u_ned, dtype=float)),
                np.ascontiguousarray(factor), normals)

    def update_altitude(self, time_s: float, reading: float, u_ned) -> None:
        """Predict to ``time_s``, reweight by the altimeter reading ``y`` (:class:`AltimeterModel`)."""
        if self._compiled and self._spline is not None:
            self._update_altitude_compiled(time_s, float(reading), u_ned)
            return
        self.predict(time_s, u_ned)
        if self._compiled:
            x = self._cloud
            self._correct(self.altimeter.log_likelihood(float(reading), x[0], x[1], x[2]))
            return
        x = self.particles
        self._correct(self.altimeter.log_likelihood(float(reading), x[:, 0], x[:, 1], x[:, 2]))

    def _update_altitude_compiled(self, time_s: float, reading: float, u_ned) -> None:
        """:meth:`update_altitude` on the map's B-spline: the prediction, the lookup and the candidate log weights
        ``log w_l - (y + d_l + h_l)²/(2σ²)`` in one pass
        (:func:`dualnav.companion.filter_kernels.predict_and_weigh_altitude`), then :meth:`_reweigh`."""
        dt = float(time_s) - self.time_s
        if dt < 0.0:
            raise ValueError(f"to_time_s: {time_s} s is before the filter's time {self.time_s} s")
        n = self.n_particles
        in_kernel = dt > 0.0 and lendable(self.rng)  # the kernel draws the normals (companion.kernel_normals)
        if dt > 0.0:
            transition, control, factor = self._transition_terms(dt)
            terms = self._prediction_terms(transition, control, factor, u_ned, draw=not in_kernel)
        else:  # no prediction: A = I, B u = 0, G = 0 copy the cloud exactly
            terms = (np.eye(STATE_DIM), np.zeros(STATE_DIM), np.zeros((STATE_DIM, 1)), np.zeros((1, n)))
        predicted, candidate, means = np.empty((STATE_DIM, n)), np.empty(n), np.empty(n)
        sigma = float(self.altimeter.sigma_m)
        assert self._spline is not None
        a, drift, noise_map, normals = terms
        with BorrowedStream(self.rng, lend=in_kernel) as stream:
            peak = filter_kernels.predict_and_weigh_altitude(
                self._cloud, a, drift, noise_map, normals, self._spline[0], self._spline[1], reading, sigma, 0.0,
                False, np.ascontiguousarray(self.log_weights), np.ascontiguousarray(self.weights), predicted,
                candidate, means, np.empty(3), filter_kernels.NO_STREAM if stream is None else stream)
        self._cloud = predicted
        self._moments = None
        self.time_s = float(time_s)
        self._reweigh(candidate, peak)

    def update_velocity(self, time_s: float, v_ned, cov, u_ned) -> None:
        """Predict to ``time_s``, reweight by the velocity reading ``v`` of covariance ``R`` (3, 3)."""
        self.predict(time_s, u_ned)
        self._correct(self.velocity.log_likelihood(np.asarray(v_ned, dtype=float), self.particles[:, 3:].T, cov))

    def _reweigh(self, candidate: np.ndarray, peak: float) -> None:
        """The compiled correction from the candidate log weights ``c_l`` and their maximum: skipped below the
        underflow; else ``w = exp(c - max c)/Σ``, the ESS and the weighted mean and covariance in one call
        (:func:`dualnav.companion.filter_kernels.normalise_and_moments`); resampled (systematic ancestors,
        :func:`~dualnav.companion.filter_kernels.systematic_ancestors`, other schemes by
        :mod:`dualnav.companion.resampling`, then the gather) when ``ESS < threshold · N``."""
        if not peak >= _LOG_UNDERFLOW:
            self.n_degenerate_updates += 1
            return
        n = self.n_particles
        weights, log_weights = np.empty(n), np.empty(n)
        mean, cov = np.empty(STATE_DIM), np.empty((STATE_DIM, STATE_DIM))
        shift = np.ascontiguousarray(self._cloud[:, 0])  # any point inside the cloud (normalise_and_moments)
        self.ess = filter_kernels.normalise_and_moments(candidate, peak, self._cloud, shift, weights, log_weights,
                                                        mean, cov)
        if self.ess < self.resample_threshold * n:
            if self.resampling == "systematic":
                ancestors = np.empty(n, dtype=np.int64)
                filter_kernels.systematic_ancestors(weights, self.rng.random(), ancestors)
            else:
                ancestors = np.ascontiguousarray(self._resample(weights, self.rng, n), dtype=np.int64)
            resampled = np.empty((STATE_DIM, n))
            filter_kernels.gather_and_jitter(self._cloud, ancestors, np.eye(1), np.empty((0, n)), resampled)
            self._cloud = resampled
            self._moments = None
            self.log_weights = np.full(n, -np.log(n))
            self.weights = np.full(n, 1.0 / n)
            self.n_resamples += 1
        else:
            self.weights, self.log_weights = weights, log_weights
            self._moments = (mean, cov)

    def _correct(self, log_likelihood: np.ndarray) -> None:
        candidate = self.log_weights + log_likelihood
        if self._compiled:
            candidate[np.isnan(candidate)] = -np.inf
            self._reweigh(candidate, float(np.max(candidate)))
            return
        if not float(np.max(candidate)) >= _LOG_UNDERFLOW:
            self.n_degenerate_updates += 1
            return
        weights, log_weights = normalise_log_weights(candidate)
        self.ess = effective_sample_size(weights)
        if self.ess < self.resample_threshold * self.n_particles:
            self._cloud = self._cloud[self._resample(weights, self.rng, self.n_particles)]
            self.log_weights = np.full(self.n_particles, -np.log(self.n_particles))
            self.weights = np.full(self.n_particles, 1.0 / self.n_particles)
            self.n_resamples += 1
        else:
            self.weights, self.log_weights = weights, log_weights

    @property
    def mean(self) -> np.ndarray:
        """``x̂ = Σ w_l x_l`` (6,)."""
        if self._compiled:
            return self._compiled_moments()[0].copy()
        return self.weights @ self.particles

    @property
    def cov(self) -> np.ndarray:
        """``Σ w_l (x_l - x̂)(x_l - x̂)ᵀ`` (6, 6)."""
        if self._compiled:
            return self._compiled_moments()[1].copy()
        centred = self.particles - self.mean
        return (centred * self.weights[:, None]).T @ centred

    def _compiled_moments(self) -> tuple[np.ndarray, np.ndarray]:
        """The compiled path's moments of the current cloud: those the last correction computed, or
        :func:`dualnav.companion.filter_kernels.weighted_moments` once after a prediction or a resampling."""
        if self._moments is None:
            mean, cov = np.empty(STATE_DIM), np.empty((STATE_DIM, STATE_DIM))
            filter_kernels.weighted_moments(self._cloud, np.ascontiguousarray(self.weights), mean, cov)
            self._moments = (mean, cov)
        return self._moments
