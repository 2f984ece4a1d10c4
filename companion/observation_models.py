"""The sensors' observation models, beside the plant model (:mod:`dualnav.companion.plant_model`).

What a reading ``y`` is, given the state ``x = (n, e, d, vn, ve, vd)``:

- **radar altimeter** (:class:`AltimeterModel`): the height above the terrain,
  ``y = h(x) + ε``, ``h(x) = -d - h_m(n, e)``, ``ε ~ N(0, σ²)``; ``h_m`` is the map, NaN off it;
- **velocity sensor** (:class:`VelocitySensorModel`): ``y = H x + ε``, ``H = [0 I₃]``, ``ε ~ N(0, R)``
  with ``R`` the covariance sent with the reading.

Each model gives the noise-free observation and the log-likelihood ``log p(y | x)`` up to a constant,
vectorised over a cloud of particles; a particle off the map cannot explain an altimeter reading and gets
``-inf``. The altimeter also gives the exact update of a Gaussian down position (the Rao-Blackwellised
filter's, :meth:`AltimeterModel.marginal_update`). Both filters use these objects: the production filter
(:mod:`dualnav.companion.particle_filter`) and the textbook one (:mod:`dualnav.companion.bootstrap_filter`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = ["AltimeterModel", "VelocitySensorModel", "TerrainLike", "altimeter_residual_sums",
           "predicted_reading_moments"]


class TerrainLike(Protocol):
    """What the altimeter (and the filter) needs from a map: ``elevation(north, east)``, metres above mean sea
    level, same shape as the inputs, NaN outside the map (e.g. :class:`terrain.TerrainMap`)."""

    def elevation(self, north: np.ndarray, east: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class AltimeterModel:
    """``y = -d - h_m(n, e) + ε``, ``ε ~ N(0, σ²)``.

    Attributes:
        terrain: any object with ``elevation(north, east) -> array`` (m above mean sea level, NaN off the map).
        sigma_m: the reading's noise standard deviation ``σ``, m (> 0).
    """

    terrain: TerrainLike
    sigma_m: float

    def __post_init__(self) -> None:
        if not callable(getattr(self.terrain, "elevation", None)):
            raise ValueError(f"terrain: needs an elevation(north, east) method (got {type(self.terrain).__name__})")
        if not (np.isfinite(self.sigma_m) and self.sigma_m > 0.0):
            raise ValueError(f"sigma_m: must be > 0 (got {self.sigma_m!r})")

    def terrain_height(self, north: np.ndarray, east: np.ndarray) -> np.ndarray:
        """``h_m(n, e)``, float, NaN off the map."""
        return np.asarray(self.terrain.elevation(north, east), dtype=float)

    def observe(self, north: np.ndarray, east: np.ndarray, down: np.ndarray) -> np.ndarray:
        """The noise-free reading ``h(x) = -d - h_m(n, e)`` (NaN off the map)."""
        return -np.asarray(down, dtype=float) - self.terrain_height(north, east)

    def log_likelihood(self, reading: float, north: np.ndarray, east: np.ndarray, down: np.ndarray,
                       sigma_m: float | None = None, heights: np.ndarray | None = None) -> np.ndarray:
        """``log p(y | x_l) = -1/2 ((y - h(x_l)) / σ)²`` per particle, ``-inf`` off the map (``sigma_m``
        overrides ``σ`` for this reading; ``heights``: ``h_m(n_l, e_l)`` if the caller has them)."""
        sigma = self.sigma_m if sigma_m is None else sigma_m
        if heights is None:
            heights = self.terrain_height(north, east)
        residual = reading + np.asarray(down, dtype=float) + heights
        residual /= sigma
        log_likelihood = -0.5 * residual * residual
        log_likelihood[np.isnan(log_likelihood)] = -np.inf
        return log_likelihood

    def marginal_update(self, reading: float, north: np.ndarray, east: np.ndarray, down_mean: np.ndarray,
                        down_var: float, sigma_m: float | None = None,
                        heights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
        """The reading against a Gaussian down position ``d_l ~ N(m_l, P)`` (the same ``P`` for every particle).

        With the residual ``r_l = y + m_l + h_m(n_l, e_l)`` and ``S = P + σ²``: the log predictive
        likelihood ``-1/2 r_l² / S`` (NaN off the map), the Kalman-updated means
        ``m_l - (P/S) r_l`` (unchanged off the map) and variance ``P σ²/S``.

        ``heights``: ``h_m(n_l, e_l)`` if the caller has them.

        Returns:
            (log likelihood (N,), updated means (N,), updated variance).
        """
        sigma = self.sigma_m if sigma_m is None else sigma_m
        down_mean = np.asarray(down_mean, dtype=float)
        residual = reading + down_mean + (self.terrain_height(north, east) if heights is None else heights)
        innovation_var = down_var + sigma * sigma
        gain = down_var / innovation_var
        means = np.where(np.isfinite(residual), down_mean - gain * residual, down_mean)
        return -0.5 * residual * residual / innovation_var, means, down_var * sigma * sigma / innovation_var


def altimeter_residual_sums(residual: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``(Σ w_l, Σ w_l r_l, Σ w_l r_l²)`` (3,) over the particles with a finite residual
    ``r_l = y + d_l + h_m(n_l, e_l)`` (NaN off the map), ``w`` the weights before the reading: the sums the
    compiled kernels accumulate in their pass (:func:`companion.filter_kernels.weigh_altitude`)."""
    residual = np.asarray(residual, dtype=float)
    weights = np.asarray(weights, dtype=float)
    usable = np.isfinite(residual)
    w = np.where(usable, weights, 0.0)
    r = np.where(usable, residual, 0.0)
    return np.array([w.sum(), w @ r, w @ (r * r)])


