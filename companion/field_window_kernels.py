r"""Compiled (numba) evaluation of the information field's window: the MPC's scenario points in, the five smoothed
slope moments (and their derivatives along north and east) out.

The field of :mod:`companion.field_window` at a point ``(n, e)`` is the blend of its two slots,

.. math::  E[m](n, e) = \sum_{s = 0, 1} w_s\, S_s(n, e),\qquad
           S_s(n, e) = \sum_{a=0}^{3} \sum_{b=0}^{3} C_s[m, i + a, j + b]\, \big(w_a(u)\, w_b(v)\big),

with the slot's origin ``(n_s, e_s)`` and inverse node spacing ``ρ_s``: the local node coordinates
``ξ = (n - n_s) ρ_s``, ``η = (e - e_s) ρ_s``, the cell ``i = min(max(⌊ξ⌋, 0), K - 1)`` and ``u = min(max(ξ - i, 0), 1)``
(``K`` cells across; ``j, v`` from ``η`` alike: a point outside the window is clamped to it), the uniform cubic
B-spline weights ``w(u) = (1, u, u², u³) P`` (:data:`terrain.terrain_map.CUBIC_BSPLINE_POWER_MATRIX`). The derivatives:

.. math::  \partial_n E[m] = \sum_s w_s ρ_s\, 1[0 < ξ - i < 1] \sum_{a,b} C_s[m, i+a, j+b]\, w'_a(u)\, w_b(v)

(and ``∂_e`` with ``w_a(u) w'_b(v)``), ``w'(u) = (0, 1, 2u, 3u²) P``; zero where the point is clamped. A slot of
weight exactly 0 is skipped (it adds exactly 0).

The value is summed in the order of the CasADi expression it replaced (``benchmarks/mpc_solver_variants.py``,
the ``gather`` field): each weight ``((P_0a + P_1a u) + P_2a u²) + P_3a u³``, the 16 products ``C (w_a w_b)`` added
row by row, then the slots; so the values agree with it to rounding (measured 2e-16 of the largest moment).

Arrays: ``coefficients`` (2, 5 (K+3)²) float64, row ``s`` slot ``s``'s coefficients flat ``m (K+3)² + a (K+3) + b``;
``slots`` (8,) ``(n_s, e_s, ρ_s, w_s)`` per slot; points (P,); outputs (P, 5) C-order, which is CasADi's
column-major (5, P). ``@njit(cache=True)``: compiled once per install, loaded from ``__pycache__`` afterwards.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

from dualnav.terrain.terrain_map import CUBIC_BSPLINE_POWER_MATRIX

__all__ = ["window_moments", "window_moments_and_gradient", "warm_up"]

_P = CUBIC_BSPLINE_POWER_MATRIX


@njit(cache=True, inline="always")
def _cell(xi: float, n_cells: int) -> tuple[int, float, float]:
    """``(i, u, 1[0 < ξ - i < 1])``: the clamped cell, the clamped local coordinate, whether ``u`` moves with ``ξ``."""
    cell = min(max(math.floor(xi), 0.0), n_cells - 1.0)
    offset = xi - cell
    u = min(max(offset, 0.0), 1.0)
    return int(cell), u, 1.0 if 0.0 < offset < 1.0 else 0.0


@njit(cache=True, inline="always")
def _weights(u: float, p: np.ndarray) -> tuple[float, float, float, float]:
    """``w_a(u) = ((P_0a + P_1a u) + P_2a u²) + P_3a u³``."""
    u2 = u * u
    u3 = u2 * u
    return (((p[0, 0] + p[1, 0] * u) + p[2, 0] * u2) + p[3, 0] * u3,
            ((p[0, 1] + p[1, 1] * u) + p[2, 1] * u2) + p[3, 1] * u3,
            ((p[0, 2] + p[1, 2] * u) + p[2, 2] * u2) + p[3, 2] * u3,
            ((p[0, 3] + p[1, 3] * u) + p[2, 3] * u2) + p[3, 3] * u3)


@njit(cache=True, inline="always")
def _weight_derivatives(u: float, p: np.ndarray) -> tuple[float, float, float, float]:
    """``w'_a(u) = P_1a + 2 P_2a u + 3 P_3a u²``."""
    u2 = u * u
    return (p[1, 0] + 2.0 * p[2, 0] * u + 3.0 * p[3, 0] * u2, p[1, 1] + 2.0 * p[2, 1] * u + 3.0 * p[3, 1] * u2,
            p[1, 2] + 2.0 * p[2, 2] * u + 3.0 * p[3, 2] * u2, p[1, 3] + 2.0 * p[2, 3] * u + 3.0 * p[3, 3] * u2)


