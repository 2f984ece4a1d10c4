"""Sea level on the terrain interpolant: ringing below the water at steep coasts, and what stops it.

Three surfaces for a map with grid values ``g = max(f, s)`` (``s`` the sea level):

- ``spline``: the plain interpolating bicubic spline of ``g`` (what the map did before sea levels);
- ``floor``: ``max(spline, s)``, what ``TerrainMap(..., sea_level_m=s)`` evaluates (numpy and CasADi);
- ``clamp``: the spline with its B-spline coefficients clamped, ``C' = max(C, s)`` (a convex
  combination of coefficients ``>= s``, so ``>= s`` everywhere and C²), evaluated with scipy's
  ``NdBSpline`` on the map's knots.

For each test grid it prints the worst undershoot below ``s`` on a dense grid (8 points per cell per
axis; the floor also through the CasADi function on every 4th of those points), the largest error
at the grid nodes on land (``f > s``) and at sea, the highest spurious rise above ``s`` at sea more
than one cell away from land, and the evaluation time of ``TerrainMap.elevation`` and
``elevation_and_gradient`` on 10⁶ random points with and without the sea level (median of 7).

Usage::

    python benchmarks/bench_sea_level.py
"""

from __future__ import annotations

import logging
import time

import numpy as np
from scipy.interpolate import NdBSpline
from scipy.ndimage import binary_dilation

from dualnav.terrain import TerrainMap, load_map
from dualnav.terrain.terrain_map import bicubic_coefficients

logger = logging.getLogger("bench_sea_level")

DENSE_PER_CELL = 8
TIMING_POINTS = 1_000_000
TIMING_REPEATS = 7


def test_grids() -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, float]]:
    """(label, north, east, f, s): synthetic steep coasts on a 30 m grid and jacksboro flooded."""
    axis = np.arange(40) * 30.0
    grids = []
    for cells in (1, 2):
        profile = np.clip((np.arange(40) - 20) / cells, 0.0, 1.0) * 500.0
        grids.append((f"500 m cliff over {cells} cell(s)", axis, axis, np.tile(profile, (40, 1)), 0.0))
    radius = np.hypot(axis[:, None] - 600.0, axis[None, :] - 600.0)
    grids.append(("500 m cliff round an island", axis, axis, np.where(radius < 300.0, 500.0, -20.0), 0.0))
    jacksboro = load_map("jacksboro")
    for quantile in (0.2, 0.5):
        sea = float(np.quantile(jacksboro.elevation_m, quantile))
        grids.append((f"jacksboro, sea at {sea:.0f} m (q{quantile:.1f})", jacksboro.north_m, jacksboro.east_m,
                      np.asarray(jacksboro.elevation_m), sea))
    return grids


