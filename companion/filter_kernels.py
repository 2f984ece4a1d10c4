"""Compiled (numba) kernels of the particle filters: one pass over the cloud per step of the cycle.

The numpy code of :mod:`companion.particle_filter` and :mod:`companion.bootstrap_filter` is the reference;
these functions compute the same equations over the same state-major (6, N) float64 cloud, particle by
particle, without temporaries:

- :func:`predict`: ``x_l <- A x_l + B u + ξ_l`` with ``ξ_l = L ε_l`` on the rows that get noise (all six,
  or, with the marginalised down position, the five other than ``d``: ``L Lᵀ = Q`` restricted to them,
  and ``m_l <- m_l + (Q_dv/Q_vv) ξ_vd,l``: the down noise the numpy path draws and then overwrites is not
  drawn at all);
- :func:`weigh_altitude` / :func:`predict_and_weigh_altitude` (fused with the prediction and the terrain
  lookup of :mod:`terrain.spline_kernels`): the altimeter's log-likelihood ``-1/2 r_l²/S`` with
  ``r_l = y + d_l + h_m(n_l, e_l)``, ``S = σ²`` (sampled ``d``) or ``S = P + σ²`` (marginalised: ``d_l`` is the mean
  ``m_l`` and the means get the Kalman step ``m_l - (P/S) r_l``), ``-inf`` where the terrain is NaN (off the
  map: weight exactly 0), the candidate log weights ``log w_l + log ρ_l`` and their maximum;
- :func:`normalise`: ``w_l = e_l / Σ e``, ``e_l = exp(c_l - max c)`` (0 below the smallest normal double,
  as :func:`companion.resampling.normalise_log_weights`), the normalised log weights, and
  ``ESS = (Σ e)² / Σ e²`` (= ``1/Σ w²``);
- :func:`systematic_ancestors`: systematic resampling by merging the points ``(k + U)/M`` with the guarded
  cumulative weights (the same indices as ``searchsorted``, :func:`companion.resampling.systematic_resample`);
- :func:`gather_and_jitter`: ``x'_k = x_{a_k}`` plus the regularisation jitter ``K^{1/2} ε_k`` on the first rows;
- :func:`weighted_moments`: ``m = Σ w_l x_l``, ``P = Σ w_l (x_l - m)(x_l - m)ᵀ`` (two passes);
- :func:`velocity_update`: the ensemble Kalman step ``v_l <- v_l + G (y + R^{1/2} ε_l - v_l)``.

**Random numbers.** Every draw comes from the filter's seeded ``numpy.random.Generator``, by the ziggurat of
:mod:`companion.kernel_normals`: a kernel that takes a lent ``stream`` (:class:`companion.kernel_normals.
BorrowedStream`, the generator's PCG64 state) draws each block's normals itself, into a scratch block in the
level-1 cache; else it reads a (q, N) array drawn before it (:func:`companion.kernel_normals.standard_normals`,
in the same block-major order, so the two give the same cloud; with threads, or a bit generator other than PCG64).

All kernels are ``@njit(cache=True)`` (compiled once per install, then loaded from ``__pycache__``; see
:func:`warm_up`), without ``fastmath`` (the off-map NaN must stay a NaN), single-threaded. The ``*_range``
kernels do their part on a range of particles and release the GIL: :mod:`companion.kernel_threads` runs them
on fixed chunks of the cloud, on threads if the mission asks (``filter.threads``).
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
from numba import njit

from dualnav.companion.kernel_exponential import exponential_block
from dualnav.companion.kernel_normals import (BLOCK, ZIGGURAT, ZIGGURAT_SIGNED, BorrowedStream, fill_block,
                                              standard_normals)
from dualnav.terrain.spline_kernels import bicubic_block, grid_parameters

__all__ = ["predict", "noise_map", "weigh_altitude", "BLOCK", "NO_STREAM", "predict_and_weigh_altitude", "normalise",
           "normalise_and_moments", "systematic_ancestors",
           "gather_and_jitter", "weighted_moments", "velocity_update", "warm_up", "LOG_SMALLEST_NORMAL",
           "predict_and_weigh_altitude_range", "exponential_sums_range", "normalise_and_sum_moments_range",
           "moments_from_sums", "gather_and_jitter_range", "velocity_update_range"]

logger = logging.getLogger(__name__)

#: ``log(2.2e-308)``, the log of the smallest normal double.
LOG_SMALLEST_NORMAL = math.log(np.finfo(float).tiny)

# ----------------------------------------------------------------------------------------------
# Prediction and the altimeter
# ----------------------------------------------------------------------------------------------


#: The ``stream`` argument of a kernel that is to read its normals from the array it is given (no lent stream).
NO_STREAM = np.zeros(0, dtype=np.uint64)


@njit(cache=True, inline="always")
def _predict_block(state: np.ndarray, transition: np.ndarray, drift: np.ndarray, noise_map: np.ndarray,
                   normals: np.ndarray, out: np.ndarray, start: int, stop: int, normal_column: int = 0) -> None:
    """``out[r, l] = (B u)_r + Σ_c A[r, c] x_c,l + Σ_c G[r, c] ε_c,l`` for ``start <= l < stop``, ``ε_c,l`` =
    ``normals[c, l - normal_column]`` (0 for a (q, N) array, ``start`` for a block's own scratch), row by row, one
    term at a time over the block (``out[r] += a x_c``: a loop over the block's row slices, which LLVM vectorises;
    indexed as ``out[r, l]`` on the whole arrays it did not, measured),
    skipping the terms whose coefficient is exactly 0 (the plant's ``A`` has 9 of 36, its ``G`` 5 or 6 of
    30 or 36: skipping ``0 · x`` changes no value, the cloud and the normals being finite). The terms are added
    in the order ``B u``, ``A`` by column, ``G`` by column."""
    m = stop - start
    for r in range(6):
        row = out[r, start:stop]
        d = drift[r]
        for l in range(m):  # noqa: E741
            row[l] = d
        for c in range(6):
            a = transition[r, c]
            if a != 0.0:
                x = state[c, start:stop]
                for l in range(m):  # noqa: E741
                    row[l] += a * x[l]
        for c in range(normals.shape[0]):
            g = noise_map[r, c]
            if g != 0.0:
                e = normals[c, start - normal_column:stop - normal_column]
                for l in range(m):  # noqa: E741
                    row[l] += g * e[l]


@njit(cache=True)
def predict(state: np.ndarray, transition: np.ndarray, drift: np.ndarray, noise_map: np.ndarray,
            normals: np.ndarray, out: np.ndarray) -> None:
    """``out = A state + B u 1ᵀ + G E`` on the (6, N) cloud, ``E`` (q, N) standard normal. ``G`` (6, q) places the
    process-noise factor: ``G = S L`` with ``L Lᵀ = Q`` on the q rows that get noise and ``S`` the (6, q) selection of
    those rows, plus, with the marginalised down position (``d`` not among them), the row
    ``G[2] = (Q_dv/Q_vv) G[5]`` (the down mean's ``E[w_d | w_vd]``); see :func:`noise_map`. By blocks of
    :data:`BLOCK` particles (:func:`_predict_block`)."""
    n = state.shape[1]
    for start in range(0, n, BLOCK):
        _predict_block(state, transition, drift, noise_map, normals, out, start, min(start + BLOCK, n))


def noise_map(factor: np.ndarray, noise_rows: np.ndarray, down_ratio: float) -> np.ndarray:
    """``G`` (6, q) of :func:`predict`: row ``noise_rows[i]`` is ``factor[i]`` (L, q x q); with ``2`` not a noise row,
    row 2 is ``down_ratio`` times row 5 (0 for ``down_ratio = 0``)."""
    g = np.zeros((6, noise_rows.size))
    g[noise_rows] = factor
    if 2 not in noise_rows:
        g[2] = down_ratio * g[5]
    return g


@njit(cache=True, inline="always")
def _weigh_particle(state: np.ndarray, l: int, height: float, reading: float, innovation_var: float,  # noqa: E741
                    gain: float, log_weights: np.ndarray, candidate: np.ndarray,
                    means: np.ndarray) -> tuple[float, float]:
    """Candidate log weight ``c_l = log w_l - r²/(2S)``, ``r = y + d_l + h_l`` (``-inf`` for a NaN ``h_l``), and
    ``means[l] = m_l - gain r`` (``m_l`` unchanged off the map; the caller uses it only with the marginalised down,
    and passes gain 0 otherwise: a flag tested inside the loop made it ten times slower, measured). Returns
    ``(c_l, r_l)`` (``r_l`` NaN off the map)."""
    down = state[2, l]
    residual = reading + down + height
    if residual != residual:  # NaN terrain: off the map
        value = -math.inf
        means[l] = down
    else:
        value = log_weights[l] - 0.5 * residual * residual / innovation_var
        means[l] = down - gain * residual
    candidate[l] = value
    return value, residual


@njit(cache=True, inline="always")
def _weigh_and_sum(state: np.ndarray, l: int, height: float, reading: float, innovation_var: float,  # noqa: E741
                   gain: float, log_weights: np.ndarray, weights: np.ndarray, candidate: np.ndarray, means: np.ndarray,
                   peak: float, s0: float, s1: float, s2: float) -> tuple[float, float, float, float]:
    """:func:`_weigh_particle` for particle ``l``, then the running maximum of the candidates and the running
    prior-weighted residual sums ``(Σ w, Σ w r, Σ w r²)`` over the particles on the map; returns the four."""
    value, residual = _weigh_particle(state, l, height, reading, innovation_var, gain, log_weights, candidate, means)
    if value > peak:
        peak = value
    if residual == residual:
        wl = weights[l]
        s0 += wl
        s1 += wl * residual
        s2 += wl * residual * residual
    return peak, s0, s1, s2


@njit(cache=True)
def weigh_altitude(state: np.ndarray, heights: np.ndarray, reading: float, sigma: float, down_var: float,
                   marginal: bool, log_weights: np.ndarray, weights: np.ndarray, candidate: np.ndarray,
                   means: np.ndarray, residual_sums: np.ndarray) -> float:
    """The altimeter correction on given terrain heights ``h_l`` (NaN off the map); see :func:`_weigh_particle`,
    with ``S = σ²`` (sampled ``d``) or ``S = P + σ²``, gain ``P/S`` (marginalised). Returns ``max_l c_l``;
    ``residual_sums`` (3,) gets the prior-weighted sums of the residuals over the particles on the map,
    ``(Σ w_l, Σ w_l r_l, Σ w_l r_l²)`` (the predicted reading's moments, :func:`companion.observation_models.
    predicted_reading_moments`)."""
    innovation_var = down_var + sigma * sigma if marginal else sigma * sigma
    gain = down_var / innovation_var if marginal else 0.0
    peak = -math.inf
    s0 = s1 = s2 = 0.0
    for l in range(state.shape[1]):  # noqa: E741
        peak, s0, s1, s2 = _weigh_and_sum(state, l, heights[l], reading, innovation_var, gain, log_weights, weights,
                                          candidate, means, peak, s0, s1, s2)
    residual_sums[0], residual_sums[1], residual_sums[2] = s0, s1, s2
    return peak


@njit(cache=True, inline="always")
def _weigh_block(out: np.ndarray, heights: np.ndarray, reading: float, innovation_var: float, gain: float,
                 log_weights: np.ndarray, weights: np.ndarray, candidate: np.ndarray, means: np.ndarray, start: int,
                 stop: int, peak: float, s0: float, s1: float, s2: float) -> tuple[float, float, float, float]:
    """:func:`_weigh_and_sum` on the block ``start <= l < stop`` (``heights[l - start] = h_l``), the same values and
    sums in the same order, written without branches (the off-map case as selects: an off-map particle adds 0 to
    the sums) and with the running maximum in a second loop over the block's candidates. As one loop with branches
    (:func:`_weigh_and_sum` per particle) the fused kernel took 5.0 ms at N = 10⁵ against 3.1 ms so, measured."""
    m = stop - start
    down_row, log_row, weight_row = out[2, start:stop], log_weights[start:stop], weights[start:stop]
    candidate_row, means_row = candidate[start:stop], means[start:stop]
    for k in range(m):
        down = down_row[k]
        residual = reading + down + heights[k]
        on_map = residual == residual
        candidate_row[k] = log_row[k] - 0.5 * residual * residual / innovation_var if on_map else -math.inf
        means_row[k] = down - gain * residual if on_map else down
        wl = weight_row[k] if on_map else 0.0
        r = residual if on_map else 0.0
        s0 += wl
        s1 += wl * r
        s2 += wl * r * r
    for k in range(m):
        value = candidate_row[k]
        peak = value if value > peak else peak
    return peak, s0, s1, s2


@njit(cache=True, nogil=True)
def predict_and_weigh_altitude_range(state: np.ndarray, transition: np.ndarray, drift: np.ndarray,
                                     noise_map: np.ndarray, normals: np.ndarray, coefficients: np.ndarray,
                                     grid: np.ndarray, reading: float, sigma: float, down_var: float, marginal: bool,
                                     log_weights: np.ndarray, weights: np.ndarray, out: np.ndarray,
                                     candidate: np.ndarray, means: np.ndarray, residual_sums: np.ndarray,
                                     start: int, stop: int, stream: np.ndarray) -> float:
    """:func:`predict_and_weigh_altitude` on the particles ``start <= l < stop`` only (``start`` a multiple of
    :data:`BLOCK`): their columns of ``out``, ``candidate``, ``means`` and their maximum and residual sums.
    With a lent ``stream`` (uint64 (4,), advanced) each block's ``q = normals.shape[0]`` rows of normals are
    drawn from it here (:func:`companion.kernel_normals.fill_block`; ``normals`` only gives q, e.g. (q, 0)); with
    :data:`NO_STREAM` they are read from ``normals`` (q, N). (No default for ``stream``: numba keys an omitted
    argument by its default value, and an array's key differs in every process, so the cache was never hit.)
    Releases the GIL: threads may run it on disjoint ranges of the same arrays (:mod:`companion.kernel_threads`),
    with pre-drawn normals."""
    innovation_var = down_var + sigma * sigma if marginal else sigma * sigma
    gain = down_var / innovation_var if marginal else 0.0
    peak = -math.inf
    n0, n1, e0, e1, d_north, d_east = grid[0], grid[1], grid[2], grid[3], grid[4], grid[5]
    last_row, last_col, sea = grid[6] - 2.0, grid[7] - 2.0, grid[8]
    s0 = s1 = s2 = 0.0
    heights = np.empty(BLOCK)
    flat, columns = coefficients.reshape(-1), coefficients.shape[1]
    lookup_weights, lookup_inside = np.empty((8, BLOCK)), np.empty(BLOCK)  # terrain.spline_kernels.bicubic_block's
    lookup_offsets = np.empty(BLOCK, dtype=np.int64)
    drawing = stream.size > 0
    rows = normals.shape[0]
    block_normals = np.empty((rows, BLOCK)) if drawing else np.empty((0, 0))
    rejected = np.empty((2, rows * BLOCK + 1), dtype=np.int64) if drawing else np.empty((2, 0), dtype=np.int64)
    layer_k, layer_w, layer_f = ZIGGURAT
    signed_k, signed_w = ZIGGURAT_SIGNED
    for block in range(start, stop, BLOCK):
        block_stop = min(block + BLOCK, stop)
        if drawing:
            fill_block(stream, block_normals, rows, 0, block_stop - block, layer_k, layer_w, layer_f, signed_k,
                       signed_w, rejected)
            _predict_block(state, transition, drift, noise_map, block_normals, out, block, block_stop, block)
        else:
            _predict_block(state, transition, drift, noise_map, normals, out, block, block_stop)
        bicubic_block(flat, columns, n0, n1, e0, e1, d_north, d_east, last_row, last_col, sea, out[0, block:block_stop],
                      out[1, block:block_stop], block_stop - block, lookup_weights, lookup_offsets, lookup_inside,
                      heights)
        peak, s0, s1, s2 = _weigh_block(out, heights, reading, innovation_var, gain, log_weights, weights, candidate,
                                        means, block, block_stop, peak, s0, s1, s2)
    residual_sums[0], residual_sums[1], residual_sums[2] = s0, s1, s2
    return peak


def predict_and_weigh_altitude(state: np.ndarray, transition: np.ndarray, drift: np.ndarray, noise_map: np.ndarray,
                               normals: np.ndarray, coefficients: np.ndarray, grid: np.ndarray, reading: float,
                               sigma: float, down_var: float, marginal: bool, log_weights: np.ndarray,
                               weights: np.ndarray, out: np.ndarray, candidate: np.ndarray, means: np.ndarray,
                               residual_sums: np.ndarray, stream: np.ndarray) -> float:
    """:func:`predict` into ``out`` (``A = I``, ``B u = 0``, ``G = 0`` copy the cloud exactly), the bicubic terrain
    lookup ``h_l = h_m(n_l, e_l)`` (:func:`terrain.spline_kernels.bicubic_block`) and :func:`weigh_altitude`, block
    by block (:data:`BLOCK` particles: the block's normals (drawn here from a lent ``stream``, see
    :func:`predict_and_weigh_altitude_range`), its prediction, vectorised, then its lookups, then its weights
    (:func:`_weigh_block`), while its rows are in the level-1 cache). ``down_var`` is ``P`` after the prediction.
    Returns ``max_l c_l``; the residuals' prior-weighted sums go to ``residual_sums`` as in :func:`weigh_altitude`.

    Fused particle by particle instead (the first version) it was slower than its three parts in sequence:
    the prediction's inner loop over the q noise columns has a run-time trip count, so LLVM neither unrolled it
    nor vectorised across particles (without ``fastmath`` a sum is a serial chain of adds), the bicubic was a
    call (not inlined into the larger loop body), and the body spilled registers; measured 8 ms against
    2.7 + 3.1 + 0.15 ms at N = 10⁵.

    A Python call of the range kernel over the whole cloud (compiled as a kernel of its own, it took seconds more
    of the first start's compile for nothing)."""
    return predict_and_weigh_altitude_range(state, transition, drift, noise_map, normals, coefficients, grid, reading,
                                            sigma, down_var, marginal, log_weights, weights, out, candidate, means,
                                            residual_sums, 0, out.shape[1], stream)


# ----------------------------------------------------------------------------------------------
# Weights, resampling, regularisation, moments, velocity
# ----------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _exponentials(candidate: np.ndarray, peak: float, weights: np.ndarray) -> tuple[float, float]:
    """``weights[l] = e_l = exp(c_l - peak)`` (0 where ``c_l - peak < log(tiny) + log N``: it would not survive the
    normalisation as a normal double); returns ``(Σ e, Σ e²)``."""
    return exponential_sums_range(candidate, peak, weights, 0, candidate.size)


@njit(cache=True, inline="always", nogil=True)
def exponential_sums_range(candidate: np.ndarray, peak: float, weights: np.ndarray, start: int,
                           stop: int) -> tuple[float, float]:
    """The first pass of :func:`normalise_and_moments` (:func:`_exponentials`) on the particles ``start <= l < stop``
    (the flush threshold from the whole cloud's N): ``weights[l] = e_l``; returns their ``(Σ e, Σ e²)``, added in
    particle order. The exponentials by blocks of :data:`BLOCK` (:func:`companion.kernel_exponential.
    exponential_block`, within 1 ulp of ``math.exp``: 0.33 ms instead of 0.99 ms at N = 10⁵, measured). Releases
    the GIL; inlined where a kernel calls it."""
    flush_below = LOG_SMALLEST_NORMAL + math.log(candidate.size)
    total = 0.0
    squares = 0.0
    shifted, scale = np.empty(BLOCK), np.empty(BLOCK)
    for block in range(start, stop, BLOCK):
        m = min(block + BLOCK, stop) - block
        for k in range(m):
            shifted[k] = candidate[block + k] - peak
        row = weights[block:block + m]
        exponential_block(shifted, row, scale, m, flush_below)
        t0 = t1 = t2 = t3 = q0 = q1 = q2 = q3 = 0.0  # four chains: the adds' latency, not one chain of m
        quads = m & ~3
        for k in range(0, quads, 4):
            e0, e1, e2, e3 = row[k], row[k + 1], row[k + 2], row[k + 3]
            t0 += e0
            t1 += e1
            t2 += e2
            t3 += e3
            q0 += e0 * e0
            q1 += e1 * e1
            q2 += e2 * e2
            q3 += e3 * e3
        for k in range(quads, m):
            t0 += row[k]
            q0 += row[k] * row[k]
        total += (t0 + t1) + (t2 + t3)
        squares += (q0 + q1) + (q2 + q3)
    return total, squares


@njit(cache=True)
def normalise(candidate: np.ndarray, peak: float, weights: np.ndarray, log_weights: np.ndarray) -> float:
    """``e_l = exp(c_l - peak)`` (0 where ``c_l - peak < log(tiny) + log N``), ``w = e/Σe``,
    ``log w_l = c_l - peak - log Σe``; returns ``ESS = (Σe)²/Σe²``."""
    n = candidate.size
    total, squares = _exponentials(candidate, peak, weights)
    log_total = math.log(total)
    for l in range(n):  # noqa: E741
        weights[l] /= total
        log_weights[l] = candidate[l] - peak - log_total
    return total * total / squares


#: The 21 sums of :func:`_add_outer` at the start.
_ZERO_SUMS = (0.0,) * 21


@njit(cache=True, inline="always")
def _add_outer(c: tuple, y0: float, y1: float, y2: float, y3: float, y4: float, y5: float, x0: float, x1: float,
               x2: float, x3: float, x4: float, x5: float) -> tuple:
    """``c_rc + y_r x_c`` for the 21 entries ``c ≥ r`` of the lower triangle, row by row (entry ``r (r + 1)/2 + c``):
    one particle's term of a weighted covariance, ``y = w (x - m)``. A tuple of scalars, which the compiler keeps in
    registers once inlined (accumulating into the ``cov`` array itself was three times slower, measured)."""
    return (c[0] + y0 * x0, c[1] + y1 * x0, c[2] + y1 * x1, c[3] + y2 * x0, c[4] + y2 * x1, c[5] + y2 * x2,
            c[6] + y3 * x0, c[7] + y3 * x1, c[8] + y3 * x2, c[9] + y3 * x3, c[10] + y4 * x0, c[11] + y4 * x1,
            c[12] + y4 * x2, c[13] + y4 * x3, c[14] + y4 * x4, c[15] + y5 * x0, c[16] + y5 * x1, c[17] + y5 * x2,
            c[18] + y5 * x3, c[19] + y5 * x4, c[20] + y5 * x5)


@njit(cache=True, inline="always")
def _add_moments(state: np.ndarray, l: int, e: float, shift: tuple, first: tuple,  # noqa: E741
                 second: tuple) -> tuple[tuple, tuple]:
    """One particle's terms of the shifted moment sums: ``S₁ + e (x_l - s)`` (6) and ``S₂ + e (x_l - s)(x_l - s)ᵀ``
    (21, :func:`_add_outer`), scalars in tuples (kept in registers once inlined)."""
    x0, x1, x2 = state[0, l] - shift[0], state[1, l] - shift[1], state[2, l] - shift[2]
    x3, x4, x5 = state[3, l] - shift[3], state[4, l] - shift[4], state[5, l] - shift[5]
    y0, y1, y2, y3, y4, y5 = e * x0, e * x1, e * x2, e * x3, e * x4, e * x5
    m0, m1, m2, m3, m4, m5 = first
    return ((m0 + y0, m1 + y1, m2 + y2, m3 + y3, m4 + y4, m5 + y5),
            _add_outer(second, y0, y1, y2, y3, y4, y5, x0, x1, x2, x3, x4, x5))


@njit(cache=True, inline="always", nogil=True)
def moments_from_sums(sums: np.ndarray, total: float, shift: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> None:
    """``mean = s + δ``, ``cov = S₂/E - δ δᵀ`` with ``δ = S₁/E`` from the 27 shifted sums ``S₁ = Σ e_l (x_l - s)`` (6)
    and ``S₂ = Σ e_l (x_l - s)(x_l - s)ᵀ`` (21, lower triangle row by row), ``E = Σ e_l``
    (see :func:`normalise_and_moments`). Releases the GIL."""
    d0, d1, d2, d3, d4, d5 = (sums[0] / total, sums[1] / total, sums[2] / total, sums[3] / total, sums[4] / total,
                              sums[5] / total)
    delta = (d0, d1, d2, d3, d4, d5)
    for r in range(6):
        mean[r] = shift[r] + delta[r]
    k = 6
    for r in range(6):
        for c in range(r + 1):
            cov[r, c] = cov[c, r] = sums[k] / total - delta[r] * delta[c]
            k += 1


@njit(cache=True)
def normalise_and_moments(candidate: np.ndarray, peak: float, state: np.ndarray, shift: np.ndarray,
                          weights: np.ndarray, log_weights: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> float:
    """:func:`normalise` and the moments of ``state`` under the new weights in the same pass over the cloud, about a
    shift ``s`` (6,) near the mean (the caller's predicted mean): with ``e_l = exp(c_l - peak)``, ``E = Σ e_l``,
    ``δ = Σ e_l (x_l - s)/E``, the mean is ``s + δ`` and the covariance ``Σ e_l (x_l - s)(x_l - s)ᵀ/E - δ δᵀ``
    (the same quantities as :func:`weighted_moments`; the shifted sums lose only ``ε |δ|²`` to the subtraction,
    negligible while ``|δ|`` is of the order of the spread: a shift anywhere inside the cloud will do). Two passes:
    the exponentials and their sums, then the normalisation with the 27 moment sums (one pass over the cloud
    instead of the two of :func:`weighted_moments`). Not the exponentials in the moments' pass: ``exp`` is a
    call, and every call spills the live sums (no vector register survives a call), measured 25 % slower.
    Returns the ESS."""
    total, squares = _exponentials(candidate, peak, weights)
    moment_sums = np.empty(27)
    normalise_and_sum_moments_range(candidate, peak, state, shift, weights, log_weights, total, 0, candidate.size,
                                    moment_sums)
    moments_from_sums(moment_sums, total, shift, mean, cov)
    return total * total / squares


@njit(cache=True, inline="always", nogil=True)
def normalise_and_sum_moments_range(candidate: np.ndarray, peak: float, state: np.ndarray, shift: np.ndarray,
                                    weights: np.ndarray, log_weights: np.ndarray, total: float, start: int, stop: int,
                                    moment_sums: np.ndarray) -> None:
    """The second pass of :func:`normalise_and_moments` on the particles ``start <= l < stop``, given the whole
    cloud's ``E = Σ e``: their normalised weights and log weights, and their 27 shifted moment sums into
    ``moment_sums`` (``S₁`` then ``S₂``'s lower triangle, as :func:`moments_from_sums` reads them). Releases the
    GIL; inlined where a kernel calls it."""
    log_total = math.log(total)
    origin = (shift[0], shift[1], shift[2], shift[3], shift[4], shift[5])
    first, second = (0.0,) * 6, _ZERO_SUMS
    for l in range(start, stop):  # noqa: E741
        e = weights[l]
        weights[l] = e / total
        log_weights[l] = candidate[l] - peak - log_total
        first, second = _add_moments(state, l, e, origin, first, second)
    for k in range(6):
        moment_sums[k] = first[k]
    for k in range(21):
        moment_sums[6 + k] = second[k]


@njit(cache=True)
def systematic_ancestors(weights: np.ndarray, uniform: float, out: np.ndarray) -> None:
    """Systematic resampling: ``out[k]`` = the ``i`` with ``C_{i-1} <= (k + U)/M < C_i``, ``M = out.size``,
    ``C`` the cumulative weights divided by their sum, ``C_i = +inf`` from the last positive weight on (so no
    zero-weight particle and no index ``>= N`` is ever chosen); the points are increasing, so one merge."""
    n = weights.size
    cumulative = np.empty(n)
    running = 0.0
    last_positive = 0
    for i in range(n):
        running += weights[i]
        cumulative[i] = running
        if weights[i] > 0.0:
            last_positive = i
    for i in range(n):
        cumulative[i] /= running
    for i in range(last_positive, n):
        cumulative[i] = math.inf
    m = out.size
    i = 0
    for j in range(m):
        point = (j + uniform) / m
        while cumulative[i] <= point:
            i += 1
        out[j] = i


def gather_and_jitter(state: np.ndarray, ancestors: np.ndarray, factor: np.ndarray, normals: np.ndarray,
                      out: np.ndarray) -> None:
    """``out[:, j] = state[:, a_j]``, then ``out[r, j] += Σ_c F[r, c] E[c, j]`` for ``r < q``, ``F`` (q, q) and ``E``
    (q, M) standard normal (``q = 0``: a plain gather). A Python call of :func:`gather_and_jitter_range`."""
    gather_and_jitter_range(state, ancestors, factor, normals, out, 0, ancestors.size)


@njit(cache=True, nogil=True)
def gather_and_jitter_range(state: np.ndarray, ancestors: np.ndarray, factor: np.ndarray, normals: np.ndarray,
                            out: np.ndarray, start: int, stop: int) -> None:
    """:func:`gather_and_jitter` on the columns ``start <= j < stop`` of ``out``. Releases the GIL."""
    q = normals.shape[0]
    for j in range(start, stop):
        a = ancestors[j]
        for r in range(6):
            out[r, j] = state[r, a]
        for r in range(q):
            total = 0.0
            for c in range(q):
                total += factor[r, c] * normals[c, j]
            out[r, j] += total


@njit(cache=True, inline="always")
def _weighted_covariance(state: np.ndarray, weights: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> None:
    """``cov = Σ_l w_l (x_l - m)(x_l - m)ᵀ`` (6, 6) about the given ``mean``; the 21 sums are scalars (accumulating
    into ``cov`` itself, memory the compiler cannot keep in registers, was three times slower, measured)."""
    n = state.shape[1]
    m0, m1, m2, m3, m4, m5 = mean[0], mean[1], mean[2], mean[3], mean[4], mean[5]
    sums = _ZERO_SUMS
    for l in range(n):  # noqa: E741
        wl = weights[l]
        x0, x1, x2 = state[0, l] - m0, state[1, l] - m1, state[2, l] - m2
        x3, x4, x5 = state[3, l] - m3, state[4, l] - m4, state[5, l] - m5
        y0, y1, y2, y3, y4, y5 = wl * x0, wl * x1, wl * x2, wl * x3, wl * x4, wl * x5
        sums = _add_outer(sums, y0, y1, y2, y3, y4, y5, x0, x1, x2, x3, x4, x5)
    lower = sums  # row by row: (r, c) is entry r (r + 1)/2 + c
    for r in range(6):
        for c in range(r + 1):
            cov[r, c] = cov[c, r] = lower[r * (r + 1) // 2 + c]


@njit(cache=True)
def weighted_moments(state: np.ndarray, weights: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> None:
    """``mean = Σ_l w_l x_l`` (6,) and ``cov = Σ_l w_l (x_l - mean)(x_l - mean)ᵀ`` (6, 6) of the (6, N) cloud (weights
    normalised), in two passes (:func:`_weighted_covariance` the second)."""
    n = state.shape[1]
    m0 = m1 = m2 = m3 = m4 = m5 = 0.0
    for l in range(n):  # noqa: E741
        wl = weights[l]
        m0 += wl * state[0, l]
        m1 += wl * state[1, l]
        m2 += wl * state[2, l]
        m3 += wl * state[3, l]
        m4 += wl * state[4, l]
        m5 += wl * state[5, l]
    mean[0], mean[1], mean[2], mean[3], mean[4], mean[5] = m0, m1, m2, m3, m4, m5
    _weighted_covariance(state, weights, mean, cov)


def velocity_update(state: np.ndarray, gain: np.ndarray, reading: np.ndarray, factor: np.ndarray,
                    normals: np.ndarray, out: np.ndarray, stream: np.ndarray, weights: np.ndarray,
                    shift: np.ndarray) -> np.ndarray:
    """Ensemble Kalman step on the velocities: ``out = state`` except ``out[3 + r, l] = v_r,l + Σ_c G[r, c]
    (y_c + (R^{1/2} ε_l)_c - v_c,l)``, ``G`` (3, 3) the gain's velocity rows, ``R^{1/2}`` the lower triangular
    ``factor``, ``ε_l = normals[:, l]`` (or drawn from a lent ``stream``, :func:`velocity_update_range`). Returns the
    28 moment sums of ``out`` under ``weights`` about ``shift`` (:func:`velocity_update_range`). A Python call of
    :func:`velocity_update_range`."""
    n = state.shape[1]
    moment_sums = np.empty(28)
    velocity_update_range(state, gain, reading, factor, normals, out, 0, n, stream, weights, shift, moment_sums)
    return moment_sums


@njit(cache=True, nogil=True)
def velocity_update_range(state: np.ndarray, gain: np.ndarray, reading: np.ndarray, factor: np.ndarray,
                          normals: np.ndarray, out: np.ndarray, start: int, stop: int, stream: np.ndarray,
                          weights: np.ndarray, shift: np.ndarray, moment_sums: np.ndarray) -> None:
    """:func:`velocity_update` on the particles ``start <= l < stop`` (``start`` a multiple of :data:`BLOCK`), block by
    block: the block's three rows of normals (drawn here from a lent ``stream``, block-major as
    :func:`companion.kernel_normals.fill_normals`, or read from ``normals`` (3, N) with :data:`NO_STREAM`), its
    velocities, its positions copied, then the moment sums of its new columns under ``weights`` about ``shift``
    (:func:`_sum_moments_block`): ``moment_sums`` (28,) gets ``S₁`` (6), ``S₂``'s lower triangle (21) and ``Σ w``, as
    :func:`moments_from_sums` reads them (so the posterior's moments need no pass of their own over the updated
    cloud). The 9 + 6 coefficients are scalars before the loop (read from the arrays inside it, they were reloaded
    for every particle: the compiler cannot rule out that ``out`` is one of them), so the loop over a block's
    particles vectorises. Releases the GIL."""
    g00, g01, g02 = gain[0, 0], gain[0, 1], gain[0, 2]
    g10, g11, g12 = gain[1, 0], gain[1, 1], gain[1, 2]
    g20, g21, g22 = gain[2, 0], gain[2, 1], gain[2, 2]
    f00, f10, f11, f20, f21, f22 = factor[0, 0], factor[1, 0], factor[1, 1], factor[2, 0], factor[2, 1], factor[2, 2]
    y0, y1, y2 = reading[0], reading[1], reading[2]
    drawing = stream.size > 0
    block_normals = np.empty((3, BLOCK)) if drawing else np.empty((3, 0))
    rejected = np.empty((2, 3 * BLOCK + 1), dtype=np.int64) if drawing else np.empty((2, 0), dtype=np.int64)
    layer_k, layer_w, layer_f = ZIGGURAT
    signed_k, signed_w = ZIGGURAT_SIGNED
    first, second, total = (0.0,) * 6, _ZERO_SUMS, 0.0
    for block in range(start, stop, BLOCK):
        block_stop = min(block + BLOCK, stop)
        m = block_stop - block
        if drawing:
            fill_block(stream, block_normals, 3, 0, m, layer_k, layer_w, layer_f, signed_k, signed_w, rejected)
            e0_row, e1_row, e2_row = block_normals[0, :m], block_normals[1, :m], block_normals[2, :m]
        else:
            e0_row, e1_row = normals[0, block:block_stop], normals[1, block:block_stop]
            e2_row = normals[2, block:block_stop]
        for r in range(3):
            source, target = state[r, block:block_stop], out[r, block:block_stop]
            for k in range(m):
                target[k] = source[k]
        v0_row, v1_row, v2_row = state[3, block:block_stop], state[4, block:block_stop], state[5, block:block_stop]
        o0_row, o1_row, o2_row = out[3, block:block_stop], out[4, block:block_stop], out[5, block:block_stop]
        for k in range(m):
            e0, e1, e2 = e0_row[k], e1_row[k], e2_row[k]
            v0, v1, v2 = v0_row[k], v1_row[k], v2_row[k]
            i0 = y0 + f00 * e0 - v0
            i1 = y1 + (f10 * e0 + f11 * e1) - v1
            i2 = y2 + (f20 * e0 + f21 * e1 + f22 * e2) - v2
            o0_row[k] = v0 + (g00 * i0 + g01 * i1 + g02 * i2)
            o1_row[k] = v1 + (g10 * i0 + g11 * i1 + g12 * i2)
            o2_row[k] = v2 + (g20 * i0 + g21 * i1 + g22 * i2)
        first, second, total = _sum_moments_block(out, weights, shift, block, block_stop, first, second, total)
    for r in range(6):
        moment_sums[r] = first[r]
    for k in range(21):
        moment_sums[6 + k] = second[k]
    moment_sums[27] = total


@njit(cache=True, inline="always")
def _sum_moments_block(state: np.ndarray, weights: np.ndarray, shift: np.ndarray, start: int, stop: int,
                       first: tuple, second: tuple, total: float) -> tuple[tuple, tuple, float]:
    """The running shifted moment sums ``S₁ += Σ w_l (x_l - s)`` (6), ``S₂ += Σ w_l (x_l - s)(x_l - s)ᵀ`` (21, by
    :func:`_add_moments`) and ``Σ w_l`` over the particles ``start <= l < stop``, as scalars (tuples) the compiler
    keeps in registers."""
    origin = (shift[0], shift[1], shift[2], shift[3], shift[4], shift[5])
    for l in range(start, stop):  # noqa: E741
        e = weights[l]
        total += e
        first, second = _add_moments(state, l, e, origin, first, second)
    return first, second, total


# ----------------------------------------------------------------------------------------------
# Compile (or load from the cache) before the first reading
# ----------------------------------------------------------------------------------------------


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def warm_up(terrain=None) -> float:
    """Run every kernel once on a few particles with the argument types the filters pass (the published cloud
    and log weights read-only, the map's coefficients read-only), so that a flight's first reading never waits
    for a compile; returns the wall time, s (a first start compiles, seconds; later starts load the cache)."""
    start = time.perf_counter()
    rng = np.random.default_rng(0)
    n = 8
    state = np.zeros((6, n))
    state[0] = state[1] = np.linspace(0.0, 30.0, n)
    state = _read_only(state)
    out = np.empty((6, n))
    log_w = _read_only(np.full(n, -math.log(n)))
    weights = _read_only(np.full(n, 1.0 / n))
    candidate, means, new_weights, new_log_w = np.empty(n), np.empty(n), np.full(n, 1.0 / n), np.empty(n)
    sums = np.empty(3)
    if terrain is not None and hasattr(terrain, "bspline_coefficients"):
        coefficients, grid = terrain.bspline_coefficients, grid_parameters(terrain)
    else:
        coefficients = _read_only(np.zeros((6, 6)))
        grid = np.array([0.0, 30.0, 0.0, 30.0, 10.0, 10.0, 4.0, 4.0, math.nan])
    transition, drift = np.eye(6), np.zeros(6)
    for rows in (np.arange(6, dtype=np.int64), np.array([0, 1, 3, 4, 5], dtype=np.int64)):
        normals = standard_normals(rng, np.empty((rows.size, n)))
        g = noise_map(np.eye(rows.size), rows, 0.0)
        predict(state, transition, drift, g, normals, out)
        # (the range kernel through its Python wrapper; the filter's weights are read-only, the bootstrap's, a
        # benchmark's, are not: compiled when it runs)
        predict_and_weigh_altitude(state, transition, drift, g, normals, coefficients, grid, 100.0, 2.0, 1.0,
                                   rows.size == 5, log_w, weights, out, candidate, means, sums, NO_STREAM)
        with BorrowedStream(rng) as stream:  # the kernels drawing their own normals
            assert stream is not None
            predict_and_weigh_altitude(state, transition, drift, g, normals[:, :0], coefficients, grid, 100.0,
                                       2.0, 1.0, rows.size == 5, log_w, weights, out, candidate, means, sums,
                                       stream)
    peak = weigh_altitude(state, np.zeros(n), 0.0, 2.0, 1.0, True, log_w, weights, candidate, means, sums)
    weigh_altitude(out, np.zeros(n), 0.0, 2.0, 1.0, True, log_w, weights, candidate, means, sums)
    mean, cov = np.empty(6), np.empty((6, 6))
    for cloud in (state, out):
        normalise_and_moments(candidate, peak, cloud, np.zeros(6), new_weights, new_log_w, mean, cov)
        total, _ = exponential_sums_range(candidate, peak, new_weights, 0, n)  # the chunked path's kernels
        moment_sums = np.empty((1, 27))[0]
        normalise_and_sum_moments_range(candidate, peak, cloud, np.zeros(6), new_weights, new_log_w, total, 0, n,
                                        moment_sums)
        moments_from_sums(moment_sums, total, np.zeros(6), mean, cov)
    ess = normalise(candidate, peak, new_weights, new_log_w)
    ancestors = np.empty(n, dtype=np.int64)
    systematic_ancestors(weights, 0.5, ancestors)
    systematic_ancestors(new_weights, 0.5, ancestors)
    for q in (0, 2, 3):
        gather_and_jitter(state, ancestors, np.eye(max(q, 1)), standard_normals(rng, np.empty((q, n))), out)
        gather_and_jitter_range(state, ancestors, np.eye(max(q, 1)), standard_normals(rng, np.empty((q, n))), out,
                                0, n)
    weighted_moments(state, weights, mean, cov)
    weighted_moments(state, new_weights, mean, cov)
    published_mean = _read_only(np.zeros(6))  # the filter's shift: the cached (read-only) mean
    sums = velocity_update(state, np.eye(3), np.zeros(3), np.eye(3), standard_normals(rng, np.empty((3, n))), out,
                           NO_STREAM, weights, published_mean)
    with BorrowedStream(rng) as stream:
        assert stream is not None
        velocity_update(state, np.eye(3), np.zeros(3), np.eye(3), np.empty((3, 0)), out, stream, weights,
                        published_mean)
    moments_from_sums(sums, sums[27], published_mean, mean, cov)

    elapsed = time.perf_counter() - start
    logger.info("particle-filter kernels ready in %.2f s (ESS check %.1f)", elapsed, ess)
    return elapsed
