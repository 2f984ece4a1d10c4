"""Regularised bootstrap particle filter for terrain-aided navigation (the paper's Algorithm 2).

The posterior of the state ``X = (n, e, d, vn, ve, vd)`` is approximated by N weighted particles,
``mu^N = sum_l w_l delta_{x_l}``, with the estimate ``x_hat = sum_l w_l x_l`` (normalised weights;
the paper prints a stray ``1/N``; docs/design.md, 'Particle filter'). Arrays: particles (N, 6), weights (N,).

One cycle, for a measurement ``y`` at time ``t``:

1. **Prediction** from the filter's time to ``t`` with the interval ``dt`` actually elapsed
   (docs/design.md, 'Plant'): ``x_l <- A(dt) x_l + B(dt) u + xi_l``, ``xi_l ~ N(0, Q(dt))``, vectorised as
   ``A S + L E + (B u) 1^T`` on the state-major cloud ``S = X^T`` (6, N), with ``E`` (6, N)
   standard normal draws and ``L L^T = Q(dt)``; ``u`` is the control held over the interval.
2. **Correction** of an altimeter reading in log space: ``log w_l += -1/2 (r_l/σ)²``
   with the residual ``r_l = y - h(x_l)``, ``h(x) = -d - h_m(n, e)``, ``σ = sigma_alt``; then subtract
   the maximum, exponentiate and normalise. A velocity reading (``h(x) = (vn, ve, vd)``, ``R`` the (3, 3)
   covariance sent with it) moves the particles' velocities instead (ensemble Kalman update,
   :meth:`ParticleFilter._ensemble_velocity_update`).

3. **Adaptive resampling**: when ``ESS = 1 / sum w_l² < threshold · N`` (threshold 1/2), draw N
   ancestors (systematic resampling by default, :mod:`companion.resampling`) and reset the
   weights to ``1/N``.
4. **Regularisation** (Musso, Oudjane, Le Gland 2001), after a resampling only: jitter the
   *position* of every particle, ``p_l <- p_l + h D eps_l``, ``eps_l ~ N(0, I_3)``, where
   ``D D^T`` is the weighted position covariance computed *before* resampling and
   ``h = (4/(n+2))^(1/(n+4)) N^(-1/(n+4))`` with ``n = 3`` the jittered dimension (the optimal
   Gaussian-kernel bandwidth). Velocity is measured directly and is not jittered. The jitter
   restores diversity after resampling at the price of inflating the position covariance by
   about ``(1 + h²)`` (h² ≈ 0.08 at N = 5000, 0.035 at N = 100000).

   **Kernel cap** (ours): at 10 Hz the filter resamples on most updates, and while the position is
   still spread over hundreds of metres the plain kernel (``h·σ`` ≈ 86 m for σ = 300 m at N = 5000)
   random-walks the cloud far faster than the dynamics allow. The kernel is therefore
   ``K = h² P`` scaled so that its largest variance is at most ``jitter_cap`` (default 16) times
   the position process-noise variance accumulated since the previous resampling
   (:func:`capped_kernel_covariance`): diversity is restored at a scale tied to the dynamics
   (the cap's value was chosen on flights: docs/notes/particle-filter.md).

**Marginalised down position** (``marginalise_down``, Rao-Blackwellisation; ours, measured): the
altimeter is linear in ``d`` and so are the dynamics, so given a particle's sampled horizontal
position and velocity history ``d`` is Gaussian, ``N(m_l, P)``, with the *same* variance ``P`` for every
particle. The cloud then samples ``(n, e, v)`` and carries ``m_l`` in its down column:

- prediction: ``m_l <- m_l + A_dv vd_l + B_d u_d + (Q_dv/Q_vv) w_vd,l`` (the mean of the down noise
  given the particle's sampled down-velocity noise ``w_vd,l``), ``P <- P + Q_dd - Q_dv²/Q_vv``;
- altimeter: weight ``N(y; -m_l - h_l, P + σ²)``, then ``m_l <- m_l - P/(P+σ²) (y + m_l + h_l)``,
  ``P <- P σ²/(P+σ²)``;
- the estimate's down variance is ``P + Σ w_l (m_l - m̄)²``; the regularisation jitters ``(n, e)``
  only.

Over flat ground every particle then gets the same weight (``h_l`` is the same), so the cloud is not
resampled and its horizontal positions do not collapse into clumps (with sampled ``d`` they did:
docs/notes/particle-filter.md).

**First readings** (exact): until the first prediction, the prior's velocity and its down
position are independent Gaussian draws, so the first velocity reading and the first altimeter
reading are assimilated in closed form on those components (optimal importance distribution)
instead of by reweighting, which would otherwise keep about 0.1 % of the particles (velocity
prior 1 m/s against a 0.1 m/s sensor) and, with them, 0.1 % of the horizontal positions; see
``_first_velocity_update`` and ``_first_altitude_update``.

Out-of-map particles. Where the terrain map returns NaN (outside its extent) the altimeter
cannot be predicted, and a particle there cannot explain an altimeter reading: its
log-likelihood is ``-inf`` and its weight becomes exactly zero (it is never resampled). Velocity
updates do not involve the map and leave such weights as they are (zero stays zero).

Degenerate updates. If a correction would leave no usable weight, either because no particle
with non-zero weight has a finite likelihood (the whole cloud is off the map) or because every
product ``w_l rho_l`` underflows double precision (``max_l (log w_l + log rho_l) <
log(2.2e-308) ≈ -708``: the reading is tens of standard deviations away from every particle), the
update is skipped: the prediction stands, the previous weights are kept,
``n_degenerate_updates`` is incremented and a warning is logged. The filter never produces NaN
weights or a NaN estimate; a growing ``n_degenerate_updates`` is the sign of a lost filter.

Determinism: all randomness comes from the ``numpy.random.Generator`` passed in, in a fixed
order (prediction noise, then resampling, then jitter), so the same seed and inputs give
bit-identical particles.

Storage: the cloud is kept state-major, (6, N) C-contiguous, so that each component is one
contiguous row (the terrain lookup gets contiguous north and east arrays, and every elementwise
operation runs over long rows); :attr:`ParticleFilter.particles` is its (N, 6) transpose view.

Snapshots: the particle and weight arrays are never modified in place once published (each
prediction and each resampling builds new arrays, which are then made read-only), so a
:class:`Posterior` holds references to them without copying and stays valid after the filter
moves on.

Usage::

    from dualnav.companion.particle_filter import ParticleFilter
    from dualnav.companion.plant_model import PlantModel
    pf = ParticleFilter(PlantModel(), terrain_map, 5000, prior_mean, prior_std, rng)
    posterior = pf.update_altitude(t, height_above_terrain_m, u_ned)
    posterior = pf.update_velocity(t, v_ned, v_cov, u_ned)
    posterior.mean, posterior.cov            # (6,), (6, 6)
"""

from __future__ import annotations

import logging
import math
import numbers
from dataclasses import dataclass

import numpy as np

from dualnav.companion import filter_kernels
from dualnav.companion.kernel_normals import BorrowedStream, lendable, standard_normals
from dualnav.companion.kernel_threads import KernelThreads
from dualnav.companion.observation_models import (AltimeterModel, TerrainLike, altimeter_residual_sums,
                                                  predicted_reading_moments)
from dualnav.companion.plant_model import CONTROL_DIM, STATE_DIM, PlantModel, kept_interval
from dualnav.companion.resampling import RESAMPLING_SCHEMES, effective_sample_size, normalise_log_weights
from dualnav.missions.schema import FilterSpec, SensorSpec
from dualnav.terrain.spline_kernels import grid_parameters

