"""Compiled (numba) evaluation of the map's bicubic B-spline on structure-of-arrays points.

The same surface as :meth:`terrain.TerrainMap.elevation` and :meth:`~terrain.TerrainMap.elevation_and_gradient`
(module docstring of :mod:`terrain.terrain_map`): on the grid cell ``[x_i, x_{i+1}] x [y_j, y_{j+1}]`` with
local coordinates ``u = (n - n_i)/h_n``, ``v = (e - e_j)/h_e``,

.. math::

    h_m(n, e) = \\sum_{a=0}^{3} \\sum_{b=0}^{3} w_a(u)\\, C_{i+a, j+b}\\, w_b(v),\\qquad
    \\partial_n h_m = \\frac{1}{h_n} \\sum_{a,b} w'_a(u) C_{i+a,j+b} w_b(v),\\quad
    \\partial_e h_m = \\frac{1}{h_e} \\sum_{a,b} w_a(u) C_{i+a,j+b} w'_b(v),

``w(u) = ((1-u)³, 3u³ - 6u² + 4, -3u³ + 3u² + 3u + 1, u³)/6``, ``w'(u) = (-(1-u)², 3u² - 4u, -3u² + 2u + 1, u²)/2``,
the cell index ``i = clip(floor((n - n_0)/h_n), 0, n_r - 2)`` and ``u = clip((n - n_0)/h_n - i, 0, 1)`` (and the
same for the east axis). With a sea level ``s`` the value is ``max(h_m, s)`` and the gradient is 0 where
``h_m < s``; outside the closed extent every output is NaN (so the filter gives such a particle weight 0).

The arithmetic is the numpy path's up to the order of the sums (numpy contracts four-term rows pairwise,
here each row is a left-to-right sum over the weights times 6, and the total is multiplied by ``1/36``), so
values agree to rounding: the weights are non-negative and sum to 1, so the value is a convex combination of 16
coefficients and each path's rounding error is below about ``8 ε max|C|`` (``+ 2 ε |h|`` for the ``1/36``)
(ε = 2.2e-16: 1e-12 m for coefficients of 500 m); see tests/terrain/test_spline_kernels.py.

The map is passed as its coefficient array ``C`` (n_r + 2, n_c + 2) and a float64 vector of 9 grid
parameters from :func:`grid_parameters`: ``(n_0, n_1, e_0, e_1, h_n, h_e, n_r, n_c, s)`` with ``s = NaN``
for no sea level.

Compiled with ``cache=True`` (once per install, loaded from ``__pycache__`` afterwards) and without
``fastmath`` (which would let LLVM assume no NaN, and the off-map NaN is the contract).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["grid_parameters", "bicubic_value", "bicubic_point", "bicubic_block", "ELEVATION_BLOCK",
           "bicubic_value_and_gradient", "elevation", "elevation_and_gradient"]


def grid_parameters(terrain) -> np.ndarray:
    """``(n_0, n_1, e_0, e_1, h_n, h_e, n_r, n_c, s)`` (9,) float64 for a :class:`terrain.TerrainMap` (``s`` NaN
    without a sea level): the map as the kernels take it, beside ``terrain.bspline_coefficients``."""
    n0, n1, e0, e1 = terrain.extent
    d_north, d_east = terrain.spacing_m
    rows, cols = terrain.elevation_m.shape
    sea = math.nan if terrain.sea_level_m is None else float(terrain.sea_level_m)
    return np.array([n0, n1, e0, e1, d_north, d_east, rows, cols, sea], dtype=np.float64)


@njit(cache=True, inline="always")
def _weights(u: float) -> tuple[float, float, float, float]:
    """``w(u) = ((1-u)³, 3u³ - 6u² + 4, -3u³ + 3u² + 3u + 1, u³)/6``."""
    u2 = u * u
    u3 = u2 * u
    v = 1.0 - u
    return v * v * v / 6.0, (3.0 * u3 - 6.0 * u2 + 4.0) / 6.0, (-3.0 * u3 + 3.0 * u2 + 3.0 * u + 1.0) / 6.0, u3 / 6.0


@njit(cache=True, inline="always")
def _weight_derivatives(u: float) -> tuple[float, float, float, float]:
    """``w'(u) = (-(1-u)², 3u² - 4u, -3u² + 2u + 1, u²)/2``."""
    u2 = u * u
    v = 1.0 - u
    return -v * v / 2.0, (3.0 * u2 - 4.0 * u) / 2.0, (-3.0 * u2 + 2.0 * u + 1.0) / 2.0, u2 / 2.0