def dense_axes(north: np.ndarray, east: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Evaluation axes with ``DENSE_PER_CELL`` points per grid cell, both ends included."""
    return (np.linspace(north[0], north[-1], (north.size - 1) * DENSE_PER_CELL + 1),
            np.linspace(east[0], east[-1], (east.size - 1) * DENSE_PER_CELL + 1))


def clamped_surface(terrain: TerrainMap, sea: float) -> NdBSpline:
    """The coefficient-clamped spline ``Σ max(C, s) B_a B_b`` of the map's grid."""
    coefficients = np.maximum(bicubic_coefficients(terrain.elevation_m), sea)
    return NdBSpline(terrain.bspline_knots, coefficients, 3)


def evaluate_grid(surface, north: np.ndarray, east: np.ndarray) -> np.ndarray:
    """``surface(n, e)`` on the tensor grid ``north x east`` for a TerrainMap or an NdBSpline."""
    if isinstance(surface, TerrainMap):
        return surface.elevation(north[:, None], east[None, :])
    points = np.stack(np.meshgrid(north, east, indexing="ij"), axis=-1).reshape(-1, 2)
    return surface(points).reshape(north.size, east.size)


def scheme_figures(surface, label, north, east, f, sea, far_sea_dense) -> dict:
    dense_n, dense_e = dense_axes(north, east)
    dense = evaluate_grid(surface, dense_n, dense_e)
    nodes = evaluate_grid(surface, north, east)
    g = np.maximum(f, sea)
    land = f > sea
    error = np.abs(nodes - g)
    return {"scheme": label, "undershoot_m": float(sea - dense.min()),
            "land_node_error_m": float(error[land].max()) if land.any() else 0.0,
            "sea_node_error_m": float(error[~land].max()) if (~land).any() else 0.0,
            "far_sea_rise_m": float((dense[far_sea_dense] - sea).max()) if far_sea_dense.any() else 0.0}


def casadi_undershoot(terrain: TerrainMap) -> float:
    """Worst ``s - h`` of the map's CasADi function over every 4th dense point (one map call)."""
    dense_n, dense_e = dense_axes(terrain.north_m, terrain.east_m)
    n, e = np.meshgrid(dense_n[::4], dense_e[::4], indexing="ij")
    function = terrain.casadi_function().map(n.size)
    values = np.asarray(function(n.ravel()[None, :], e.ravel()[None, :])).ravel()
    return float(terrain.sea_level_m - values.min())


def far_sea_mask(north, east, f, sea) -> np.ndarray:
    """Dense points whose nearest grid node is at sea and more than one cell from any land node."""
    near_land = binary_dilation(f > sea, structure=np.ones((3, 3)), iterations=2)
    dense_n, dense_e = dense_axes(north, east)
    rows = np.rint((dense_n - north[0]) / (north[1] - north[0])).astype(int)
    cols = np.rint((dense_e - east[0]) / (east[1] - east[0])).astype(int)
    return ~near_land[rows[:, None], cols[None, :]]


def median_time(call, repeats: int = TIMING_REPEATS) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    rows = []
    for label, north, east, f, sea in test_grids():
        plain = TerrainMap(north, east, np.maximum(f, sea))
        floored = TerrainMap(north, east, f, sea_level_m=sea)
        far = far_sea_mask(north, east, f, sea)
        for scheme, surface in (("spline", plain), ("floor", floored), ("clamp", clamped_surface(plain, sea))):
            rows.append((label, scheme_figures(surface, scheme, north, east, f, sea, far)))
        rows[-2][1]["casadi_undershoot_m"] = casadi_undershoot(floored)
    print("worst undershoot below sea level (dense grid), node errors, spurious rise at sea > 1 cell from land (m)")
    columns = ("undershoot", 10), ("land node", 10), ("sea node", 9), ("far sea", 8), ("casadi", 9)
    print(f"{'grid':<34} {'scheme':<7} " + " ".join(f"{label:>{width}}" for label, width in columns))
    for label, row in rows:
        casadi_text = f"{row['casadi_undershoot_m']:>9.2e}" if "casadi_undershoot_m" in row else ""
        print(f"{label:<34} {row['scheme']:<7} {row['undershoot_m']:>10.3g} {row['land_node_error_m']:>10.3g} "
              f"{row['sea_node_error_m']:>9.3g} {row['far_sea_rise_m']:>8.3g} {casadi_text}")
    jacksboro = load_map("jacksboro")
    flooded = jacksboro.with_sea_level(float(np.quantile(jacksboro.elevation_m, 0.2)))
    rng = np.random.default_rng(0)
    n0, n1, e0, e1 = jacksboro.extent
    north, east = rng.uniform(n0, n1, TIMING_POINTS), rng.uniform(e0, e1, TIMING_POINTS)
    print(f"\nevaluation on {TIMING_POINTS} random points of jacksboro, median of {TIMING_REPEATS} (ms)")
    for label, terrain in (("no sea level", jacksboro), ("sea level at q0.2", flooded)):
        value_ms = median_time(lambda t=terrain: t.elevation(north, east))
        gradient_ms = median_time(lambda t=terrain: t.elevation_and_gradient(north, east))
        print(f"{label:<20} elevation {value_ms:7.1f}   elevation_and_gradient {gradient_ms:7.1f}")


if __name__ == "__main__":
    main()