@njit(cache=True)
def _evaluate(coefficients: np.ndarray, slots: np.ndarray, n_cells: int, north: np.ndarray, east: np.ndarray,
              power: np.ndarray, values: np.ndarray, d_north: np.ndarray, d_east: np.ndarray, gradient: bool) -> None:
    """The module docstring's sums into ``values`` and, with ``gradient``, ``d_north``, ``d_east`` (each (P, 5))."""
    side = n_cells + 3
    block = side * side
    n_points = north.size
    for k in range(n_points):
        for m in range(5):
            values[k, m] = 0.0
            if gradient:
                d_north[k, m] = 0.0
                d_east[k, m] = 0.0
    for s in range(2):
        weight = slots[4 * s + 3]
        if weight == 0.0:
            continue
        origin_n, origin_e, inverse_spacing = slots[4 * s], slots[4 * s + 1], slots[4 * s + 2]
        c = coefficients[s]
        for k in range(n_points):
            i, u, moves_n = _cell((north[k] - origin_n) * inverse_spacing, n_cells)
            j, v, moves_e = _cell((east[k] - origin_e) * inverse_spacing, n_cells)
            wu = _weights(u, power)
            wv = _weights(v, power)
            if gradient:
                du = _weight_derivatives(u, power)
                dv = _weight_derivatives(v, power)
            for m in range(5):
                first = m * block + i * side + j
                value = 0.0
                slope_n = 0.0
                slope_e = 0.0
                for a in range(4):
                    row = first + a * side
                    for b in range(4):
                        coefficient = c[row + b]
                        value += coefficient * (wu[a] * wv[b])
                        if gradient:
                            slope_n += coefficient * (du[a] * wv[b])
                            slope_e += coefficient * (wu[a] * dv[b])
                values[k, m] += weight * value
                if gradient:
                    d_north[k, m] += weight * inverse_spacing * moves_n * slope_n
                    d_east[k, m] += weight * inverse_spacing * moves_e * slope_e


def window_moments(coefficients: np.ndarray, slots: np.ndarray, n_cells: int, north: np.ndarray, east: np.ndarray,
                   values: np.ndarray) -> None:
    """``values[k] = E[m](north[k], east[k])`` (P, 5) (module docstring)."""
    _evaluate(coefficients, slots, n_cells, north, east, _P, values, values, values, False)


def window_moments_and_gradient(coefficients: np.ndarray, slots: np.ndarray, n_cells: int, north: np.ndarray,
                                east: np.ndarray, values: np.ndarray, d_north: np.ndarray, d_east: np.ndarray) -> None:
    """:func:`window_moments` and ``∂_n E[m]``, ``∂_e E[m]`` at the same points (each (P, 5))."""
    _evaluate(coefficients, slots, n_cells, north, east, _P, values, d_north, d_east, True)


def warm_up() -> float:
    """Compile (or load from the cache) before the first solve, for the argument types the solver passes (the
    points read-only, as CasADi's input buffers are, or writable); returns the wall time, s."""
    started = time.perf_counter()
    coefficients, slots = np.zeros((2, 5 * 25)), np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 0.0])
    writable = np.array([0.5, 1.5])
    read_only = writable.copy()
    read_only.setflags(write=False)
    out = [np.empty((2, 5)) for _ in range(3)]
    for points in (writable, read_only):
        window_moments(coefficients, slots, 2, points, points, out[0])
        window_moments_and_gradient(coefficients, slots, 2, points, points, *out)
    return time.perf_counter() - started