@njit(cache=True, inline="always")
def _cell(x: float, x0: float, spacing: float, n_points: float) -> tuple[int, float]:
    """Cell index ``i = clip(floor((x - x0)/h), 0, n - 2)`` and ``u = clip((x - x0)/h - i, 0, 1)``."""
    s = (x - x0) / spacing
    i = min(max(math.floor(s), 0.0), n_points - 2.0)
    return int(i), min(max(s - i, 0.0), 1.0)


@njit(cache=True, inline="always")
def _axis(s: float, last_cell: float) -> tuple[float, float]:
    """``(i, u)`` of :func:`_cell` as floats from the scaled coordinate ``s = (x - x0)/h``, the clips written as
    compares: the form the inner loop of :func:`bicubic_value` uses."""
    i = np.floor(s)  # a float (math.floor is an int: two conversions more)
    i = 0.0 if i < 0.0 else i
    i = last_cell if i > last_cell else i
    u = s - i
    u = 0.0 if u < 0.0 else u
    u = 1.0 if u > 1.0 else u
    return i, u


@njit(cache=True, inline="always")
def bicubic_point(coefficients: np.ndarray, n0: float, n1: float, e0: float, e1: float, d_north: float,
                  d_east: float, last_row: float, last_col: float, sea: float, north: float, east: float) -> float:
    """:func:`bicubic_value` with the grid parameters as scalars (the loops read them once, before the loop:
    read from ``grid`` at every point, the lookup took 40 % longer, measured: the compiler cannot rule out
    that the output array is ``grid`` and reloads it after every store). ``last_row = n_r - 2``,
    ``last_col = n_c - 2`` are the last cells.

    Evaluated as ``(Σ_a 6w_a(u) Σ_b C[i+a, j+b] 6w_b(v)) · (1/36)``: the weights without their ``1/6``
    (``6w(u) = ((1-u)³, 3u³ - 6u² + 4, -3u³ + 3u² + 3u + 1, u³)``; without ``fastmath`` a ``/ 6.0`` stays a
    division, and eight per point were a third of its time, measured) and one product by the rounded
    ``1/36`` at the end (two more roundings, relative: the bound of the module docstring grows by ``2 ε |h|``).
    ``u`` comes from ``s = (n - n_0)/h_n`` as on the numpy path (so the same ``u``), and ``v`` alike."""
    if not (n0 <= north <= n1 and e0 <= east <= e1):
        return math.nan
    fi, u = _axis((north - n0) / d_north, last_row)
    fj, v = _axis((east - e0) / d_east, last_col)
    i, j = int(fi), int(fj)
    u2 = u * u
    u3 = u2 * u
    um = 1.0 - u
    a0, a1, a2, a3 = um * um * um, 3.0 * u3 - 6.0 * u2 + 4.0, -3.0 * u3 + 3.0 * u2 + 3.0 * u + 1.0, u3
    v2 = v * v
    v3 = v2 * v
    vm = 1.0 - v
    b0, b1, b2, b3 = vm * vm * vm, 3.0 * v3 - 6.0 * v2 + 4.0, -3.0 * v3 + 3.0 * v2 + 3.0 * v + 1.0, v3
    r0 = (coefficients[i, j] * b0 + coefficients[i, j + 1] * b1 + coefficients[i, j + 2] * b2
          + coefficients[i, j + 3] * b3)
    r1 = (coefficients[i + 1, j] * b0 + coefficients[i + 1, j + 1] * b1 + coefficients[i + 1, j + 2] * b2
          + coefficients[i + 1, j + 3] * b3)
    r2 = (coefficients[i + 2, j] * b0 + coefficients[i + 2, j + 1] * b1 + coefficients[i + 2, j + 2] * b2
          + coefficients[i + 2, j + 3] * b3)
    r3 = (coefficients[i + 3, j] * b0 + coefficients[i + 3, j + 1] * b1 + coefficients[i + 3, j + 2] * b2
          + coefficients[i + 3, j + 3] * b3)
    value = (a0 * r0 + a1 * r1 + a2 * r2 + a3 * r3) * (1.0 / 36.0)
    if value < sea:  # a sea level above the spline: the water surface (never true for sea = NaN: no sea level)
        return sea
    return value


