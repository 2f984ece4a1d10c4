"""A terrain elevation map on a local NED grid, with a C² bicubic spline interpolant.

The map holds elevations above mean sea level on a regular grid of the local frame (docs/design.md, 'Conventions'):

- ``north_m``: ``(nr,)`` strictly ascending, evenly spaced, metres north of the map origin;
- ``east_m``: ``(nc,)`` strictly ascending, evenly spaced, metres east of the map origin;
- ``elevation_m``: ``(nr, nc)``, ``elevation_m[i, j]`` is the elevation at ``(north_m[i], east_m[j])``.

Interpolant
-----------
The surface is the tensor-product cubic B-spline that interpolates every grid value, with the
*not-a-knot* end condition on both axes (the same surface as
``scipy.interpolate.RectBivariateSpline(north_m, east_m, elevation_m, kx=3, ky=3, s=0)``, stored in a
uniform-knot form that is cheap to evaluate). With grid spacing ``h_n``, ``h_e`` and uniform knots
``t_k = x_0 + (k - 3) h`` (``k = 0 .. n + 5``, so ``n + 2`` basis functions per axis),

.. math::

    h_m(n, e) = \\sum_{a=0}^{n_r+1} \\sum_{b=0}^{n_c+1} C_{ab} B_a(n) B_b(e),

where ``B_a`` is the uniform cubic B-spline supported on ``[t_a, t_{a+4}]``. On the grid cell
``[x_i, x_{i+1}]`` with local coordinate ``u = (x - x_i)/h`` only ``B_i .. B_{i+3}`` are non-zero,
with weights

.. math::

    w(u) = \\tfrac16 \\big((1-u)^3,\\; 3u^3 - 6u^2 + 4,\\; -3u^3 + 3u^2 + 3u + 1,\\; u^3\\big),

so a value is ``w(u_n)ᵀ C[i:i+4, j:j+4] w(u_e)`` (16 coefficients per point) and a gradient uses
``w'(u)/h`` in one factor. The coefficients solve, per axis, ``(c_{k-1} + 4 c_k + c_{k+1})/6 = f_k``
at every grid point plus the not-a-knot rows ``c_0 - 4c_1 + 6c_2 - 4c_3 + c_4 = 0`` (zero jump of
the third derivative at the second and the penultimate grid point). The spline is C² everywhere,
and its error for a smooth surface is ``O(h⁴)`` in value and ``O(h³)`` in gradient.

Sea level
---------
With ``sea_level_m = s`` the altimeter sees the water surface, not the sea floor: the grid values are
``g = max(f, s)`` and the surface is

.. math::

    h_s(n, e) = \\max\\big(h_m(n, e),\\, s\\big), \\qquad
    \\nabla h_s = \\nabla h_m \\text{ where } h_m > s, \\quad 0 \\text{ where } h_m \\le s,

with ``h_m`` the interpolating spline of ``g``. The interpolating spline of a steep coast rings:
across a 500 m cliff in one cell it dips 54 m below the water (96 m for a cliff ringed round an
island), so the floor is what keeps the altimeter truth and the filter's likelihood above the
water. ``h_s`` still interpolates every grid value exactly (``g ≥ s`` at the nodes), is ``≥ s``
everywhere, and is C² except along the waterline ``h_m = s``, where it has a kink, as a real coast
has (land slope meeting flat water). Clamping the B-spline coefficients instead
(``C' = max(C, s)``, a convex combination so also ``≥ s``, and C²) was measured and rejected: it
moves grid values next to the coast by up to 122 m on the one-cell cliff and 283 m round the
island (``docs/maps.md``). The floor costs one comparison per evaluated point, paid only by maps
that have a sea level.

Outside the extent
------------------
- numpy queries (:meth:`TerrainMap.elevation`, :meth:`TerrainMap.elevation_and_gradient`) return
  NaN outside the closed rectangle :attr:`TerrainMap.extent`: no silent garbage; callers decide
  what an off-map point means.
- the CasADi function (:meth:`TerrainMap.casadi_function`) clamps its inputs to the extent before
  evaluating the same spline (constant extension along the outward normal, zero derivative across
  the border), because a solver needs finite values everywhere.

Geodetic origin and projection
------------------------------
A map made from a geodetic DEM records the geodetic point of its local origin
(:class:`GeodeticOrigin`). Local coordinates relate to latitude and longitude through the
equirectangular projection around that origin with the WGS84 radii of curvature there
(:func:`geodetic_to_local`, :func:`local_to_geodetic`):

.. math::

    n = M(\\varphi_0)(\\varphi - \\varphi_0), \\qquad e = N(\\varphi_0)\\cos\\varphi_0\\,(\\lambda - \\lambda_0),

``M = a(1-e^2)/(1-e^2\\sin^2\\varphi_0)^{3/2}``, ``N = a/(1-e^2\\sin^2\\varphi_0)^{1/2}``. It is exact at
the origin; the east scale drifts with latitude by about ``tan(φ0)·Δφ`` (0.4 % at 30 km north of a
45° origin), which is fine for the km-scale maps used here. Because the projection is linear in
latitude and longitude, a regular latitude/longitude grid becomes a regular local grid exactly.

Import as ``from terrain import TerrainMap, GeodeticOrigin, TerrainError``.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass

import casadi
import numpy as np
from scipy.linalg import solve_banded

logger = logging.getLogger(__name__)

MIN_GRID_POINTS = 4
"""Smallest grid size per axis (a single bicubic piece needs 4 points)."""

UNIFORM_SPACING_RTOL = 1e-6
"""Relative tolerance on the spacing of a grid axis for it to count as evenly spaced."""

EVALUATION_CHUNK = 8192
"""Points per block in the numpy evaluation (keeps the 16 gathered ``(chunk,)`` coefficient rows and the temporaries
in cache and each temporary, 64 KiB, under malloc's mmap threshold; measured best of 2048..32768: 16384 is faster for
values alone on 10⁶ points, but 2x slower for gradients on 10⁵). Changing it can change the last bit of a gradient:
a block of one point takes another BLAS path for its weight derivatives (measured; values were not affected)."""

WGS84_A_M = 6378137.0
"""WGS84 semi-major axis, metres."""

WGS84_E2 = 6.69437999014e-3
"""WGS84 first eccentricity squared."""


class TerrainError(ValueError):
    """A terrain map or file is unusable; the message names the file (or value) and the problem."""


@dataclass(frozen=True)
class GeodeticOrigin:
    """Geodetic point of a local NED origin: WGS84 latitude and longitude in degrees, altitude in metres."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.lat_deg, self.lon_deg, self.alt_m)):
            raise TerrainError(f"GeodeticOrigin: non-finite value in {self!r}")
        if not -90.0 < self.lat_deg < 90.0:
            raise TerrainError(f"GeodeticOrigin: latitude {self.lat_deg} deg outside (-90, 90)")
        if not -180.0 <= self.lon_deg <= 360.0:
            raise TerrainError(f"GeodeticOrigin: longitude {self.lon_deg} deg outside [-180, 360]")


