"""Particle-filter health: is the filter lost, and from what cloud to start again.

Small pieces, each usable alone:

- :func:`predicted_height_moments` (:func:`posterior_height_moments`) and :func:`altimeter_nis`: the
  altimeter's normalised innovation squared against the *predicted* cloud (before the reading
  corrects it);
- :class:`FilterHealthMonitor`: fed once per altimeter update, returns a :class:`HealthVerdict`
  when the filter should be declared lost;
- :func:`widened_distribution` and :func:`recovery_distribution`: the Gaussian to redraw the cloud
  from, for :meth:`companion.particle_filter.ParticleFilter.reinitialise`.

Innovation. A particle's predicted height above the terrain is ``h_l = -d_l - h_m(n_l, e_l)``
(NaN off the map). Over the particles with a finite ``h_l`` (weights renormalised over them):

.. math::

    \\hat y = \\sum_l w_l h_l, \\qquad
    \\operatorname{var}_{\\hat y} = P_d + \\sum_l w_l (h_l - \\hat y)^2, \\qquad
    \\mathrm{NIS} = \\frac{(y - \\hat y)^2}{\\operatorname{var}_{\\hat y} + \\sigma^2},

with ``P_d`` the shared variance of the down position when it is marginalised (0 when ``d`` is
sampled). For a consistent filter ``E[NIS] = 1`` whatever the shape of the predicted distribution
(and NIS is chi²(1) when it is Gaussian).

Lost (:class:`FilterHealthMonitor`), any of, in measurement time (the readings' time stamps):

(a) **degenerate** updates (the filter skipped the correction: every weight underflowed or the whole
    cloud is off the map, ``ParticleFilter.n_degenerate_updates`` grew) on every reading for at
    least ``degenerate_s`` (3 s);
(b) **ESS collapse**: ``ESS / N < ess_floor`` (0.002, ~10 particles of 5000) on every reading for at
    least ``ess_collapse_s`` (5 s); a degenerate update counts as collapsed;
(c) **inconsistent innovations**: the mean of ``min(NIS, nis_clip)`` over the readings of the last
    ``nis_window_s`` (10 s) is above ``nis_threshold`` (4), once the monitor has watched a whole
    window (since it was made, or since its cool-down ended). For a consistent filter the mean is
    about 1; over 100 independent readings (10 s at 10 Hz) its standard deviation is
    ``sqrt(2/100) ≈ 0.14``, so 4 is 21 standard deviations out (even if the 100 readings were one
    chi²(1) draw, fully correlated, it would be above 4 with probability 4.6 % only). Each NIS is
    clipped at ``nis_clip`` (25, a 5-sigma reading) so that one outlier cannot carry the mean:
    from a mean of 1 it takes 13 clipped readings within a window (1.3 s at 10 Hz) to reach 4.

How well these criteria separate healthy from lost filters, measured on flights: docs/notes/filter-health.md.

On a verdict the monitor forgets everything it has seen and gives no verdict, and gathers no
evidence, for ``cooldown_s`` (10 s) of measurement time: the reinitialised cloud is expected to
have a low ESS while it converges again.

Mission keys (``[filter]``; each is ``health_`` + a :class:`HealthSettings` field,
:meth:`HealthSettings.mission_keys`): ``health_degenerate_s``, ``health_ess_floor``,
``health_ess_collapse_s``, ``health_nis_window_s``, ``health_nis_threshold``, ``health_nis_clip``,
``health_cooldown_s``, ``health_widen_factor``.

The sequence around each altimeter reading (the update, which also gives the predicted cloud's ``ŷ`` and
``var`` from its own pass, ``ParticleFilter.predicted_reading``; ``observe``; and on a verdict ``reinitialise``
from :func:`recovery_distribution`) is :meth:`dualnav.companion.estimator.Estimator._update_altitude`'s.
:func:`predicted_height_moments` computes the same two numbers from a cloud and a map (a second terrain lookup),
for a cloud seen from outside the filter.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import numbers
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = [
    "FilterHealthError",
    "HealthSettings",
    "HealthVerdict",
    "FilterHealthMonitor",
    "widened_distribution",
    "recovery_distribution",
    "terrain_relief_std",
    "predicted_height_moments",
    "posterior_height_moments",
    "altimeter_nis",
]

logger = logging.getLogger(__name__)

#: Tolerance on measurement-time durations, s: ``0.1 * 30`` is ``2.9999999999999996``.
_TIME_TOLERANCE_S = 1e-6


class FilterHealthError(ValueError):
    """A bad setting or input given to the health functions; the message names it."""


def _is_real(value: object) -> bool:
    """A ``numbers.Real`` (int, float, numpy's numbers). These two take an object: mypy does not know that int and
    float are ``numbers`` ABCs (registered at run time), and on a value annotated ``int`` or ``float`` it takes the
    isinstance to be always false and everything after it to be unreachable."""
    return isinstance(value, numbers.Real)


def _is_integer(value: object) -> bool:
    """An integer, not a bool (a ``numbers.Integral``: int, numpy's integers)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _finite(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise FilterHealthError(f"{name}: expected a finite number (got {value!r})")
    return float(value)


# ----------------------------------------------------------------------------------------------
# Pure functions
# ----------------------------------------------------------------------------------------------


def widened_distribution(mean, cov, prior_std, factor: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """The Gaussian to redraw a lost cloud from: the posterior mean, standard deviations widened.

    ``sigma_i = max(k sqrt(P_ii), sigma0_i)`` per component, ``k = factor``, ``P`` the posterior
    covariance and ``sigma0`` the prior's standard deviations: at least as wide as the prior, and
    ``k`` times the posterior where the posterior is wider (a filter that spread out while lost).

    Args:
        mean: posterior mean, shape (d,).
        cov: posterior covariance, shape (d, d) (only its diagonal is used; small negative
            rounding on it counts as 0).
        prior_std: shape (d,), >= 0.
        factor: ``k`` >= 0.

    Returns:
        ``(mean, std)``, new arrays of shape (d,).
    """
    mean = np.array(mean, dtype=float)
    cov = np.asarray(cov, dtype=float)
    prior_std = np.asarray(prior_std, dtype=float)
    k = _finite(factor, "factor")
    d = mean.shape[0] if mean.ndim == 1 else -1
    if mean.ndim != 1 or cov.shape != (d, d) or prior_std.shape != (d,):
        raise FilterHealthError(f"widened_distribution: expected mean (d,), cov (d, d), prior_std (d,) "
                                f"(got {mean.shape}, {cov.shape}, {prior_std.shape})")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov)) and np.all(np.isfinite(prior_std))):
        raise FilterHealthError("widened_distribution: mean, cov and prior_std must be finite")
    if k < 0.0 or np.any(prior_std < 0.0):
        raise FilterHealthError(f"widened_distribution: factor and prior_std must be >= 0 "
                                f"(got {factor!r}, {prior_std})")
    posterior_std = np.sqrt(np.maximum(np.diagonal(cov), 0.0))
    return mean, np.maximum(k * posterior_std, prior_std)


