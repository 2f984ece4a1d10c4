"""Resampling schemes and weight utilities for particle filters (pure functions).

A resampling scheme maps normalised weights ``w`` of shape (N,) to N ancestor indices ``a`` of
shape (N,), ``indices = scheme(weights, rng)``, such that the number of offspring ``N_i`` of
particle ``i`` is unbiased, ``E[N_i] = N w_i``. All schemes here invert the cumulative weights
``C_i = sum_{j <= i} w_j`` at N points ``p_k`` in [0, 1): particle ``i`` is chosen for every
``p_k`` with ``C_{i-1} <= p_k < C_i`` (``numpy.searchsorted(C, p, side="right")``). They differ in
how the points are drawn:

- systematic (default): one uniform ``U``, ``p_k = (k + U)/N``. Each particle
  gets ``floor(N w_i)`` or ``ceil(N w_i)`` offspring: the lowest resampling noise of the three.
- stratified: one uniform per stratum, ``p_k = (k + U_k)/N``.
- multinomial: N independent uniforms, ``N_i ~ Multinomial(N, w)``; the reference scheme.

The returned indices are sorted (ancestors in increasing order) for systematic and stratified.
A zero-weight particle is never chosen, and no index reaches N: rounding in the cumulative sum
(which may end at 0.9999999999999999, while a point may round up to 1.0) is guarded by setting
``C_i = +inf`` from the last positive weight on.

Weights live in log space in the filter: :func:`normalise_log_weights` turns log weights into
normalised weights without overflow (subtract the maximum, exponentiate, divide by the sum), and
:func:`effective_sample_size` is ``ESS = 1 / sum w²`` (N for uniform weights, 1 when one particle
holds all the weight).

Usage::

    from dualnav.companion.resampling import RESAMPLING_SCHEMES, effective_sample_size
    indices = RESAMPLING_SCHEMES["systematic"](weights, rng)
    particles = particles[indices]
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

__all__ = [
    "ResamplingError",
    "DegenerateWeightsError",
    "systematic_resample",
    "stratified_resample",
    "multinomial_resample",
    "RESAMPLING_SCHEMES",
    "ResamplingScheme",
    "effective_sample_size",
    "normalise_log_weights",
]


_LOG_SMALLEST_NORMAL = math.log(np.finfo(float).tiny)  # about -708.4


class ResamplingError(ValueError):
    """Weights that no scheme can resample from (empty, negative, NaN, infinite, all zero)."""


class DegenerateWeightsError(ResamplingError):
    """Log weights with no finite entry: no particle explains the data."""


def _guarded_cumulative_weights(weights: np.ndarray) -> np.ndarray:
    """Cumulative normalised weights ``C`` (N,), with ``C_i = +inf`` from the last positive weight on.

    Raises :class:`ResamplingError` unless ``weights`` is a non-empty 1-D array of finite,
    non-negative numbers with a positive sum (they need not sum to one).
    """
    weights = np.asarray(weights, dtype=float)
    if weights.ndim != 1 or weights.size == 0:
        raise ResamplingError(f"weights: expected a non-empty 1-D array (got shape {weights.shape})")
    cumulative = np.cumsum(weights)
    total = cumulative[-1]
    # min() is NaN if any weight is NaN, and the comparison then fails as it should.
    if not (np.isfinite(total) and total > 0.0 and weights.min() >= 0.0):
        raise ResamplingError("weights: must be finite, >= 0, with a positive sum")
    cumulative /= total
    # Rounding guard: a point p may round up to C_{N-1} or even 1.0 itself; the last positive-weight
    # particle owns everything from C_{last-1} up, and a trailing zero-weight particle nothing.
    last_positive = weights.size - 1 - int(np.argmax(weights[::-1] > 0.0))
    cumulative[last_positive:] = np.inf
    return cumulative


def _inverse_cdf(cumulative: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Indices ``i`` with ``C_{i-1} <= p < C_i`` for each point ``p`` in [0, 1); shape of ``points``."""
    return np.searchsorted(cumulative, points, side="right")


def systematic_resample(weights: np.ndarray, rng: np.random.Generator, n_out: int | None = None) -> np.ndarray:
    """Systematic resampling: one uniform ``U``, points ``p_k = (k + U)/M``, k = 0..M-1 (``M = n_out or N``).

    Args:
        weights: shape (N,), finite, >= 0, positive sum (normalised or not).
        rng: the only source of randomness (one ``rng.random()`` draw).

    Returns:
        ancestor indices, shape (N,), integer, sorted.
    """
    cumulative = _guarded_cumulative_weights(weights)
    n = cumulative.size if n_out is None else int(n_out)
    points = (np.arange(n) + rng.random()) / n
    return _inverse_cdf(cumulative, points)