# --------------------------------------------------------------------------------------------------
# Projection (pure functions)
# --------------------------------------------------------------------------------------------------


def metres_per_radian(lat0_deg: float) -> tuple[float, float]:
    """WGS84 metres per radian of latitude and of longitude at latitude ``lat0_deg``.

    Returns ``(M, N cos φ0)``: the meridian radius of curvature
    ``M = a(1-e²)/(1-e² sin²φ0)^{3/2}`` and the parallel radius ``N cos φ0`` with
    ``N = a/(1-e² sin²φ0)^{1/2}``.
    """
    phi0 = math.radians(lat0_deg)
    w2 = 1.0 - WGS84_E2 * math.sin(phi0) ** 2
    meridian = WGS84_A_M * (1.0 - WGS84_E2) / w2**1.5
    normal = WGS84_A_M / math.sqrt(w2)
    return meridian, normal * math.cos(phi0)


def geodetic_to_local(lat_deg, lon_deg, origin: GeodeticOrigin) -> tuple[np.ndarray, np.ndarray]:
    """Equirectangular projection around ``origin``: ``(lat, lon)`` degrees -> ``(north, east)`` metres.

    ``n = M(φ0)(φ - φ0)``, ``e = N(φ0) cos φ0 (λ - λ0)`` (see the module docstring); arrays broadcast.
    """
    m_lat, m_lon = metres_per_radian(origin.lat_deg)
    north = m_lat * np.radians(np.asarray(lat_deg, dtype=float) - origin.lat_deg)
    east = m_lon * np.radians(np.asarray(lon_deg, dtype=float) - origin.lon_deg)
    return north, east