def terrain_relief_std(terrain, mean, std, n_sigma: float = 2.0, n_grid: int = 21) -> float:
    """Standard deviation of the terrain elevation over the box ``mean ± n_sigma std`` (north, east).

    The elevation on an ``n_grid`` x ``n_grid`` grid over ``|n - mean_n| <= n_sigma std_n``,
    ``|e - mean_e| <= n_sigma std_e``; points off the map are left out; 0 when none is on it.

    Args:
        terrain: ``elevation(north, east)``, NaN off the map.
        mean, std: shape (>= 2,): only the north and east components are used.
    """
    mean = np.asarray(mean, dtype=float)
    std = np.asarray(std, dtype=float)
    if mean.shape[:1] != std.shape[:1] or mean.ndim != 1 or mean.shape[0] < 2:
        raise FilterHealthError(f"terrain_relief_std: expected mean and std of the same shape (>= 2,) "
                                f"(got {mean.shape}, {std.shape})")
    if not _is_integer(n_grid) or n_grid < 2:
        raise FilterHealthError(f"n_grid: expected an integer >= 2 (got {n_grid!r})")
    offsets = _finite(n_sigma, "n_sigma") * np.linspace(-1.0, 1.0, int(n_grid))
    north, east = np.meshgrid(mean[0] + offsets * std[0], mean[1] + offsets * std[1], indexing="ij")
    heights = np.asarray(terrain.elevation(north.ravel(), east.ravel()), dtype=float)
    heights = heights[np.isfinite(heights)]
    return float(np.std(heights)) if heights.size else 0.0