def stratified_resample(weights: np.ndarray, rng: np.random.Generator, n_out: int | None = None) -> np.ndarray:
    """Stratified resampling: points ``p_k = (k + U_k)/M`` with M independent uniforms ``U_k`` (``M = n_out or N``).

    Args and returns as :func:`systematic_resample` (N uniform draws).
    """
    cumulative = _guarded_cumulative_weights(weights)
    n = cumulative.size if n_out is None else int(n_out)
    points = (np.arange(n) + rng.random(n)) / n
    return _inverse_cdf(cumulative, points)


def multinomial_resample(weights: np.ndarray, rng: np.random.Generator, n_out: int | None = None) -> np.ndarray:
    """Multinomial resampling: M independent draws from the categorical law ``w`` (``M = n_out or N``).

    Args:
        weights: shape (N,), finite, >= 0, positive sum (normalised or not).
        rng: the only source of randomness (N uniform draws).

    Returns:
        ancestor indices, shape (N,), integer, in draw order (not sorted).
    """
    cumulative = _guarded_cumulative_weights(weights)
    return _inverse_cdf(cumulative, rng.random(cumulative.size if n_out is None else int(n_out)))


class ResamplingScheme(Protocol):
    """What every scheme is: ``scheme(weights, rng, n_out=None)`` -> ancestor indices (``n_out or N`` of them)."""

    def __call__(self, weights: np.ndarray, rng: np.random.Generator, n_out: int | None = None, /) -> np.ndarray: ...


RESAMPLING_SCHEMES: dict[str, ResamplingScheme] = {
    "systematic": systematic_resample,
    "stratified": stratified_resample,
    "multinomial": multinomial_resample,
}


def effective_sample_size(weights: np.ndarray) -> float:
    """``ESS = (sum w)² / sum w²``, i.e. ``1 / sum w²`` for normalised weights ``w`` (N,).

    Between 1 (one particle holds all the weight) and N (uniform weights).
    """
    weights = np.asarray(weights, dtype=float)
    total = float(np.sum(weights))
    if not (np.isfinite(total) and total > 0.0):
        raise ResamplingError("weights: must be finite with a positive sum")
    return total * total / float(np.dot(weights, weights))


def normalise_log_weights(log_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalise log weights without overflow.

    ``w_i = exp(l_i - m) / sum_j exp(l_j - m)`` with ``m = max_j l_j``, and
    ``log w_i = l_i - m - log sum_j exp(l_j - m)``. Entries ``-inf`` (impossible particles) get
    weight exactly 0, and so do entries whose normalised weight would be a subnormal number
    (``l_i - m < log(2.2e-308) + log N``); their log weights keep the exact value.

    Args:
        log_w: unnormalised log weights, shape (N,); entries may be ``-inf``, not NaN or ``+inf``.

    Returns:
        ``(w, log_w_normalised)``, both shape (N,); ``w`` sums to one.

    Raises:
        DegenerateWeightsError: no entry is finite (every weight is zero).
        ResamplingError: an entry is NaN or ``+inf``, or the array is empty or not 1-D.
    """
    log_w = np.asarray(log_w, dtype=float)
    if log_w.ndim != 1 or log_w.size == 0:
        raise ResamplingError(f"log_w: expected a non-empty 1-D array (got shape {log_w.shape})")
    peak = np.max(log_w)  # NaN if any entry is NaN
    if np.isnan(peak) or peak == np.inf:
        raise ResamplingError("log_w: entries must not be NaN or +inf")
    if peak == -np.inf:
        raise DegenerateWeightsError("log_w: no finite entry, every weight is zero")
    shifted = log_w - peak
    # Flush to zero the weights that would be subnormal after normalisation (relative weight below
    # 2.2e-308 / N): they are exactly negligible, and subnormal arithmetic (and numpy's exp on
    # arguments that underflow) is an order of magnitude slower than normal arithmetic.
    flush_below = _LOG_SMALLEST_NORMAL + math.log(log_w.size)
    weights = np.zeros_like(shifted)
    np.exp(shifted, out=weights, where=shifted >= flush_below)
    total = float(np.sum(weights))  # in [1, N]: the peak contributes exp(0)
    weights /= total
    shifted -= math.log(total)
    return weights, shifted