def predicted_reading_moments(reading: float, residual_sums, down_var: float) -> tuple[float, float]:
    """Mean and variance of the reading the cloud predicts, from the prior-weighted residual sums
    ``(S₀, S₁, S₂)`` of :func:`altimeter_residual_sums`: with ``r̄ = S₁/S₀`` (``r_l = y - ŷ_l``, ``ŷ_l = -d_l - h_l``),

    ``ŷ = y - r̄``,  ``var = P + S₂/S₀ - r̄²``

    (``P`` the shared down variance of the marginalised down position, 0 for a sampled ``d``): the weighted mean and
    variance of the particles' predicted heights above the terrain over those on the map, the same as
    :func:`companion.filter_health.predicted_height_moments` on the predicted cloud, from sums about the reading
    (small numbers) instead of about the heights. ``(nan, nan)`` when no particle with weight is on the map."""
    total, first, second = (float(v) for v in residual_sums)
    if not total > 0.0:
        return math.nan, math.nan
    mean = first / total
    return reading - mean, down_var + max(second / total - mean * mean, 0.0)


@dataclass(frozen=True)
class VelocitySensorModel:
    """``y = (vn, ve, vd) + ε``, ``ε ~ N(0, R)``; ``R`` comes with each reading."""

    #: the observation matrix ``H = [0 I₃]`` (3, 6)
    H = np.hstack([np.zeros((3, 3)), np.eye(3)])

    @staticmethod
    def observe(velocities: np.ndarray) -> np.ndarray:
        """The noise-free reading ``H x``: the velocities themselves, (3, N) or (3,)."""
        return np.asarray(velocities, dtype=float)

    @staticmethod
    def log_likelihood(reading: np.ndarray, velocities: np.ndarray, covariance: np.ndarray) -> np.ndarray:
        """``log p(y | x_l) = -1/2 r_lᵀ R⁻¹ r_l``, ``r_l = y - v_l``, for velocities (3, N); (N,)."""
        factor = np.linalg.cholesky(np.asarray(covariance, dtype=float))
        residual = np.asarray(reading, dtype=float)[:, None] - np.asarray(velocities, dtype=float)
        whitened = np.linalg.solve(factor, residual)
        return -0.5 * np.sum(whitened * whitened, axis=0)
