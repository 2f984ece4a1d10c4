"""The compiled bicubic (terrain/spline_kernels.py) against the numpy reference TerrainMap.elevation_and_gradient.

Tolerance, derived: both paths evaluate ``Σ_ab w_a(u) C[i+a, j+b] w_b(v)`` with the same weights up to rounding, in a
different order of the sums. The weights are non-negative and sum to 1, so each path's value is a convex combination
of 16 coefficients computed in about 12 roundings, error below ``12 ε max|C|`` per path (ε = 2.2e-16), so the two
differ by at most ``24 ε max|C|``: 5.8e-12 m for the 1082 m coefficients of jacksboro. For the gradient the weights
``w'`` sum to 0 with ``Σ|w'_a| <= 2``, so the bound is ``24 ε · 2 · max|C| / h`` (per metre). With a sea level, a
point whose spline value is within the value bound of the water surface may be water on one path and land on the
other (gradient 0 on one side only): the gradients are compared away from those points.
"""

import numpy as np
import pytest
from numba import njit

from dualnav.terrain import TerrainMap, load_map
from dualnav.terrain import spline_kernels as sk

EPS = np.finfo(float).eps


@pytest.fixture(scope="module")
def jacksboro():
    return load_map("jacksboro")


def _points(terrain, n, rng, margin=50.0):
    n0, n1, e0, e1 = terrain.extent
    north = rng.uniform(n0 - margin, n1 + margin, n)
    east = rng.uniform(e0 - margin, e1 + margin, n)
    north[:4] = [n0, n1, n0, n1]  # the closed extent's corners are inside
    east[:4] = [e0, e0, e1, e1]
    return north, east


@pytest.mark.parametrize("sea_level", [None, "median"])
def test_kernel_matches_the_numpy_spline(jacksboro, sea_level):
    terrain = jacksboro if sea_level is None else jacksboro.with_sea_level(float(np.median(jacksboro.elevation_m)))
    north, east = _points(terrain, 20_000, np.random.default_rng(0))
    coefficients, grid = terrain.bspline_coefficients, sk.grid_parameters(terrain)
    value = np.empty(north.size)
    sk.elevation(coefficients, grid, north, east, value)
    both = np.empty((3, north.size))
    sk.elevation_and_gradient(coefficients, grid, north, east, both)
    reference = terrain.elevation_and_gradient(north, east)
    scale = float(np.max(np.abs(coefficients)))
    h_n, h_e = terrain.spacing_m
    value_bound = 24 * EPS * scale
    waterline = (np.abs(reference[0] - terrain.sea_level_m) <= value_bound if terrain.sea_level_m is not None
                 else np.zeros(north.size, dtype=bool))
    for got, want, bound in ((value, reference[0], value_bound), (both[0], reference[0], value_bound),
                             (both[1], reference[1], 48 * EPS * scale / h_n),
                             (both[2], reference[2], 48 * EPS * scale / h_e)):
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))  # off the map: NaN on both paths
        away = ~waterline if bound != value_bound else np.ones(north.size, dtype=bool)
        assert np.nanmax(np.abs(got - want)[away]) <= bound
    assert np.isnan(value).any() and not np.isnan(value[:4]).any()


def test_sea_level_floor_and_flat_water():
    north = np.arange(6) * 10.0
    elevation = np.tile(np.array([-5.0, -5.0, 0.0, 20.0, 40.0, 60.0]), (6, 1))
    terrain = TerrainMap(north, north, elevation, sea_level_m=0.0)
    points = np.array([5.0, 35.0])
    out = np.empty((3, 2))
    sk.elevation_and_gradient(terrain.bspline_coefficients, sk.grid_parameters(terrain), points, points[::-1], out)
    reference = np.array(terrain.elevation_and_gradient(points, points[::-1]))
    np.testing.assert_allclose(out, reference, rtol=0, atol=1e-12)
    assert out[0].min() >= 0.0


@njit
def _pointwise(coefficients, grid, north, east, out):
    """bicubic_point in a loop: the reference of bicubic_block (the one-loop form elevation() had)."""
    for k in range(north.size):
        out[k] = sk.bicubic_point(coefficients, grid[0], grid[1], grid[2], grid[3], grid[4], grid[5], grid[6] - 2.0,
                                  grid[7] - 2.0, grid[8], north[k], east[k])


@pytest.mark.parametrize("sea_level", [None, "median"])
def test_blocked_lookup_is_the_pointwise_one_bit_for_bit(jacksboro, sea_level):
    """elevation() by blocks (bicubic_block) gives bicubic_point's values exactly: on the map, on its edges, off it
    (NaN, also for NaN and infinite coordinates, which must not index outside the coefficients), over water, and
    for a length that is not a multiple of the block."""
    terrain = jacksboro if sea_level is None else jacksboro.with_sea_level(float(np.median(jacksboro.elevation_m)))
    north, east = _points(terrain, 3 * sk.ELEVATION_BLOCK + 37, np.random.default_rng(5), margin=300.0)
    north[4:8] = [np.nan, np.inf, -np.inf, 1e300]
    east[8:11] = [np.nan, -np.inf, np.inf]
    coefficients, grid = np.ascontiguousarray(terrain.bspline_coefficients), sk.grid_parameters(terrain)
    blocked, pointwise = np.empty(north.size), np.empty(north.size)
    sk.elevation(coefficients, grid, north, east, blocked)
    _pointwise(coefficients, grid, north, east, pointwise)
    np.testing.assert_array_equal(blocked, pointwise)
    assert np.isnan(blocked[4:11]).all() and np.isfinite(blocked[:4]).all()
    assert 0 < np.isnan(blocked).sum() < north.size // 2