def local_to_geodetic(north_m, east_m, origin: GeodeticOrigin) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`geodetic_to_local`: ``(north, east)`` metres -> ``(lat, lon)`` degrees."""
    m_lat, m_lon = metres_per_radian(origin.lat_deg)
    lat = origin.lat_deg + np.degrees(np.asarray(north_m, dtype=float) / m_lat)
    lon = origin.lon_deg + np.degrees(np.asarray(east_m, dtype=float) / m_lon)
    return lat, lon


# --------------------------------------------------------------------------------------------------
# Uniform cubic B-spline (pure functions)
# --------------------------------------------------------------------------------------------------


CUBIC_BSPLINE_POWER_MATRIX = np.array(
    [[1.0, 4.0, 1.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]]
) / 6.0
"""``(4, 4)``: row ``p`` holds the coefficients of ``u**p`` in the four uniform cubic B-spline weights."""


def _powers(u: np.ndarray) -> np.ndarray:
    """``(N,)`` -> ``(N, 4)`` columns ``1, u, u², u³``."""
    powers = np.empty((u.size, 4))
    powers[:, 0] = 1.0
    powers[:, 1] = u
    np.multiply(u, u, out=powers[:, 2])
    np.multiply(powers[:, 2], u, out=powers[:, 3])
    return powers


def cubic_bspline_weights(u: np.ndarray) -> np.ndarray:
    """Uniform cubic B-spline weights on a cell: ``u`` ``(N,)`` in [0, 1] -> ``(N, 4)``.

    ``w(u) = ((1-u)³, 3u³ - 6u² + 4, -3u³ + 3u² + 3u + 1, u³) / 6 = (1, u, u², u³) P`` with
    ``P`` = :data:`CUBIC_BSPLINE_POWER_MATRIX`; the rows sum to 1.
    """
    return _powers(np.ravel(u)) @ CUBIC_BSPLINE_POWER_MATRIX


def cubic_bspline_weight_derivatives(u: np.ndarray) -> np.ndarray:
    """Derivatives ``dw/du`` of :func:`cubic_bspline_weights`: ``(N,)`` -> ``(N, 4)``; the rows sum to 0.

    ``w'(u) = (-(1-u)², 3u² - 4u, -3u² + 2u + 1, u²) / 2 = (1, 2u, 3u²) P[1:]``.
    """
    powers = _powers(np.ravel(u))[:, :3] * np.array([1.0, 2.0, 3.0])
    return powers @ CUBIC_BSPLINE_POWER_MATRIX[1:]


def _dot4(x, w, out: np.ndarray, scratch: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """``out = (x0 w0 + x2 w2) + (x1 w1 + x3 w3)`` elementwise over four rows ``x[k]``, ``w[k]`` (each ``(N,)``)."""
    s0, s1 = scratch
    np.multiply(x[0], w[0], out=out)
    out += np.multiply(x[2], w[2], out=s0)
    np.multiply(x[1], w[1], out=s0)
    s0 += np.multiply(x[3], w[3], out=s1)
    out += s0
    return out


def _dot4_scalar(x: list[float], w: list[float]) -> float:
    """:func:`_dot4` on Python floats: ``(x0 w0 + x2 w2) + (x1 w1 + x3 w3)``, the same operations in the same order."""
    return (x[0] * w[0] + x[2] * w[2]) + (x[1] * w[1] + x[3] * w[3])


def _cell_coordinate(x: float, x0: float, spacing: float, n_points: int) -> tuple[int, float]:
    """:meth:`TerrainMap._cell_coordinates` for one point: ``i = clip(floor(s), 0, n - 2)``,
    ``u = clip(s - i, 0, 1)``, ``s = (x - x0)/h``."""
    s = (x - x0) / spacing
    i = float(min(max(math.floor(s), 0), n_points - 2))
    return int(i), min(max(s - i, 0.0), 1.0)


def uniform_knots(x0: float, spacing: float, n_points: int) -> np.ndarray:
    """Knots ``t_k = x0 + (k - 3) spacing``, ``k = 0 .. n_points + 5``: ``(n_points + 6,)``.

    With these knots the ``n_points + 2`` cubic B-splines span the cubic splines with a knot at every
    grid point ``x0 + i spacing`` on ``[x0, x0 + (n_points - 1) spacing]``.
    """
    return x0 + spacing * (np.arange(n_points + 6, dtype=float) - 3.0)


def not_a_knot_coefficients(values: np.ndarray, axis: int) -> np.ndarray:
    """Uniform cubic B-spline coefficients interpolating ``values`` along ``axis`` (not-a-knot ends).

    ``values`` has ``n >= 4`` entries along ``axis``; the result has ``n + 2`` there. Solves the banded
    system (rows scaled by 6)

    - row 0: ``c_0 - 4c_1 + 6c_2 - 4c_3 + c_4 = 0``,
    - rows ``k = 1..n``: ``c_{k-1} + 4c_k + c_{k+1} = 6 f_{k-1}``,
    - row ``n+1``: ``c_{n-3} - 4c_{n-2} + 6c_{n-1} - 4c_n + c_{n+1} = 0``,

    for every other index of ``values`` at once (LAPACK ``gbsv``, partial pivoting).
    """
    f = np.moveaxis(np.asarray(values, dtype=float), axis, 0)
    n = f.shape[0]
    if n < MIN_GRID_POINTS:
        raise TerrainError(f"not_a_knot_coefficients: need at least {MIN_GRID_POINTS} points, got {n}")
    m = n + 2
    half_band = 4
    banded = np.zeros((2 * half_band + 1, m))  # banded[half_band + row - col, col] = matrix[row, col]
    end_row = np.array([1.0, -4.0, 6.0, -4.0, 1.0])
    first_cols = np.arange(5)
    banded[half_band - first_cols, first_cols] = end_row
    last_cols = np.arange(m - 5, m)
    banded[half_band + (m - 1) - last_cols, last_cols] = end_row
    k = np.arange(1, n + 1)
    banded[half_band + 1, k - 1] = 1.0
    banded[half_band, k] = 4.0
    banded[half_band - 1, k + 1] = 1.0
    rhs = np.zeros((m,) + f.shape[1:])
    rhs[1 : n + 1] = 6.0 * f
    coefficients = solve_banded((half_band, half_band), banded, rhs.reshape(m, -1), check_finite=False)
    return np.moveaxis(coefficients.reshape(rhs.shape), 0, axis)


def bicubic_coefficients(elevation_m: np.ndarray) -> np.ndarray:
    """Tensor-product not-a-knot coefficients: ``(nr, nc)`` grid values -> ``(nr + 2, nc + 2)``."""
    return not_a_knot_coefficients(not_a_knot_coefficients(elevation_m, axis=0), axis=1)


def _check_axis(values, label: str, name: str) -> tuple[np.ndarray, float]:
    """Validate one grid axis; return it as a read-only float array and its spacing."""
    axis = np.array(values, dtype=float)
    if axis.ndim != 1:
        raise TerrainError(f"{name}: {label} must be 1-D, got shape {axis.shape}")
    if axis.size < MIN_GRID_POINTS:
        raise TerrainError(f"{name}: grid too small, {label} has {axis.size} points (need >= {MIN_GRID_POINTS})")
    if not np.all(np.isfinite(axis)):
        raise TerrainError(f"{name}: non-finite values in {label}")
    steps = np.diff(axis)
    if not np.all(steps > 0.0):
        raise TerrainError(f"{name}: {label} is not strictly ascending")
    spacing = (axis[-1] - axis[0]) / (axis.size - 1)
    if not np.allclose(steps, spacing, rtol=UNIFORM_SPACING_RTOL, atol=0.0):
        raise TerrainError(f"{name}: {label} is not evenly spaced (steps {steps.min():g}..{steps.max():g} m)")
    axis.setflags(write=False)
    return axis, float(spacing)


def _floor_at_sea_level(out: list[np.ndarray], sea_level_m: float) -> None:
    """In place: ``h = max(h, s)``; where the spline was below ``s`` the gradient rows (if any) are 0."""
    if len(out) == 1:
        np.maximum(out[0], sea_level_m, out=out[0])
        return
    water = out[0] < sea_level_m
    np.maximum(out[0], sea_level_m, out=out[0])
    for gradient in out[1:]:
        np.copyto(gradient, 0.0, where=water)


class TerrainMap:
    """Elevation above MSL on a regular local NED grid, with a C² bicubic spline interpolant.

    Parameters
    ----------
    north_m : (nr,) array, strictly ascending and evenly spaced, metres.
    east_m : (nc,) array, strictly ascending and evenly spaced, metres.
    elevation_m : (nr, nc) array, metres above MSL; ``elevation_m[i, j]`` is at ``(north_m[i], east_m[j])``.
    name : label used in messages and logs.
    origin : geodetic point of the local origin, if known.
    sea_level_m : optional water surface, metres above MSL. The altimeter sees the surface over
        water: the grid becomes ``max(elevation, s)`` and every evaluation (numpy and CasADi) is
        ``max(spline, s)`` (module docstring, "Sea level").

    Raises :class:`TerrainError` on wrong shapes, non-finite values, uneven axes, or a grid smaller
    than 4 x 4. The arrays are copied and made read-only.
    """

    def __init__(
        self,
        north_m,
        east_m,
        elevation_m,
        name: str = "",
        origin: GeodeticOrigin | None = None,
        sea_level_m: float | None = None,
    ):
        label = name or "TerrainMap"
        self.name = name
        self.origin = origin
        if sea_level_m is not None and not math.isfinite(sea_level_m):
            raise TerrainError(f"{label}: sea_level_m must be finite (got {sea_level_m})")
        self.sea_level_m = None if sea_level_m is None else float(sea_level_m)
        self.north_m, self._d_north = _check_axis(north_m, "north_m", label)
        self.east_m, self._d_east = _check_axis(east_m, "east_m", label)
        self._extent = (float(self.north_m[0]), float(self.north_m[-1]), float(self.east_m[0]), float(self.east_m[-1]))
        elevation = np.array(elevation_m, dtype=float)
        expected = (self.north_m.size, self.east_m.size)
        if elevation.shape != expected:
            raise TerrainError(f"{label}: elevation_m has shape {elevation.shape}, expected {expected} (north, east)")
        if not np.all(np.isfinite(elevation)):
            bad = int(np.count_nonzero(~np.isfinite(elevation)))
            raise TerrainError(f"{label}: {bad} non-finite values in elevation_m")
        if self.sea_level_m is not None:
            elevation = np.maximum(elevation, self.sea_level_m)
        elevation.setflags(write=False)
        self.elevation_m = elevation
        coefficients = bicubic_coefficients(elevation)
        coefficients.setflags(write=False)
        self._coefficients = coefficients
        self._casadi_function: casadi.Function | None = None

    # ---------------------------------------------------------------------------------------------
    # Geometry
    # ---------------------------------------------------------------------------------------------

    @property
    def spacing_m(self) -> tuple[float, float]:
        """Grid spacing ``(d_north, d_east)`` in metres."""
        return self._d_north, self._d_east

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(north_min, north_max, east_min, east_max)`` in metres: where the map is defined."""
        return self._extent

    @property
    def bspline_coefficients(self) -> np.ndarray:
        """``(nr + 2, nc + 2)`` read-only coefficients ``C`` of the uniform-knot bicubic B-spline.

        With a sea level the map's surface is ``max(spline, sea_level_m)``, not the spline alone.
        """
        return self._coefficients

    @property
    def bspline_knots(self) -> tuple[np.ndarray, np.ndarray]:
        """Uniform knot vectors ``(north (nr + 6,), east (nc + 6,))`` matching :attr:`bspline_coefficients`."""
        return (
            uniform_knots(self.north_m[0], self._d_north, self.north_m.size),
            uniform_knots(self.east_m[0], self._d_east, self.east_m.size),
        )

    def contains(self, north, east) -> np.ndarray:
        """Boolean array (broadcast shape of the inputs): the point lies in the closed extent; NaN -> False."""
        north = np.asarray(north, dtype=float)
        east = np.asarray(east, dtype=float)
        n0, n1, e0, e1 = self.extent
        return (north >= n0) & (north <= n1) & (east >= e0) & (east <= e1)

    # ---------------------------------------------------------------------------------------------
    # numpy evaluation
    # ---------------------------------------------------------------------------------------------

    def elevation(self, north, east) -> np.ndarray:
        """Spline elevation (metres above MSL) at the points; same shape as the broadcast inputs, NaN outside.

        Scalar inputs give a numpy float.
        """
        return self._evaluate(north, east, with_gradient=False)[0]

    def elevation_at(self, north: float, east: float) -> float:
        """:meth:`elevation` at one point, as a Python float (NaN outside): the same operations in the same
        order on Python floats (the weights by the same numpy call on one point), so the value of
        ``elevation`` called on that one point, bit for bit, about eight times faster (the array path's fixed
        cost; the sim asks for the terrain under the vehicle twice per frame). Within a batch, ``elevation``'s
        weights come from one matrix product over all its points and may differ in the last bit."""
        n0, n1, e0, e1 = self._extent
        if not (n0 <= north <= n1 and e0 <= east <= e1):  # also False for NaN
            return math.nan
        i, u = _cell_coordinate(north, n0, self._d_north, self.north_m.size)
        j, v = _cell_coordinate(east, e0, self._d_east, self.east_m.size)
        wu = cubic_bspline_weights(np.array([u]))[0].tolist()
        wv = cubic_bspline_weights(np.array([v]))[0].tolist()
        patch = self._coefficients[i:i + 4, j:j + 4].tolist()
        along_east = [_dot4_scalar(row, wv) for row in patch]  # Σ_b C[i+a, j+b] wv_b
        value = _dot4_scalar(along_east, wu)
        if self.sea_level_m is not None and value < self.sea_level_m:
            return float(self.sea_level_m)
        return value

    def elevation_and_gradient(self, north, east) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(h, dh/dnorth, dh/deast)`` at the points, each the broadcast shape of the inputs; NaN outside."""
        h, dh_dnorth, dh_deast = self._evaluate(north, east, with_gradient=True)
        return h, dh_dnorth, dh_deast

    def _evaluate(self, north, east, with_gradient: bool) -> tuple[np.ndarray, ...]:
        north, east = np.broadcast_arrays(np.asarray(north, dtype=float), np.asarray(east, dtype=float))
        shape = north.shape
        north = north.ravel()
        east = east.ravel()
        n_out = 3 if with_gradient else 1
        results = [np.empty(north.size) for _ in range(n_out)]
        for start in range(0, north.size, EVALUATION_CHUNK):
            block = slice(start, start + EVALUATION_CHUNK)
            self._evaluate_block(north[block], east[block], [result[block] for result in results])
        return tuple(result.reshape(shape)[()] for result in results)

    def _evaluate_block(self, north: np.ndarray, east: np.ndarray, out: list[np.ndarray]) -> None:
        """Evaluate ``(N,)`` points into ``out`` (``[h]`` or ``[h, dh/dnorth, dh/deast]``, each ``(N,)``).

        ``h = Σ_ab wu_a C[i+a, j+b] wv_b``; ``dh/dn`` uses ``wu'/h_n``, ``dh/de`` uses ``wv'/h_e``.
        Structure of arrays: each of the 16 coefficients of the points' patches is gathered into
        its own ``(N,)`` row (one ``take`` from a shifted view of the flat coefficients), and the
        contractions are elementwise operations over those rows, in a fixed order: a 4-term
        product sum is ``(x0 w0 + x2 w2) + (x1 w1 + x3 w3)`` and the north contraction of the
        gradient runs ``a = 0..3`` in sequence (the order numpy's ``einsum`` used before on x86, so
        the values are bit for bit the same as that version's, and now fixed on every machine).
        """
        inside = self.contains(north, east)
        n0, _, e0, _ = self.extent
        rows, u = self._cell_coordinates(np.where(inside, north, n0), n0, self._d_north, self.north_m.size)
        cols, v = self._cell_coordinates(np.where(inside, east, e0), e0, self._d_east, self.east_m.size)
        row_length = self._coefficients.shape[1]
        flat = self._coefficients.ravel()
        first = rows * row_length + cols
        # patch[a][b][k] = C[rows[k] + a, cols[k] + b]
        patch = [[np.take(flat[a * row_length + b:], first) for b in range(4)] for a in range(4)]
        wu = cubic_bspline_weights(u).T  # (4, N)
        wv = cubic_bspline_weights(v).T
        n = first.size
        scratch = (np.empty(n), np.empty(n))
        along_east = [_dot4(patch[a], wv, np.empty(n), scratch) for a in range(4)]  # Σ_b C[i+a, j+b] wv_b
        _dot4(along_east, wu, out[0], scratch)
        if len(out) == 3:
            _dot4(along_east, cubic_bspline_weight_derivatives(u).T, out[1], scratch)
            out[1] /= self._d_north
            along_north = []  # Σ_a wu_a C[i+a, j+b], a in sequence
            for b in range(4):
                total = np.multiply(wu[0], patch[0][b])
                for a in range(1, 4):
                    total += np.multiply(wu[a], patch[a][b], out=scratch[0])
                along_north.append(total)
            _dot4(along_north, cubic_bspline_weight_derivatives(v).T, out[2], scratch)
            out[2] /= self._d_east
        if self.sea_level_m is not None:
            _floor_at_sea_level(out, self.sea_level_m)
        outside = ~inside
        for values in out:
            values[outside] = np.nan

    @staticmethod
    def _cell_coordinates(x: np.ndarray, x0: float, spacing: float, n_points: int) -> tuple[np.ndarray, np.ndarray]:
        """Cell index ``i`` in ``[0, n_points - 2]`` and local coordinate ``u = (x - x_i)/h`` in ``[0, 1]``."""
        s = (x - x0) / spacing
        i = np.clip(np.floor(s), 0, n_points - 2)
        return i.astype(np.intp), np.clip(s - i, 0.0, 1.0)

    # ---------------------------------------------------------------------------------------------
    # CasADi
    # ---------------------------------------------------------------------------------------------

    def casadi_function(self) -> casadi.Function:
        """CasADi ``Function('terrain_elevation', [north, east], [h])`` evaluating the same spline.

        Inputs are scalars; they are clamped to :attr:`extent` first (constant extension outside, zero
        derivative across the border). With a sea level the output is ``fmax(spline, sea_level_m)``.
        The function is differentiable by CasADi (the B-spline node has exact derivatives) and is
        created with ``never_inline`` so that calls on SX symbols become call nodes in the SX graph
        (the B-spline node itself has no SX form); for the same reason an MX graph using it can be
        expanded (``nlpsol(..., {"expand": True})`` works). Built once and cached.
        """
        if self._casadi_function is None:
            knots_north, knots_east = self.bspline_knots
            spline = casadi.Function.bspline(
                "terrain_bspline",
                [knots_north.tolist(), knots_east.tolist()],
                self._coefficients.ravel(order="F").tolist(),  # first (north) index fastest
                [3, 3],
                1,
                {"lookup_mode": ["exact", "exact"]},
            )
            north = casadi.MX.sym("north")
            east = casadi.MX.sym("east")
            n0, n1, e0, e1 = self.extent
            clamped = casadi.vertcat(casadi.fmin(casadi.fmax(north, n0), n1), casadi.fmin(casadi.fmax(east, e0), e1))
            h = spline(clamped)
            if self.sea_level_m is not None:
                h = casadi.fmax(h, self.sea_level_m)  # the water surface, as in the numpy evaluation
            self._casadi_function = casadi.Function(
                "terrain_elevation", [north, east], [h], ["north", "east"], ["h"], {"never_inline": True}
            )
        return self._casadi_function

    # ---------------------------------------------------------------------------------------------
    # Persistence and housekeeping
    # ---------------------------------------------------------------------------------------------

    def save_npz(self, path) -> None:
        """Write the map to ``path`` (exact name) in the format :func:`terrain.load_map` reads back.

        Keys: ``elevation_m (nr, nc)``, ``north_m (nr,)``, ``east_m (nc,)``, ``name`` (0-d string),
        if the origin is known, ``origin_lat_deg``, ``origin_lon_deg``, ``origin_alt_m``, and if a sea
        level is set, ``sea_level_m``.
        """
        arrays: dict[str, np.ndarray | np.generic] = {
            "elevation_m": self.elevation_m, "north_m": self.north_m, "east_m": self.east_m, "name": np.str_(self.name)
        }
        if self.origin is not None:
            arrays.update(
                origin_lat_deg=np.float64(self.origin.lat_deg),
                origin_lon_deg=np.float64(self.origin.lon_deg),
                origin_alt_m=np.float64(self.origin.alt_m),
            )
        if self.sea_level_m is not None:
            arrays["sea_level_m"] = np.float64(self.sea_level_m)
        with open(os.fspath(path), "wb") as stream:
            # numpy's stubs let **kwds stand for allow_pickle (no key here is; numpy 1.26's savez has none to pass)
            np.savez(stream, **arrays)  # type: ignore[arg-type]
        logger.info("saved terrain map %r to %s", self.name, os.fspath(path))

    def with_origin(self, origin: GeodeticOrigin | None) -> TerrainMap:
        """A copy of this map (same grid, values and sea level) that records a different geodetic origin."""
        return TerrainMap(
            self.north_m, self.east_m, self.elevation_m, name=self.name, origin=origin, sea_level_m=self.sea_level_m
        )

    def with_sea_level(self, sea_level_m: float | None) -> TerrainMap:
        """A copy of this map with the water surface at ``sea_level_m`` (None: this map as it is)."""
        if sea_level_m is None:
            return self
        return TerrainMap(
            self.north_m, self.east_m, self.elevation_m, name=self.name, origin=self.origin, sea_level_m=sea_level_m
        )

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_casadi_function"] = None  # rebuilt on demand in the receiving process
        return state

    def __setstate__(self, state: dict) -> None:
        state.setdefault("sea_level_m", None)  # pickles written before sea levels existed
        self.__dict__.update(state)
        for array in (self.north_m, self.east_m, self.elevation_m, self._coefficients):
            array.setflags(write=False)

    def __repr__(self) -> str:
        n0, n1, e0, e1 = self.extent
        return (
            f"TerrainMap(name={self.name!r}, shape={self.elevation_m.shape}, north {n0:g}..{n1:g} m, "
            f"east {e0:g}..{e1:g} m, spacing {self._d_north:g} x {self._d_east:g} m, origin={self.origin}"
            + ("" if self.sea_level_m is None else f", sea level {self.sea_level_m:g} m")
            + ")"
        )