__all__ = [
    "ParticleFilterError",
    "TerrainLike",
    "Posterior",
    "ParticleFilter",
    "LOG_WEIGHT_UNDERFLOW",
    "weighted_mean_and_covariance",
    "regularisation_bandwidth",
    "psd_factor",
]

logger = logging.getLogger(__name__)

#: log of the smallest normal double: below it every ``w_l rho_l`` underflows.
LOG_WEIGHT_UNDERFLOW = math.log(np.finfo(float).tiny)

#: Dimension jittered by the regularisation: position (n, e, d).
_JITTERED_DIM = 3

#: The implementations of the cycle: compiled kernels (:mod:`companion.filter_kernels`) or the numpy reference.
KERNELS = ("numba", "numpy")


class ParticleFilterError(ValueError):
    """A bad setting or measurement given to the particle filter; the message names it."""


# ----------------------------------------------------------------------------------------------
# Pure functions
# ----------------------------------------------------------------------------------------------


def weighted_mean_and_covariance(
    particles: np.ndarray,
    weights: np.ndarray,
    workspace: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted moments ``m = sum_l w_l x_l`` and ``P = sum_l w_l (x_l - m)(x_l - m)^T``.

    Args:
        particles: shape (N, d); fastest when column-major (``particles.T`` C-contiguous, as the
            filter stores them).
        weights: normalised weights, shape (N,).
        workspace: optional pair of scratch arrays of shape (d, N) (float), to avoid two
            temporary allocations.

    Returns:
        ``m`` (d,) and the symmetric ``P`` (d, d) (the plug-in estimate, without the
        ``1 / (1 - sum w²)`` bias correction).
    """
    by_row = particles.T  # (d, N)
    mean = by_row @ weights
    if workspace is None:
        centred = by_row - mean[:, None]
        scaled = centred * weights
    else:
        centred, scaled = workspace
        np.subtract(by_row, mean[:, None], out=centred)
        np.multiply(centred, weights, out=scaled)
    cov = scaled @ centred.T
    return mean, 0.5 * (cov + cov.T)


def regularisation_bandwidth(n_particles: int, dim: int = _JITTERED_DIM) -> float:
    """Optimal Gaussian-kernel bandwidth ``h = (4/(n+2))^(1/(n+4)) N^(-1/(n+4))``, ``n = dim``."""
    if n_particles < 1 or dim < 1:
        raise ParticleFilterError(f"regularisation_bandwidth: need N >= 1 and dim >= 1 (got {n_particles}, {dim})")
    return (4.0 / (dim + 2)) ** (1.0 / (dim + 4)) * float(n_particles) ** (-1.0 / (dim + 4))


def capped_kernel_covariance(position_cov: np.ndarray, bandwidth: float, max_variance: float) -> np.ndarray:
    """Regularisation kernel ``K = h² P``, scaled down so that its largest eigenvalue is ``<= max_variance``.

    ``K = h² P · min(1, max_variance / lambda_max(h² P))``: the kernel keeps the shape of the weighted
    covariance ``P`` (3, 3) but never adds more spread than ``max_variance`` (m²) in any direction.
    """
    kernel = bandwidth * bandwidth * np.asarray(position_cov, dtype=float)
    largest = float(np.max(np.linalg.eigvalsh(0.5 * (kernel + kernel.T))))
    if largest > max_variance:
        kernel = kernel * (max_variance / largest)
    return kernel


def psd_factor(cov: np.ndarray) -> np.ndarray:
    """A square root ``L`` (d, d) with ``L L^T = cov`` for a symmetric positive semi-definite ``cov``.

    Diagonal matrices get the exact ``diag(sqrt(cov_ii))`` (zeros allowed). Otherwise the
    Cholesky factor; if ``cov`` is singular to rounding, a jitter ``eps I`` is added with ``eps``
    growing from ``1e-12`` to ``1e-6`` times the mean variance until the factorisation succeeds
    (a weighted sample covariance is PSD up to rounding of order 1e-16, so this always succeeds
    for one).
    """
    cov = np.asarray(cov, dtype=float)
    diagonal = np.diagonal(cov)
    if not np.all(np.isfinite(cov)) or np.any(diagonal < 0.0):
        raise ParticleFilterError("covariance: must be finite with a non-negative diagonal")
    if np.count_nonzero(cov - np.diag(diagonal)) == 0:
        return np.diag(np.sqrt(diagonal))
    scale = max(float(np.mean(diagonal)), np.finfo(float).tiny)
    eye = np.eye(cov.shape[0])
    for relative_jitter in (0.0, 1e-12, 1e-10, 1e-8, 1e-6):
        try:
            return np.linalg.cholesky(cov + relative_jitter * scale * eye)
        except np.linalg.LinAlgError:
            continue
    raise ParticleFilterError("covariance: not positive semi-definite (Cholesky failed with jitter 1e-6)")


def _as_vector(value, size: int, name: str) -> np.ndarray:
    """``value`` as a finite float array of shape (size,), or :class:`ParticleFilterError`."""
    array = np.asarray(value, dtype=float)
    if array.shape != (size,) or not np.isfinite(array).all():
        raise ParticleFilterError(f"{name}: expected {size} finite numbers (got {value!r})")
    return array


def _is_integer(value: object) -> bool:
    """An integer, not a bool (a ``numbers.Integral``: int, numpy's integers). It takes an object: mypy does not
    know that int is a ``numbers.Integral`` (the ABCs are registered at run time), and on a value annotated
    ``int`` it takes the isinstance to be always false and everything after it to be unreachable."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _as_finite(value, name: str) -> float:
    if not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ParticleFilterError(f"{name}: expected a finite number (got {value!r})")
    return float(value)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


# ----------------------------------------------------------------------------------------------
# Posterior
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Posterior:
    """The filter's belief at ``time_s``: moments plus the weighted cloud itself.

    Compared by identity (``eq=False``): its fields are arrays.

    Attributes:
        time_s: sim time of the belief, s.
        mean: ``x_hat = sum_l w_l x_l``, shape (6,).
        cov: weighted covariance, shape (6, 6).
        ess: effective sample size ``1 / sum w²`` of the weights the last correction produced,
            *before* any resampling it triggered (after a resampling the cloud's own weights are
            uniform, ESS = N); for a belief with no correction since the last prediction, the
            ESS of the current weights.
        n_particles: N.
        resampled: whether the correction that produced this belief resampled the cloud.
        particles: the cloud, shape (N, 6), read-only (shared with the filter, never modified).
        weights: normalised weights, shape (N,), read-only.
    """

    time_s: float
    mean: np.ndarray
    cov: np.ndarray
    ess: float
    n_particles: int
    resampled: bool
    particles: np.ndarray
    weights: np.ndarray

    @classmethod
    def from_particles(
        cls,
        time_s: float,
        particles: np.ndarray,
        weights: np.ndarray | None = None,
        *,
        resampled: bool = False,
        ess: float | None = None,
    ) -> Posterior:
        """Summarise a weighted cloud (N, 6) (uniform weights if ``weights`` is None).

        ``ess`` defaults to the ESS of ``weights``. Weights are normalised here.
        """
        particles = np.asarray(particles, dtype=float)
        if particles.ndim != 2 or particles.shape[1] != STATE_DIM or particles.shape[0] == 0:
            raise ParticleFilterError(f"particles: expected shape (N, 6) with N >= 1 (got {particles.shape})")
        n = particles.shape[0]
        if weights is None:
            weights = np.full(n, 1.0 / n)
        else:
            weights = np.asarray(weights, dtype=float)
            total = float(np.sum(weights))
            if weights.shape != (n,) or not np.isfinite(total) or total <= 0.0 or weights.min() < 0.0:
                raise ParticleFilterError("weights: expected N finite non-negative numbers with a positive sum")
            weights = weights / total
        mean, cov = weighted_mean_and_covariance(particles, weights)
        return cls(
            time_s=float(time_s),
            mean=_read_only(mean),
            cov=_read_only(cov),
            ess=effective_sample_size(weights) if ess is None else float(ess),
            n_particles=n,
            resampled=bool(resampled),
            particles=particles,
            weights=weights,
        )


# ----------------------------------------------------------------------------------------------
# The filter
# ----------------------------------------------------------------------------------------------


class ParticleFilter:
    """Regularised bootstrap particle filter with adaptive resampling (see the module docstring).

    The settings' defaults are the mission schema's (:class:`missions.schema.FilterSpec`), defined there once.

    Args:
        model: the plant (``A(dt)``, ``B(dt)``, ``Q(dt)``).
        terrain: any object with ``elevation(north, east)`` returning NaN outside the map.
        n_particles: N >= 1.
        prior_mean: shape (6,), mean of the independent Gaussian prior.
        prior_std: shape (6,), its standard deviations (>= 0).
        rng: the only source of randomness.
        sigma_alt_m: default altimeter noise standard deviation, m (> 0).
        resample_threshold: resample when ``ESS < resample_threshold · N``; in [0, 1]
            (0 never resamples).
        regularise: jitter the positions after each resampling.
        resampling: name of a scheme in :data:`companion.resampling.RESAMPLING_SCHEMES`.
        time_s: time of the prior, s.
        jitter_cap: the regularisation kernel's variance is capped at ``jitter_cap`` times the
            position process-noise variance accumulated since the previous resampling (> 0; the plain
            Musso-Oudjane-Le Gland kernel, uncapped, was measured worse: see the module docstring).
        n_acquisition: particles to start with (>= n_particles; None: n_particles). The cloud is
            cut down to ``n_particles`` at the first resampling where its horizontal spread (square
            root of the largest eigenvalue of the weighted north-east covariance) is below
            ``acquisition_radius_m``, or at the first resampling after ``acquisition_max_s``.
        marginalise_down: carry the down position as a per-particle Gaussian (see the module
            docstring) instead of sampling it.
        kernels: ``"numba"`` (default): the cycle runs in the compiled kernels of
            :mod:`companion.filter_kernels` (the terrain lookup too when ``terrain`` is a
            :class:`terrain.TerrainMap`; any other terrain is called through ``elevation``);
            ``"numpy"``: the numpy reference. Same equations and the same distribution; the random
            streams differ (the kernels' normals are drawn by their own ziggurat from the same generator,
            and with ``marginalise_down`` the overwritten down noise is not drawn), so the two paths give
            different clouds for one seed, each reproducible.
        threads: threads for the compiled kernels (:mod:`companion.kernel_threads`; 1, the default: all on the
            calling thread). The cloud is cut into the same chunks whatever the count, so the results do not
            depend on it; the normals and the resampling's ancestors stay on the calling thread.

    Attributes:
        time_s: time of the current cloud, s.
        n_resamples: number of resamplings so far.
        n_degenerate_updates: number of corrections skipped (see the module docstring).
        n_updates: number of corrections attempted (skipped ones included).
        predicted_reading: ``(ŷ, var)`` of the reading the predicted cloud expected at the last altimeter
            update (computed in the update's own pass over the cloud: no second terrain lookup).
    """

    def __init__(
        self,
        model: PlantModel,
        terrain: TerrainLike,
        n_particles: int,
        prior_mean,
        prior_std,
        rng: np.random.Generator,
        sigma_alt_m: float = SensorSpec.altimeter_sigma_m,
        resample_threshold: float = FilterSpec.resample_threshold,
        regularise: bool = FilterSpec.regularise,
        resampling: str = FilterSpec.resampling,
        time_s: float = 0.0,
        jitter_cap: float = FilterSpec.jitter_cap,
        n_acquisition: int | None = None,
        acquisition_radius_m: float = FilterSpec.acquisition_radius_m,
        acquisition_max_s: float = FilterSpec.acquisition_max_s,
        marginalise_down: bool = FilterSpec.marginalise_down,
        kernels: str = "numba",
        threads: int = FilterSpec.threads,
    ) -> None:
        if not isinstance(model, PlantModel):
            raise ParticleFilterError(f"model: expected a PlantModel (got {type(model).__name__})")
        if not callable(getattr(terrain, "elevation", None)):
            raise ParticleFilterError(f"terrain: needs an elevation(north, east) method (got {type(terrain).__name__})")
        if not _is_integer(n_particles) or n_particles < 1:
            raise ParticleFilterError(f"n_particles: expected an integer >= 1 (got {n_particles!r})")
        if not isinstance(rng, np.random.Generator):
            raise ParticleFilterError(f"rng: expected a numpy.random.Generator (got {type(rng).__name__})")
        mean = _as_vector(prior_mean, STATE_DIM, "prior_mean")
        std = _as_vector(prior_std, STATE_DIM, "prior_std")
        if np.any(std < 0.0):
            raise ParticleFilterError(f"prior_std: must be >= 0 (got {prior_std!r})")
        self.sigma_alt_m = _as_finite(sigma_alt_m, "sigma_alt_m")
        if self.sigma_alt_m <= 0.0:
            raise ParticleFilterError(f"sigma_alt_m: must be > 0 (got {sigma_alt_m!r})")
        self.resample_threshold = _as_finite(resample_threshold, "resample_threshold")
        if not 0.0 <= self.resample_threshold <= 1.0:
            raise ParticleFilterError(f"resample_threshold: must be in [0, 1] (got {resample_threshold!r})")
        if resampling not in RESAMPLING_SCHEMES:
            known = ", ".join(RESAMPLING_SCHEMES)
            raise ParticleFilterError(f"resampling: unknown scheme {resampling!r} (known: {known})")

        if kernels not in KERNELS:
            raise ParticleFilterError(f"kernels: expected one of {', '.join(KERNELS)} (got {kernels!r})")
        if n_acquisition is not None and (not _is_integer(n_acquisition) or n_acquisition < n_particles):
            raise ParticleFilterError(f"n_acquisition: expected an integer >= n_particles (got {n_acquisition!r})")
        self.model = model
        self.terrain = terrain
        self.altimeter = AltimeterModel(terrain, self.sigma_alt_m)
        self.rng = rng
        self.target_n_particles = int(n_particles)
        self.n_particles = int(n_acquisition or n_particles)
        self.acquisition_radius_m = _as_finite(acquisition_radius_m, "acquisition_radius_m")
        self.acquisition_max_s = _as_finite(acquisition_max_s, "acquisition_max_s")
        self.regularise = bool(regularise)
        self.marginalise_down = bool(marginalise_down)
        self._jitter_dim = 2 if self.marginalise_down else _JITTERED_DIM
        self.jitter_cap = _as_finite(jitter_cap, "jitter_cap")
        if self.jitter_cap <= 0.0:
            raise ParticleFilterError(f"jitter_cap: must be > 0 (got {jitter_cap!r})")
        self.resampling = resampling
        self._resample_scheme = RESAMPLING_SCHEMES[resampling]
        self.kernels = kernels
        self._compiled = kernels == "numba"
        try:
            self._chunked = KernelThreads(threads)
        except ValueError as exc:
            raise ParticleFilterError(str(exc)) from None
        self.threads = self._chunked.threads
        # The compiled path's map: the B-spline itself when the terrain is a TerrainMap, else None (then it
        # calls terrain.elevation between the prediction and the weighting kernels).
        self._spline = None
        if self._compiled and hasattr(terrain, "bspline_coefficients") and hasattr(terrain, "spacing_m"):
            self._spline = (np.ascontiguousarray(terrain.bspline_coefficients), grid_parameters(terrain))
        # Rows that get process noise in the compiled prediction: all, or all but d with the marginalised down.
        self._noise_rows = (np.array([0, 1, 3, 4, 5], dtype=np.int64) if self.marginalise_down
                            else np.arange(STATE_DIM, dtype=np.int64))
        # The last interval's prediction terms (A, B, G, down increment) and the last velocity covariance with its
        # Cholesky factor: the readings come at fixed rates, so both repeat (each cost ~50-100 µs per call).
        self._terms_for_dt: tuple | None = None
        self._velocity_noise: tuple[np.ndarray, np.ndarray] | None = None
        self.bandwidth = regularisation_bandwidth(self.n_particles, self._jitter_dim)
        self.time_s = _as_finite(time_s, "time_s")
        self._start_time_s = self.time_s
        self.n_resamples = 0
        self._last_resample_time = self.time_s
        self.n_degenerate_updates = 0
        self.n_updates = 0
        #: (ŷ, var): the reading the cloud predicted at the last altimeter update, before it
        #: (:func:`companion.observation_models.predicted_reading_moments`; NaN before the first, or with no
        #: particle on the map): what the health monitor compares the reading with
        self.predicted_reading: tuple[float, float] = (math.nan, math.nan)

        # The cloud is stored state-major, shape (6, N) C-contiguous, so that every per-component
        # operation runs over a contiguous row; ``particles`` is its (N, 6) transpose view.
        n = self.n_particles
        self._noise = np.empty((STATE_DIM, n))  # scratch: prediction noise
        self._workspace = (np.empty((STATE_DIM, n)), np.empty((STATE_DIM, n)))  # scratch: moments
        self._moment_cache: tuple | None = None  # (state, weights, mean, cov): _remember_moments
        self._draw_from(mean, std)
        self._posterior: Posterior | None = None

    def _draw_from(self, mean: np.ndarray, std: np.ndarray) -> None:
        """A fresh cloud ``x_l = mean + std ⊙ eps_l`` (one (6, N) draw from the filter's generator), uniform
        weights; with ``marginalise_down`` the down column holds ``m_l = mean_d`` and ``P = std_d²``.

        While no prediction has mixed the components, the cloud's velocity and its down position are
        i.i.d. Gaussian draws independent of everything else: the first velocity and altimeter readings
        are then assimilated exactly (``_first_velocity_update`` and ``_first_altitude_update``).
        """
        state = mean[:, None] + std[:, None] * self.rng.standard_normal((STATE_DIM, self.n_particles))
        self._down_var = 0.0  # P of the marginalised down position (0 when d is sampled)
        if self.marginalise_down:
            state[2] = mean[2]
            self._down_var = float(std[2]) ** 2
        self._state = _read_only(state)
        self._set_uniform_weights()
        self._prior_mean = mean
        self._prior_std = std
        self._velocity_from_prior = bool(np.all(std[3:] > 0.0))
        self._down_from_prior = bool(std[2] > 0.0) and not self.marginalise_down

    def close(self) -> None:
        """End the kernels' threads (with ``threads > 1``; idempotent). The filter still works on the calling thread."""
        self._chunked.close()

    # -- state -----------------------------------------------------------------------------------

    @property
    def particles(self) -> np.ndarray:
        """The cloud, shape (N, 6) (a column-major, read-only view)."""
        return self._state.T

    @property
    def weights(self) -> np.ndarray:
        """Normalised weights, shape (N,), read-only."""
        return self._weights

    @property
    def log_weights(self) -> np.ndarray:
        """Normalised log weights, shape (N,), read-only (``-inf`` for impossible particles)."""
        return self._log_weights

    def _resize(self, n: int) -> None:
        """Change the particle count (after the acquisition phase): scratch arrays and bandwidth."""
        self.n_particles = n
        self._noise = np.empty((STATE_DIM, n))
        self._workspace = (np.empty((STATE_DIM, n)), np.empty((STATE_DIM, n)))
        self.bandwidth = regularisation_bandwidth(n, self._jitter_dim)

    def state_dict(self) -> dict:
        """Everything that evolves during a flight, as arrays (for a checkpoint, :mod:`companion.restart`):
        the cloud (6, N), its log weights, the shared down variance, the time and the phase flags.
        The settings are not included: they come from the mission."""
        return {"state": np.asarray(self._state), "log_weights": np.asarray(self._log_weights),
                "down_var": np.asarray(self._down_var), "time_s": np.asarray(self.time_s),
                "start_time_s": np.asarray(self._start_time_s),
                "last_resample_time": np.asarray(self._last_resample_time),
                "velocity_from_prior": np.asarray(self._velocity_from_prior),
                "down_from_prior": np.asarray(self._down_from_prior),
                "prior_mean": np.asarray(self._prior_mean), "prior_std": np.asarray(self._prior_std)}

    def load_state_dict(self, state: dict) -> Posterior:
        """Restore what :meth:`state_dict` saved (the particle count may differ from the current one).
        Raises :class:`ParticleFilterError` if the arrays do not fit together or are not finite."""
        cloud = np.array(state["state"], dtype=float)
        log_w = np.array(state["log_weights"], dtype=float)
        if cloud.ndim != 2 or cloud.shape[0] != STATE_DIM or log_w.shape != (cloud.shape[1],):
            raise ParticleFilterError(f"state: expected (6, N) particles and N log weights "
                                      f"(got {cloud.shape}, {log_w.shape})")
        if not np.all(np.isfinite(cloud)) or not np.any(np.isfinite(log_w)):
            raise ParticleFilterError("state: particles must be finite and some weight positive")
        weights = np.exp(log_w - np.max(log_w))
        weights /= weights.sum()
        if cloud.shape[1] != self.n_particles:
            self._resize(cloud.shape[1])
        self._state = _read_only(np.ascontiguousarray(cloud))
        self._weights = _read_only(weights)
        with np.errstate(divide="ignore"):
            self._log_weights = _read_only(np.log(weights))
        self._down_var = float(state["down_var"])
        self.time_s = float(state["time_s"])
        self._start_time_s = float(state["start_time_s"])
        self._last_resample_time = float(state["last_resample_time"])
        self._velocity_from_prior = bool(state["velocity_from_prior"])
        self._down_from_prior = bool(state["down_from_prior"])
        self._prior_mean = np.array(state["prior_mean"], dtype=float)
        self._prior_std = np.array(state["prior_std"], dtype=float)
        self._posterior = None
        return self.posterior()

    def _set_uniform_weights(self) -> None:
        n = self.n_particles
        self._weights = _read_only(np.full(n, 1.0 / n))
        self._log_weights = _read_only(np.full(n, -math.log(n)))

    def posterior(self) -> Posterior:
        """The current belief; the same object the last correction returned if nothing moved since."""
        if self._posterior is None:
            self._posterior = self._summarise(resampled=False, ess=effective_sample_size(self._weights))
        return self._posterior

    def reinitialise(self, time_s: float, mean, std) -> Posterior:
        """Replace the cloud by N fresh draws from ``N(mean, diag(std²))`` at ``time_s`` (recovery of a lost filter).

        ``x_l = mean + std ⊙ eps_l``, ``eps_l ~ N(0, I_6)``, one (6, N) standard normal draw from the
        filter's own generator, exactly as ``__init__`` draws the prior (so a given generator state
        gives the same cloud as a new filter with this prior); weights ``1/N``. With
        ``marginalise_down`` the down column holds the mean ``m_l = mean_d`` of every particle and the
        shared variance is ``P = std_d²``, as for the prior. The velocity and down components are
        then independent Gaussian draws again, so, as after ``__init__``, readings at ``time_s``
        itself (before any prediction) are assimilated in closed form against ``(mean, std)``
        (``_first_velocity_update``, ``_first_altitude_update``).

        Kept: the particle count N (the current one: the acquisition phase is not restarted, and one
        still in progress goes on with its original clock), the settings and the counters
        (``n_updates``, ``n_resamples``, ``n_degenerate_updates`` count over the whole flight). The
        jitter cap's clock restarts at ``time_s``, as at the prior's time.

        Args:
            time_s: time of the new cloud, s (>= the filter's time).
            mean: shape (6,), e.g. from :func:`companion.filter_health.recovery_distribution`.
            std: shape (6,), standard deviations (>= 0).

        Returns:
            the new :class:`Posterior` (uniform weights, ESS = N, ``resampled`` False).

        Raises:
            ParticleFilterError: ``time_s`` before the filter's time, or a bad ``mean`` or ``std``.
        """
        to_time = _as_finite(time_s, "time_s")
        if to_time < self.time_s:
            raise ParticleFilterError(f"time_s: {to_time} s is before the filter's time {self.time_s} s")
        mean = _as_vector(mean, STATE_DIM, "mean")
        std = _as_vector(std, STATE_DIM, "std")
        if np.any(std < 0.0):
            raise ParticleFilterError(f"std: must be >= 0 (got {std!r})")
        n = self.n_particles
        self._draw_from(mean, std)
        self.time_s = to_time
        self._last_resample_time = to_time
        self._posterior = self._summarise(resampled=False, ess=float(n))
        logger.info("t=%.3f s: cloud reinitialised (%d particles, std %s)", to_time, n,
                    np.array2string(std, precision=3))
        return self._posterior

    def _moments(self) -> tuple[np.ndarray, np.ndarray]:
        """Weighted mean (6,) and covariance (6, 6) of the cloud (the kernel or the numpy reference)."""
        if self._compiled:
            return self._compiled_moments(self._weights)
        return weighted_mean_and_covariance(self.particles, self._weights, self._workspace)

    def _compiled_moments(self, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of the cloud under ``weights`` by :func:`companion.filter_kernels.weighted_moments`,
        unless they are kept for this (cloud, weights) pair already; kept for the next call."""
        cached = self._moment_cache
        if cached is not None and cached[0] is self._state and cached[1] is weights:
            return cached[2], cached[3]
        mean, cov = np.empty(STATE_DIM), np.empty((STATE_DIM, STATE_DIM))
        filter_kernels.weighted_moments(self._state, weights, mean, cov)
        self._remember_moments(self._state, weights, mean, cov)
        return mean, cov

    def _predicted_mean(self, transition: np.ndarray, drift: np.ndarray) -> np.ndarray:
        """``A m + B u`` from the moments of the current cloud if they are known (the shift of
        :func:`companion.filter_kernels.normalise_and_moments`: any point inside the cloud will do), else the first
        particle."""
        cached = self._moment_cache
        if cached is not None and cached[0] is self._state:
            return transition @ cached[2] + drift
        return np.ascontiguousarray(self._state[:, 0])

    def _remember_moments(self, state: np.ndarray, weights: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> None:
        """Keep the moments of the (published, never modified) ``state`` under ``weights``, keyed by the two
        arrays themselves: a later :meth:`_moments` of the same pair (the summary after an altimeter
        correction, then the velocity update's gain at the same time stamp) does not recompute them.
        The arrays are made read-only (the published mean and covariance are these objects)."""
        self._moment_cache = (state, weights, _read_only(mean), _read_only(cov))

    def _summarise(self, resampled: bool, ess: float) -> Posterior:
        mean, cov = self._moments()
        if self._down_var:
            cov = np.array(cov)
            cov[2, 2] += self._down_var
        return Posterior(
            time_s=self.time_s,
            mean=_read_only(mean),
            cov=_read_only(cov),
            ess=float(ess),
            n_particles=self.n_particles,
            resampled=resampled,
            particles=self.particles,
            weights=self._weights,
        )

    # -- prediction ------------------------------------------------------------------------------

    def predict(self, to_time_s: float, u_ned) -> None:
        """Propagate every particle from ``time_s`` to ``to_time_s`` under the held control ``u_ned`` (3,).

        ``x_l <- A(dt) x_l + B(dt) u + xi_l`` with ``xi_l ~ N(0, Q(dt))``, ``dt = to_time_s - time_s``.
        ``dt = 0`` is a no-op (no random draw); ``dt < 0`` raises :class:`ParticleFilterError`.
        """
        to_time = _as_finite(to_time_s, "to_time_s")
        u = _as_vector(u_ned, CONTROL_DIM, "u_ned")
        dt = to_time - self.time_s
        if dt < 0.0:
            raise ParticleFilterError(f"to_time_s: {to_time} s is before the filter's time {self.time_s} s")
        if dt == 0.0:
            return
        self._velocity_from_prior = False
        self._down_from_prior = False
        if self._compiled:
            self._state = _read_only(self._predict_compiled(dt, u))
            self.time_s = to_time
            self._posterior = None
            return
        transition, control = self.model.transition(dt)
        process_cov = self.model.process_noise_cov(dt)
        noise_factor = psd_factor(process_cov)
        self.rng.standard_normal(out=self._noise)
        predicted = transition @ self._state  # (6, N), a new array: published snapshots stay valid
        scaled_noise = np.matmul(noise_factor, self._noise, out=self._workspace[0])
        if self.marginalise_down:  # the down mean moves by E[w_d | w_vd]; P grows by Var[w_d | w_vd]
            q_dd, q_dv, q_vv = process_cov[2, 2], process_cov[2, 5], process_cov[5, 5]
            ratio = q_dv / q_vv if q_vv > 0.0 else 0.0
            np.multiply(scaled_noise[5], ratio, out=scaled_noise[2])
            self._down_var += max(q_dd - ratio * q_dv, 0.0)
        predicted += scaled_noise
        predicted += (control @ u)[:, None]
        self._state = _read_only(predicted)
        self.time_s = to_time
        self._posterior = None

    def _prediction_terms(self, dt: float, u: np.ndarray, draw: bool = True) -> tuple:
        """The compiled prediction's inputs over ``dt > 0``: ``A``, ``B u``, the noise map ``G``
        (:func:`companion.filter_kernels.noise_map`: ``L Lᵀ = Q`` on the noise rows and, with the marginalised down,
        the down mean's ``Q_dv/Q_vv`` row), the standard normals (rows, N) (with ``draw`` False an empty
        (rows, 0): the kernel draws them), and the increment ``Q_dd - Q_dv²/Q_vv`` of the shared down variance (0
        without it). All but ``B u`` and the normals depend on ``dt`` alone: they are computed for ``dt`` rounded to
        the nanosecond and kept for the next call with the same rounded interval
        (:func:`companion.plant_model.kept_interval`)."""
        rows = self._noise_rows
        dt = kept_interval(dt)
        if self._terms_for_dt is None or self._terms_for_dt[0] != dt:
            transition, control = self.model.transition(dt)
            process_cov = self.model.process_noise_cov(dt)
            factor = psd_factor(process_cov[np.ix_(rows, rows)])
            ratio, down_increment = 0.0, 0.0
            if self.marginalise_down:
                q_dd, q_dv, q_vv = process_cov[2, 2], process_cov[2, 5], process_cov[5, 5]
                ratio = q_dv / q_vv if q_vv > 0.0 else 0.0
                down_increment = max(q_dd - ratio * q_dv, 0.0)
            self._terms_for_dt = (dt, np.ascontiguousarray(transition), control,
                                  filter_kernels.noise_map(factor, rows, ratio), down_increment)
        _, transition, control, noise_map, down_increment = self._terms_for_dt
        normals = np.empty((rows.size, self.n_particles if draw else 0))
        if draw:
            standard_normals(self.rng, normals)
        return transition, np.ascontiguousarray(control @ u), noise_map, normals, down_increment

    def _predict_compiled(self, dt: float, u: np.ndarray) -> np.ndarray:
        """The prediction by :func:`companion.filter_kernels.predict` into a new (6, N) array (the shared down
        variance grows as in :meth:`predict`)."""
        transition, drift, noise_map, normals, increment = self._prediction_terms(dt, u)
        out = np.empty((STATE_DIM, self.n_particles))
        filter_kernels.predict(self._state, transition, drift, noise_map, normals, out)
        self._down_var += increment
        return out

    def _update_altitude_compiled(self, time_s: float, reading: float, sigma: float, u_ned) -> Posterior:
        """:meth:`update_altitude` by the compiled kernels: prediction, terrain lookup, log weights and their
        maximum in one pass (:func:`companion.filter_kernels.predict_and_weigh_altitude`), then the
        normalisation and ESS (:func:`companion.filter_kernels.normalise`); the same degenerate-update rule."""
        to_time = _as_finite(time_s, "time_s")
        u = _as_vector(u_ned, CONTROL_DIM, "u_ned")
        dt = to_time - self.time_s
        if dt < 0.0:
            raise ParticleFilterError(f"to_time_s: {to_time} s is before the filter's time {self.time_s} s")
        n = self.n_particles
        out = np.empty((STATE_DIM, n))
        candidate, means = np.empty(n), np.empty(n)
        marginal = self.marginalise_down
        # The fused kernel draws its normals itself from the generator's lent stream when it runs on one thread
        # (companion.kernel_normals; the same normals as drawn beforehand, which threads need).
        in_kernel = dt > 0.0 and self._spline is not None and self.threads == 1 and lendable(self.rng)
        if dt > 0.0:
            transition, drift, noise_map, normals, increment = self._prediction_terms(dt, u, draw=not in_kernel)
            self._velocity_from_prior = False
            self._down_from_prior = False
        else:  # no prediction: A = I, B u = 0, G = 0 reproduce the cloud exactly
            transition, drift, increment = np.eye(STATE_DIM), np.zeros(STATE_DIM), 0.0
            noise_map, normals = np.zeros((STATE_DIM, 1)), np.zeros((1, n))
        predicted_var = self._down_var + increment
        shift = self._predicted_mean(transition, drift)
        sums = np.empty(3)
        if self._spline is not None:
            with BorrowedStream(self.rng, lend=in_kernel) as stream:
                peak = self._chunked.predict_and_weigh_altitude(
                    self._state, transition, drift, noise_map, normals, self._spline[0], self._spline[1], reading,
                    sigma, predicted_var, marginal, self._log_weights, self._weights, out, candidate, means, sums,
                    filter_kernels.NO_STREAM if stream is None else stream)
        else:
            filter_kernels.predict(self._state, transition, drift, noise_map, normals, out)
            heights = np.ascontiguousarray(self.altimeter.terrain_height(out[0], out[1]))
            peak = filter_kernels.weigh_altitude(out, heights, reading, sigma, predicted_var, marginal,
                                                 self._log_weights, self._weights, candidate, means, sums)
        self.predicted_reading = predicted_reading_moments(reading, sums, predicted_var if marginal else 0.0)
        self.time_s = to_time
        self._down_var = predicted_var
        self.n_updates += 1
        if not peak >= LOG_WEIGHT_UNDERFLOW:  # the prediction stands (the down means without the Kalman step)
            self._state = _read_only(out)
            return self._skip_update("altitude", peak)
        if marginal:
            out[2] = means
            self._down_var = predicted_var * sigma * sigma / (predicted_var + sigma * sigma)
        self._state = _read_only(out)
        weights, log_weights = np.empty(n), np.empty(n)
        mean, cov = np.empty(STATE_DIM), np.empty((STATE_DIM, STATE_DIM))
        ess = self._chunked.normalise_and_moments(candidate, peak, out, shift, weights, log_weights, mean, cov)
        _read_only(weights)
        self._remember_moments(self._state, weights, mean, cov)
        return self._accept(weights, log_weights, ess)

    # -- corrections -----------------------------------------------------------------------------

    def update_altitude(
        self, time_s: float, height_above_terrain_m: float, u_ned, sigma_m: float | None = None
    ) -> Posterior:
        """Predict to ``time_s``, then correct with a radar-altimeter reading.

        ``log w_l += -1/2 (r_l / sigma)²``, ``r_l = y - (-d_l - h_m(n_l, e_l))``; particles off the map
        get ``-inf``. Then resample if ``ESS < threshold · N`` and regularise.

        Args:
            time_s: time of the reading, s (>= the filter's time).
            height_above_terrain_m: the reading ``y``, m.
            u_ned: control held since the filter's time, shape (3,), m/s².
            sigma_m: noise standard deviation of this reading (> 0); ``sigma_alt_m`` if None.
        """
        reading = _as_finite(height_above_terrain_m, "height_above_terrain_m")
        sigma = self.sigma_alt_m if sigma_m is None else _as_finite(sigma_m, "sigma_m")
        if sigma <= 0.0:
            raise ParticleFilterError(f"sigma_m: must be > 0 (got {sigma_m!r})")
        if self._compiled and not (self._down_from_prior and time_s == self.time_s):
            return self._update_altitude_compiled(time_s, reading, sigma, u_ned)
        self.predict(time_s, u_ned)
        before = (self._state, self._down_var, self.n_degenerate_updates)
        state = self._state
        heights = self.altimeter.terrain_height(state[0], state[1])  # h_m(n_l, e_l), once per reading
        if self.marginalise_down:
            down, down_var = state[2], self._down_var
            log_likelihood = self._marginal_altitude_update(reading, sigma, heights)
        elif self._down_from_prior:
            down, down_var = float(self._prior_mean[2]), float(self._prior_std[2]) ** 2
            log_likelihood = self._first_altitude_update(reading, sigma, heights)
        else:
            down, down_var = state[2], 0.0
            log_likelihood = self.altimeter.log_likelihood(reading, state[0], state[1], state[2], sigma, heights)
        self.predicted_reading = predicted_reading_moments(
            reading, altimeter_residual_sums(reading + down + heights, self._weights), down_var)
        log_likelihood[np.isnan(log_likelihood)] = -np.inf  # off the map: cannot explain the reading
        posterior = self._correct(log_likelihood, "altitude")
        if self.marginalise_down and self.n_degenerate_updates > before[2]:
            # A skipped update must leave the prediction as it stands: undo the down Kalman step too.
            self._state, self._down_var = before[0], before[1]
            self._posterior = posterior = self._summarise(resampled=False, ess=effective_sample_size(self._weights))
        return posterior

    def _marginal_altitude_update(self, reading: float, sigma: float, heights: np.ndarray) -> np.ndarray:
        """Kalman update of every particle's down mean ``m_l`` and of the shared ``P``
        (:meth:`AltimeterModel.marginal_update`, on the terrain ``heights`` under the particles); returns the log
        predictive likelihood (NaN off the map)."""
        log_likelihood, means, self._down_var = self.altimeter.marginal_update(
            reading, self._state[0], self._state[1], self._state[2], self._down_var, sigma, heights)
        state = np.array(self._state)
        state[2] = means
        self._state = _read_only(state)
        return log_likelihood

    def update_velocity(self, time_s: float, v_ned, cov, u_ned) -> Posterior:
        """Predict to ``time_s``, then correct with a velocity reading ``v_ned`` (3,) of covariance ``cov`` (3, 3)
        (symmetric positive definite) by moving the particles' velocities (:meth:`_ensemble_velocity_update`)."""
        reading = _as_vector(v_ned, 3, "v_ned")
        covariance = np.asarray(cov, dtype=float)
        known = self._velocity_noise
        if known is not None and covariance.shape == (3, 3) and np.array_equal(covariance, known[0]):
            covariance, cholesky = known  # the sensor's covariance of the previous reading, checked then
        else:
            if covariance.shape != (3, 3) or not np.all(np.isfinite(covariance)):
                raise ParticleFilterError(f"cov: expected a finite (3, 3) matrix (got {cov!r})")
            if not np.allclose(covariance, covariance.T, rtol=1e-6, atol=0.0):
                raise ParticleFilterError("cov: must be symmetric")
            try:
                cholesky = np.linalg.cholesky(0.5 * (covariance + covariance.T))
            except np.linalg.LinAlgError:
                raise ParticleFilterError("cov: must be positive definite") from None
            covariance = covariance.copy()
            self._velocity_noise = (covariance, cholesky)
        self.predict(time_s, u_ned)
        if self._velocity_from_prior:
            return self._first_velocity_update(reading, covariance)
        return self._ensemble_velocity_update(reading, covariance, cholesky)

    def _ensemble_velocity_update(self, reading: np.ndarray, covariance: np.ndarray,
                                  noise_factor: np.ndarray) -> Posterior:
        """Velocity reading assimilated by moving the particles (ensemble Kalman update), not by weights.

        The velocity sensor is linear and Gaussian, ``y = H x + eps``, ``H = [0 I₃]``,
        ``eps ~ N(0, R)``. With the weighted cloud's covariance ``P`` (6, 6):

        ``K = P Hᵀ (H P Hᵀ + R)^-1``,  ``x_l <- x_l + K (y + eps_l - H x_l)``,  ``eps_l ~ N(0, R)``

        (stochastic EnKF with perturbed observations; weights unchanged). For a Gaussian cloud
        this gives the Kalman posterior in distribution; positions move only through their
        correlation with velocity. Reweighting instead would, at 10 Hz with a 0.1 m/s sensor,
        halve the ESS every few readings and force a resampling each time, and the resulting
        drift collapses the horizontal cloud even over flat ground where nothing is learnt about
        position (measured: a 300 m cloud fell to a 25 m one over the flat detour plateau in 60 s,
        600 m from the truth). The hybrid of Frei and Künsch (2013, "Bridging the ensemble Kalman
        and particle filters") uses the same idea for the linear part of the observation.

        Only the velocity rows of ``K`` are applied (covariance localisation): the position rows
        ``P_pv (P_vv + R)^-1`` come from a *sample* cross-covariance whose noise, ``~ σ_p σ_v / sqrt(N)``,
        is as large as its true value here (velocities measured to 0.1 m/s, positions spread over
        hundreds of metres), and moved the whole cloud by a few metres per reading at random: measured
        on the detour plateau over 30 runs, the horizontal RMSE of ``lq`` grew from the prior's 424 m to
        521 m in 300 s over flat ground, where no reading says anything about horizontal position (the
        full update was ``velocity_update = "ensemble"``, the reweighting ``"weights"``; both removed).
        """
        weights = self._weights
        mean, cov = self._moments()
        gain = cov[:, 3:] @ np.linalg.inv(cov[3:, 3:] + covariance)  # (6, 3); its velocity rows are applied
        previous = self._posterior  # the weights do not move: the ESS of the posterior before, if it is of them
        ess = previous.ess if previous is not None and previous.weights is weights else effective_sample_size(weights)
        if self._compiled:
            # The kernel draws its normals from the lent stream on one thread (as the altimeter update), and sums the
            # updated cloud's moments in the same pass, about the mean before the update (inside the cloud).
            in_kernel = self.threads == 1 and lendable(self.rng)
            normals = np.empty((3, 0 if in_kernel else self.n_particles))
            if not in_kernel:
                standard_normals(self.rng, normals)
            out = np.empty((STATE_DIM, self.n_particles))
            with BorrowedStream(self.rng, lend=in_kernel) as stream:
                sums = self._chunked.velocity_update(
                    self._state, np.ascontiguousarray(gain[3:]), reading, np.ascontiguousarray(noise_factor), normals,
                    out, filter_kernels.NO_STREAM if stream is None else stream, weights, mean)
            self._state = _read_only(out)
            new_mean, new_cov = np.empty(STATE_DIM), np.empty((STATE_DIM, STATE_DIM))
            filter_kernels.moments_from_sums(sums, sums[27], mean, new_mean, new_cov)
            self._remember_moments(self._state, weights, new_mean, new_cov)
            self.n_updates += 1
            self._posterior = self._summarise(resampled=False, ess=ess)
            return self._posterior
        perturbation = noise_factor @ self.rng.standard_normal((3, self.n_particles))
        innovation = reading[:, None] + perturbation - self._state[3:]
        state = np.array(self._state)
        state[3:] += gain[3:] @ innovation
        self._state = _read_only(state)
        self.n_updates += 1
        self._posterior = self._summarise(resampled=False, ess=ess)
        return self._posterior

    def _first_velocity_update(self, reading: np.ndarray, covariance: np.ndarray) -> Posterior:
        """Exact assimilation of the first velocity reading while velocities are still prior draws.

        The prior velocity ``v ~ N(m, P0)`` is independent of the rest of the state, and the
        reading ``y = v + eps``, ``eps ~ N(0, R)``, is linear-Gaussian, so the posterior of ``v`` is
        ``N(mu, S)``, ``S = (P0^-1 + R^-1)^-1``, ``mu = S (P0^-1 m + R^-1 y)``, the same for every
        particle, and the marginal likelihood ``N(y; m, P0 + R)`` is a constant: the weights do not
        change and each particle's velocity is drawn afresh from ``N(mu, S)`` (the optimal
        importance distribution). A plain reweighting would instead keep only the ~0.1 % of
        particles whose prior velocity happens to fit, and with them ~0.1 % of the positions.
        """
        prior_precision = np.diag(1.0 / self._prior_std[3:] ** 2)
        measurement_precision = np.linalg.inv(0.5 * (covariance + covariance.T))
        posterior_cov = np.linalg.inv(prior_precision + measurement_precision)
        posterior_mean = posterior_cov @ (prior_precision @ self._prior_mean[3:] + measurement_precision @ reading)
        state = np.array(self._state)
        draws = self.rng.standard_normal((3, self.n_particles))
        state[3:] = posterior_mean[:, None] + psd_factor(0.5 * (posterior_cov + posterior_cov.T)) @ draws
        self._state = _read_only(state)
        self._velocity_from_prior = False
        self.n_updates += 1
        self._posterior = self._summarise(resampled=False, ess=effective_sample_size(self._weights))
        return self._posterior

    def _first_altitude_update(self, reading: float, sigma: float, heights: np.ndarray) -> np.ndarray:
        """Exact assimilation of the first altimeter reading in ``d`` while ``d`` is still a prior draw.

        For a particle at ``(n_l, e_l)`` the reading is ``y = -d - h_m(n_l, e_l) + eps``, linear in
        ``d ~ N(m_d, s_d²)`` (independent of the horizontal position in the prior). So ``d`` is
        marginalised exactly: the particle's weight is multiplied by the predictive likelihood
        ``N(y; -m_d - h_l, s_d² + sigma²)`` and its ``d`` is drawn from the conditional posterior
        ``N(mu_l, s²)``, ``s² = (1/s_d² + 1/sigma²)^-1``, ``mu_l = s² (m_d/s_d² - (y + h_l)/sigma²)``.
        Returns the log predictive likelihood (N,) (``-inf`` off the map).
        """
        m_d, s_d = float(self._prior_mean[2]), float(self._prior_std[2])
        terrain_height = heights  # h_l under the particles
        predictive_var = s_d * s_d + sigma * sigma
        residual = reading - (-m_d - terrain_height)
        log_likelihood = -0.5 * residual * residual / predictive_var
        log_likelihood[np.isnan(log_likelihood)] = -np.inf
        post_var = 1.0 / (1.0 / (s_d * s_d) + 1.0 / (sigma * sigma))
        post_mean = post_var * (m_d / (s_d * s_d) - (reading + terrain_height) / (sigma * sigma))
        post_mean = np.where(np.isfinite(post_mean), post_mean, self._state[2])
        state = np.array(self._state)
        state[2] = post_mean + math.sqrt(post_var) * self.rng.standard_normal(self.n_particles)
        self._state = _read_only(state)
        self._down_from_prior = False
        return log_likelihood

    def _correct(self, log_likelihood: np.ndarray, label: str) -> Posterior:
        """Reweight by ``log_likelihood`` (N,), resample and regularise if needed, summarise."""
        self.n_updates += 1
        candidate = self._log_weights + log_likelihood
        peak = float(np.max(candidate))
        if not peak >= LOG_WEIGHT_UNDERFLOW:
            return self._skip_update(label, peak)
        weights, log_weights = normalise_log_weights(candidate)
        return self._accept(weights, log_weights, effective_sample_size(weights))

    def _skip_update(self, label: str, peak: float) -> Posterior:
        """A degenerate correction (module docstring): count it, warn, keep the previous weights."""
        self.n_degenerate_updates += 1
        reason = "every particle is off the map" if peak == -np.inf else "the reading is far from every particle"
        logger.warning(
            "%s update at t=%.3f s skipped (%s); keeping the previous weights (%d skipped so far)",
            label,
            self.time_s,
            reason,
            self.n_degenerate_updates,
        )
        self._posterior = self._summarise(resampled=False, ess=effective_sample_size(self._weights))
        return self._posterior

    def _accept(self, weights: np.ndarray, log_weights: np.ndarray, ess: float) -> Posterior:
        """New normalised weights with their ESS: resample if ``ESS < threshold · N``, else keep them; summarise."""
        resampled = ess < self.resample_threshold * self.n_particles
        if resampled:
            self._resample(weights)
        else:
            self._weights = _read_only(weights)
            self._log_weights = _read_only(log_weights)
        self._posterior = self._summarise(resampled=resampled, ess=ess)
        return self._posterior

    def _resample(self, weights: np.ndarray) -> None:
        """Draw N ancestors from ``weights``, reset to uniform weights, jitter positions if regularising."""
        n_out = self.n_particles
        acquiring = self.n_particles > self.target_n_particles
        if self.regularise or acquiring:
            jd = self._jitter_dim
            workspace = (self._workspace[0][:jd], self._workspace[1][:jd])
            if self._compiled:
                position_cov = self._compiled_moments(weights)[1][:jd, :jd]
            else:
                _, position_cov = weighted_mean_and_covariance(self.particles[:, :jd], weights, workspace)
        if acquiring:
            spread = math.sqrt(max(float(np.max(np.linalg.eigvalsh(position_cov[:2, :2]))), 0.0))
            if spread < self.acquisition_radius_m or self.time_s - self._start_time_s >= self.acquisition_max_s:
                n_out = self.target_n_particles
                logger.info("t=%.1f s: acquisition over (horizontal spread %.1f m), %d -> %d particles",
                            self.time_s, spread, self.n_particles, n_out)
        if self.regularise:
            elapsed = self.time_s - self._last_resample_time
            cap = self.jitter_cap * self.model.process_noise_cov(elapsed)[0, 0]
            kernel_factor = psd_factor(capped_kernel_covariance(position_cov, self.bandwidth, cap))
        if self._compiled:
            self._resample_compiled(weights, n_out, kernel_factor if self.regularise else None)
            return
        ancestors = self._resample_scheme(weights, self.rng, n_out)
        resampled = np.take(self._state, ancestors, axis=1)  # (6, N)
        if n_out != self.n_particles:
            self._resize(n_out)
        if self.regularise:
            jitter = self.rng.standard_normal((self._jitter_dim, self.n_particles))
            resampled[:self._jitter_dim] += kernel_factor @ jitter
        self._state = _read_only(resampled)
        self._set_uniform_weights()
        self._last_resample_time = self.time_s
        self.n_resamples += 1
        logger.debug("t=%.3f s: resampled (%d so far)", self.time_s, self.n_resamples)

    def _resample_compiled(self, weights: np.ndarray, n_out: int, kernel_factor: np.ndarray | None) -> None:
        """The end of :meth:`_resample` by the kernels: systematic ancestors
        (:func:`companion.filter_kernels.systematic_ancestors`, one ``rng.random()`` as the numpy scheme; the other
        schemes by :mod:`companion.resampling`), then the gather and the jitter in one pass."""
        if self.resampling == "systematic":
            ancestors = np.empty(n_out, dtype=np.int64)
            filter_kernels.systematic_ancestors(weights, self.rng.random(), ancestors)
        else:
            ancestors = np.ascontiguousarray(self._resample_scheme(weights, self.rng, n_out), dtype=np.int64)
        if n_out != self.n_particles:
            self._resize(n_out)
        jd = self._jitter_dim if kernel_factor is not None else 0
        normals = standard_normals(self.rng, np.empty((jd, n_out)))
        factor = np.ascontiguousarray(kernel_factor) if kernel_factor is not None else np.eye(1)
        resampled = np.empty((STATE_DIM, n_out))
        self._chunked.gather_and_jitter(self._state, ancestors, factor, normals, resampled)
        self._state = _read_only(resampled)
        self._set_uniform_weights()
        self._last_resample_time = self.time_s
        self.n_resamples += 1
        logger.debug("t=%.3f s: resampled (%d so far)", self.time_s, self.n_resamples)