#: Points per block of :func:`elevation` (its scratch arrays, 10 KiB, stay in the level-1 cache).
ELEVATION_BLOCK = 128


@njit(cache=True, inline="always")
def bicubic_block(flat: np.ndarray, columns: int, n0: float, n1: float, e0: float, e1: float, d_north: float,
                  d_east: float, last_row: float, last_col: float, sea: float, north: np.ndarray, east: np.ndarray,
                  m: int, weights: np.ndarray, offsets: np.ndarray, inside: np.ndarray, out: np.ndarray) -> None:
    """``out[k] = h(north[k], east[k])`` for ``k < m`` (a block of points: :func:`bicubic_point`'s values bit for
    bit), in two loops: first the cells, the 6-scaled weights ``6w(u)``, ``6w(v)`` and the on-map factor (1, or NaN
    outside the closed extent) of every point, without branches (so LLVM vectorises it), into the scratch arrays
    ``weights`` (8, >= m), ``offsets`` (>= m, int64) and ``inside`` (>= m); then the 16 coefficients of each
    point's cell, from ``flat`` (the coefficients raveled, ``columns`` to a row), combined as in
    :func:`bicubic_point`. An off-map point reads cell (0, 0) and gets NaN. One loop doing both per point
    (:func:`bicubic_point` in a loop) took 2.05 ms at 10⁵ points against 1.13 ms so, measured."""
    for k in range(m):
        x, y = north[k], east[k]
        on_map = (n0 <= x) & (x <= n1) & (e0 <= y) & (y <= e1)
        fi, u = _axis((x - n0) / d_north, last_row)
        fj, v = _axis((y - e0) / d_east, last_col)
        fi = fi if on_map else 0.0
        fj = fj if on_map else 0.0
        u2 = u * u
        u3 = u2 * u
        um = 1.0 - u
        weights[0, k], weights[1, k] = um * um * um, 3.0 * u3 - 6.0 * u2 + 4.0
        weights[2, k], weights[3, k] = -3.0 * u3 + 3.0 * u2 + 3.0 * u + 1.0, u3
        v2 = v * v
        v3 = v2 * v
        vm = 1.0 - v
        weights[4, k], weights[5, k] = vm * vm * vm, 3.0 * v3 - 6.0 * v2 + 4.0
        weights[6, k], weights[7, k] = -3.0 * v3 + 3.0 * v2 + 3.0 * v + 1.0, v3
        offsets[k] = int(fi) * columns + int(fj)
        inside[k] = 1.0 if on_map else math.nan
    for k in range(m):
        p = offsets[k]
        b0, b1, b2, b3 = weights[4, k], weights[5, k], weights[6, k], weights[7, k]
        r0 = flat[p] * b0 + flat[p + 1] * b1 + flat[p + 2] * b2 + flat[p + 3] * b3
        p += columns
        r1 = flat[p] * b0 + flat[p + 1] * b1 + flat[p + 2] * b2 + flat[p + 3] * b3
        p += columns
        r2 = flat[p] * b0 + flat[p + 1] * b1 + flat[p + 2] * b2 + flat[p + 3] * b3
        p += columns
        r3 = flat[p] * b0 + flat[p + 1] * b1 + flat[p + 2] * b2 + flat[p + 3] * b3
        value = (weights[0, k] * r0 + weights[1, k] * r1 + weights[2, k] * r2 + weights[3, k] * r3) * (1.0 / 36.0)
        value = sea if value < sea else value  # never for sea = NaN (no sea level)
        out[k] = value * inside[k]