def recovery_distribution(mean, cov, prior_std, terrain, factor: float = 3.0,
                          n_sigma: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`widened_distribution`, with the down standard deviation at least the terrain's relief.

    ``(m, sigma) = widened_distribution(mean, cov, prior_std, factor)``, then
    ``sigma_d <- max(sigma_d, std of h_m over m ± n_sigma sigma)`` (:func:`terrain_relief_std`).

    Why (ours, measured): a lost filter explains the readings with a wrong altitude within a second
    or two (module docstring), so its down estimate is off by about the difference between the
    terrain under the truth and under the cloud, whatever its covariance says. Redrawn with the
    prior's 20 m down deviation, the marginalised-down filter (4 seeds, a 400 m jump over 100 m
    relief, N = 2000) ended 400-950 m off one minute later; with the relief floor, 15-50 m: with a
    large shared variance ``P`` the next reading moves each particle's down mean to about
    ``-y - h_m(n_l, e_l)``, its own terrain's, instead of keeping the lost estimate. With sampled
    down the floor made no consistent difference (8-133 m against 11-101 m).
    """
    mean, std = widened_distribution(mean, cov, prior_std, factor)
    if std.shape[0] < 3:
        raise FilterHealthError(f"recovery_distribution: expected the 6-D state (got {std.shape[0]} components)")
    std[2] = max(float(std[2]), terrain_relief_std(terrain, mean, std, n_sigma))
    return mean, std


def predicted_height_moments(particles, weights, terrain, down_var: float = 0.0) -> tuple[float, float]:
    """Weighted mean and variance of the particles' heights above the terrain.

    ``h_l = -d_l - h_m(n_l, e_l)``; over the particles with a finite ``h_l`` (weights renormalised
    over them to ``w'_l``): ``y_hat = sum_l w'_l h_l``, ``var = down_var + sum_l w'_l (h_l - y_hat)²``.

    Args:
        particles: shape (N, 6) (the filter's ``particles`` or a :class:`Posterior`'s).
        weights: shape (N,), >= 0 (need not be normalised).
        terrain: ``elevation(north, east)``, NaN off the map.
        down_var: shared variance of the down position when the filter marginalises it (its
            ``d`` column is then the per-particle mean), m²; 0 when ``d`` is sampled.

    Returns:
        ``(y_hat, var)`` in m and m²; ``(nan, nan)`` when no particle with weight is on the map.
    """
    particles = np.asarray(particles, dtype=float)
    weights = np.asarray(weights, dtype=float)
    if particles.ndim != 2 or particles.shape[1] != 6 or weights.shape != (particles.shape[0],):
        raise FilterHealthError(f"predicted_height_moments: expected particles (N, 6) and weights (N,) "
                                f"(got {particles.shape}, {weights.shape})")
    down_var = _finite(down_var, "down_var")
    if down_var < 0.0:
        raise FilterHealthError(f"down_var: must be >= 0 (got {down_var!r})")
    by_row = particles.T  # (6, N): contiguous rows for the filter's column-major cloud
    heights = -by_row[2] - np.asarray(terrain.elevation(by_row[0], by_row[1]), dtype=float)
    usable = np.isfinite(heights)
    total = float(np.sum(weights, where=usable))
    if not total > 0.0:
        return math.nan, math.nan
    w = np.where(usable, weights, 0.0) / total
    h = np.where(usable, heights, 0.0)
    mean = float(w @ h)
    centred = h - mean
    return mean, down_var + float(w @ (centred * centred))


def posterior_height_moments(posterior, terrain) -> tuple[float, float]:
    """:func:`predicted_height_moments` of a :class:`companion.particle_filter.Posterior`.

    The shared down variance of a filter that marginalises ``d`` is read off the posterior itself:
    ``P_d = cov_dd - sum_l w_l (d_l - d_bar)²`` (the filter adds ``P_d`` to the sample variance of
    the down means), 0 up to rounding for a sampled ``d``. Call it on ``pf.posterior()`` after
    ``pf.predict(t, u)`` for the prediction a reading at ``t`` is compared with.
    """
    particles = np.asarray(posterior.particles, dtype=float)
    weights = np.asarray(posterior.weights, dtype=float)
    down = particles[:, 2]
    down_mean = float(weights @ down)
    sample_var = float(weights @ ((down - down_mean) ** 2))
    down_var = max(float(posterior.cov[2, 2]) - sample_var, 0.0)
    return predicted_height_moments(particles, weights, terrain, down_var)


def altimeter_nis(reading: float, predicted_mean: float, predicted_var: float, sigma: float) -> float:
    """Normalised innovation squared ``(y - y_hat)² / (var_y_hat + sigma²)`` of one altimeter reading.

    ``y_hat`` and ``var_y_hat`` from :func:`predicted_height_moments`; NaN when they are NaN (no
    particle on the map), so that the monitor can skip it.
    """
    y = _finite(reading, "reading")
    s = _finite(sigma, "sigma")
    if s <= 0.0:
        raise FilterHealthError(f"sigma: must be > 0 (got {sigma!r})")
    if math.isnan(predicted_mean) or math.isnan(predicted_var):
        return math.nan
    y_hat = _finite(predicted_mean, "predicted_mean")
    var = _finite(predicted_var, "predicted_var")
    if var < 0.0:
        raise FilterHealthError(f"predicted_var: must be >= 0 (got {predicted_var!r})")
    return (y - y_hat) ** 2 / (var + s * s)


# ----------------------------------------------------------------------------------------------
# Monitor
# ----------------------------------------------------------------------------------------------


def _held_since(since: float | None, holds: bool, t: float) -> float | None:
    """Time of the first of the consecutive readings for which a condition holds (None: not now)."""
    if not holds:
        return None
    return t if since is None else since


@dataclass(frozen=True)
class HealthSettings:
    """When to declare the filter lost (module docstring); mission keys are ``health_`` + the field name.

    Attributes:
        degenerate_s: (a) degenerate updates on every reading for this long, s (> 0).
        ess_floor: (b) the ESS fraction ``ESS / N`` below which an update counts as collapsed, in (0, 1).
        ess_collapse_s: (b) collapsed on every reading for this long, s (> 0).
        nis_window_s: (c) the window of the mean NIS, s (> 0); the monitor must have watched this
            long (since it was made or since its cool-down) before (c) can fire.
        nis_threshold: (c) the windowed mean NIS that is too high (> 1: a consistent filter's is 1).
        nis_clip: (c) each NIS is clipped at this before averaging (>= nis_threshold).
        cooldown_s: after a verdict, no verdict and no evidence for this long, s (>= 0).
        widen_factor: ``factor`` of :func:`widened_distribution` for the recovery (>= 0); not used
            by the monitor, carried here so one settings object holds the mission's health keys.
    """

    degenerate_s: float = 3.0
    ess_floor: float = 0.002
    ess_collapse_s: float = 5.0
    nis_window_s: float = 10.0
    nis_threshold: float = 4.0
    nis_clip: float = 25.0
    cooldown_s: float = 10.0
    widen_factor: float = 3.0

    def __post_init__(self) -> None:
        checks = (
            ("degenerate_s", lambda v: v > 0.0, "> 0"),
            ("ess_floor", lambda v: 0.0 < v < 1.0, "in (0, 1)"),
            ("ess_collapse_s", lambda v: v > 0.0, "> 0"),
            ("nis_window_s", lambda v: v > 0.0, "> 0"),
            ("nis_threshold", lambda v: v > 1.0, "> 1"),
            ("nis_clip", lambda v: v >= self.nis_threshold, ">= nis_threshold"),
            ("cooldown_s", lambda v: v >= 0.0, ">= 0"),
            ("widen_factor", lambda v: v >= 0.0, ">= 0"),
        )
        for name, ok, rule in checks:
            value = getattr(self, name)
            is_number = isinstance(value, numbers.Real) and not isinstance(value, bool)
            if not is_number or not math.isfinite(value) or not ok(value):
                raise FilterHealthError(f"HealthSettings.{name}: must be a finite number {rule} (got {value!r})")

    @classmethod
    def mission_keys(cls) -> tuple[str, ...]:
        """The ``[filter]`` keys a mission may carry: ``health_`` + each field name."""
        return tuple(f"health_{f.name}" for f in dataclasses.fields(cls))


@dataclass(frozen=True)
class HealthVerdict:
    """The filter is lost.

    Attributes:
        time_s: measurement time of the reading that settled it, s.
        criterion: ``"degenerate"``, ``"ess"`` or ``"nis"`` (module docstring, (a)-(c)).
        reason: one line for the log, e.g. ``"ESS below 0.2 % of N for 5.0 s"``.
        duration_s: how long the condition had held, s.
    """

    time_s: float
    criterion: Literal["degenerate", "ess", "nis"]
    reason: str
    duration_s: float


class FilterHealthMonitor:
    """Declares the filter lost from its altimeter updates (module docstring, criteria (a)-(c)).

    Pure state, no I/O: call :meth:`observe` once per altimeter update, in time order.

    Args:
        settings: the thresholds; :class:`HealthSettings` defaults if None.
    """

    def __init__(self, settings: HealthSettings | None = None) -> None:
        if settings is None:
            settings = HealthSettings()
        if not isinstance(settings, HealthSettings):
            raise FilterHealthError(f"settings: expected a HealthSettings (got {type(settings).__name__})")
        self.settings = settings
        self._last_time_s = -math.inf
        self._quiet_until_s = -math.inf
        self._clear()

    def _clear(self) -> None:
        self._degenerate_since: float | None = None
        self._collapsed_since: float | None = None
        self._evidence_since: float | None = None
        self._nis: deque[tuple[float, float]] = deque()

    @property
    def cooling_down(self) -> bool:
        """Whether the last reading fell in the cool-down after a verdict."""
        return self._last_time_s < self._quiet_until_s - _TIME_TOLERANCE_S

    def windowed_nis(self) -> float:
        """Mean of the clipped NIS over the current window (NaN when empty)."""
        return math.fsum(v for _, v in self._nis) / len(self._nis) if self._nis else math.nan

    def observe(self, t_s: float, nis: float, ess: float, n_particles: int, degenerate: bool) -> HealthVerdict | None:
        """Take one altimeter update into account; a :class:`HealthVerdict` if the filter is lost.

        Args:
            t_s: time of the reading, s (non-decreasing from call to call).
            nis: its :func:`altimeter_nis` (>= 0; NaN when it could not be predicted: not counted).
            ess: the ESS the update produced (``Posterior.ess``), >= 0.
            n_particles: N (``Posterior.n_particles``), >= 1.
            degenerate: whether the filter skipped the update (``n_degenerate_updates`` grew).

        Returns:
            None, or the verdict; after a verdict the monitor starts afresh once ``cooldown_s``
            has passed.
        """
        t = _finite(t_s, "t_s")
        if t < self._last_time_s:
            raise FilterHealthError(f"t_s: {t} s is before the previous reading's {self._last_time_s} s")
        if not (_is_real(nis) and (math.isnan(nis) or (math.isfinite(nis) and nis >= 0.0))):
            raise FilterHealthError(f"nis: expected a finite number >= 0 or NaN (got {nis!r})")
        ess = _finite(ess, "ess")
        if ess < 0.0:
            raise FilterHealthError(f"ess: must be >= 0 (got {ess!r})")
        if not _is_integer(n_particles) or n_particles < 1:
            raise FilterHealthError(f"n_particles: expected an integer >= 1 (got {n_particles!r})")
        self._last_time_s = t
        if t < self._quiet_until_s - _TIME_TOLERANCE_S:
            return None
        s = self.settings
        if self._evidence_since is None:
            self._evidence_since = t

        # (a) degenerate updates, (b) ESS collapse: since when has it held on every reading
        degenerate = bool(degenerate)
        collapsed = degenerate or ess < s.ess_floor * n_particles
        self._degenerate_since = _held_since(self._degenerate_since, degenerate, t)
        self._collapsed_since = _held_since(self._collapsed_since, collapsed, t)

        # (c) mean of the clipped NIS over the window (t - W, t], once the monitor has watched a whole window
        if not math.isnan(nis):
            self._nis.append((t, min(float(nis), s.nis_clip)))
        while self._nis and self._nis[0][0] <= t - s.nis_window_s + _TIME_TOLERANCE_S:
            self._nis.popleft()
        watched = t - self._evidence_since
        mean_nis = self.windowed_nis()

        verdict = None
        if self._degenerate_since is not None and t - self._degenerate_since >= s.degenerate_s - _TIME_TOLERANCE_S:
            duration = t - self._degenerate_since
            verdict = HealthVerdict(t, "degenerate",
                                    f"every altimeter update skipped (degenerate) for {duration:.1f} s", duration)
        elif self._collapsed_since is not None and t - self._collapsed_since >= s.ess_collapse_s - _TIME_TOLERANCE_S:
            duration = t - self._collapsed_since
            verdict = HealthVerdict(t, "ess", f"ESS below {100.0 * s.ess_floor:.3g} % of N for {duration:.1f} s",
                                    duration)
        elif watched >= s.nis_window_s - _TIME_TOLERANCE_S and mean_nis > s.nis_threshold:  # NaN is not above
            verdict = HealthVerdict(t, "nis", f"mean NIS {mean_nis:.2f} over the last {s.nis_window_s:.1f} s "
                                              f"(threshold {s.nis_threshold:g})", s.nis_window_s)
        if verdict is not None:
            logger.debug("t=%.3f s: filter lost (%s); cool-down until t=%.3f s", t, verdict.reason, t + s.cooldown_s)
            self._clear()
            self._quiet_until_s = t + s.cooldown_s
        return verdict