@njit(cache=True, inline="always")
def bicubic_value(coefficients: np.ndarray, grid: np.ndarray, north: float, east: float) -> float:
    """``h(n, e) = Σ_ab w_a(u) C[i+a, j+b] w_b(v)`` (``max(h, s)`` with a sea level), NaN outside the extent;
    :func:`bicubic_point` on the 9 grid parameters."""
    return bicubic_point(coefficients, grid[0], grid[1], grid[2], grid[3], grid[4], grid[5], grid[6] - 2.0,
                         grid[7] - 2.0, grid[8], north, east)


@njit(cache=True)
def bicubic_value_and_gradient(coefficients: np.ndarray, grid: np.ndarray, north: float,
                               east: float) -> tuple[float, float, float]:
    """``(h, ∂h/∂n, ∂h/∂e)`` at one point (module docstring); NaN outside, gradient 0 over water."""
    if not (grid[0] <= north <= grid[1] and grid[2] <= east <= grid[3]):
        return math.nan, math.nan, math.nan
    i, u = _cell(north, grid[0], grid[4], grid[6])
    j, v = _cell(east, grid[2], grid[5], grid[7])
    wu = _weights(u)
    wv = _weights(v)
    du = _weight_derivatives(u)
    dv = _weight_derivatives(v)
    value = 0.0
    d_north = 0.0
    d_east = 0.0
    for a in range(4):
        c0 = coefficients[i + a, j]
        c1 = coefficients[i + a, j + 1]
        c2 = coefficients[i + a, j + 2]
        c3 = coefficients[i + a, j + 3]
        row = c0 * wv[0] + c1 * wv[1] + c2 * wv[2] + c3 * wv[3]
        row_east = c0 * dv[0] + c1 * dv[1] + c2 * dv[2] + c3 * dv[3]
        value += wu[a] * row
        d_north += du[a] * row
        d_east += wu[a] * row_east
    sea = grid[8]
    if sea == sea and value < sea:
        return sea, 0.0, 0.0
    return value, d_north / grid[4], d_east / grid[5]


@njit(cache=True)
def elevation(coefficients: np.ndarray, grid: np.ndarray, north: np.ndarray, east: np.ndarray,
              out: np.ndarray) -> None:
    """``out[k] = h(north[k], east[k])`` (:func:`bicubic_value`) for 1-D arrays of one length, by blocks of
    :data:`ELEVATION_BLOCK` points (:func:`bicubic_block`; ``coefficients`` C-contiguous)."""
    n0, n1, e0, e1, d_north, d_east = grid[0], grid[1], grid[2], grid[3], grid[4], grid[5]
    last_row, last_col, sea = grid[6] - 2.0, grid[7] - 2.0, grid[8]
    flat, columns = coefficients.reshape(-1), coefficients.shape[1]
    weights = np.empty((8, ELEVATION_BLOCK))
    offsets = np.empty(ELEVATION_BLOCK, dtype=np.int64)
    inside = np.empty(ELEVATION_BLOCK)
    n = north.size
    for start in range(0, n, ELEVATION_BLOCK):
        stop = min(start + ELEVATION_BLOCK, n)
        bicubic_block(flat, columns, n0, n1, e0, e1, d_north, d_east, last_row, last_col, sea, north[start:stop],
                      east[start:stop], stop - start, weights, offsets, inside, out[start:stop])


@njit(cache=True)
def elevation_and_gradient(coefficients: np.ndarray, grid: np.ndarray, north: np.ndarray, east: np.ndarray,
                           out: np.ndarray) -> None:
    """``out[:, k] = (h, ∂h/∂n, ∂h/∂e)`` at ``(north[k], east[k])``; ``out`` is (3, K), one row per output."""
    for k in range(north.size):
        out[0, k], out[1, k], out[2, k] = bicubic_value_and_gradient(coefficients, grid, north[k], east[k])
