r"""The same DEM on another grid: coarser (area means) or finer (the spline sampled), and crops.

A user's DEM comes at the grid its maker chose (30 m SRTM-1, 90 m SRTM-3, 1 km national grids).
To show that navigation and control do not depend on that choice, the project flies the *same*
terrain at several cell sizes. :func:`resample_map` makes those maps from one :class:`TerrainMap`:

- the new grid keeps the old extent's south-west corner and steps by ``cell_m`` on both axes,
  ``x_k = x_0 + k·cell`` for ``k = 0 .. floor((x_1 - x_0)/cell)``;
- each new value is the **area mean** of the old surface over the cell centred on the node,

  .. math::  \bar h(n_k, e_l) = \frac{1}{c^2} \int_{-c/2}^{c/2}\int_{-c/2}^{c/2} h(n_k + a, e_l + b)\, da\, db,

  evaluated by the midpoint rule on ``q × q`` sub-samples per cell with ``q = ceil(cell / spacing)``
  (at least one sub-sample per old grid cell; points beyond the map are clamped to its edge). For a
  coarser grid this is what a coarse DEM is (an average over its cells, not a point sample that
  aliases ridges); for a finer grid (``q = 1``) it is the old C² spline sampled at the new nodes.

:func:`crop_map` keeps the old samples inside a rectangle, in the same local coordinates.
"""

from __future__ import annotations

import math

import numpy as np

from dualnav.terrain.terrain_map import MIN_GRID_POINTS, TerrainError, TerrainMap

__all__ = ["resample_axis", "subcell_offsets", "resample_map", "crop_map"]


def resample_axis(x0: float, x1: float, cell_m: float) -> np.ndarray:
    """Nodes ``x0 + k·cell`` for ``k = 0 .. floor((x1 - x0)/cell)`` (a tolerance of 1e-9 cell on the last)."""
    count = int(math.floor((x1 - x0) / cell_m + 1e-9)) + 1
    return x0 + cell_m * np.arange(count)


def subcell_offsets(cell_m: float, spacing_m: float) -> np.ndarray:
    """Midpoint-rule offsets of ``q = ceil(cell/spacing)`` sub-samples across a cell: ``((j + ½)/q - ½)·cell``."""
    q = max(1, int(math.ceil(cell_m / spacing_m - 1e-9)))
    return ((np.arange(q) + 0.5) / q - 0.5) * cell_m


def resample_map(terrain: TerrainMap, cell_m: float, name: str | None = None) -> TerrainMap:
    """``terrain`` on a square grid of ``cell_m`` cells, each value the area mean over its cell (module docstring).

    Raises :class:`TerrainError` if ``cell_m`` is not positive or leaves fewer than 4 nodes on an axis.
    """
    if not (math.isfinite(cell_m) and cell_m > 0):
        raise TerrainError(f"{terrain.name or 'map'}: resample cell must be a positive number of metres (got {cell_m})")
    n0, n1, e0, e1 = terrain.extent
    north, east = resample_axis(n0, n1, cell_m), resample_axis(e0, e1, cell_m)
    if north.size < MIN_GRID_POINTS or east.size < MIN_GRID_POINTS:
        raise TerrainError(f"{terrain.name or 'map'}: {cell_m:g} m cells leave a {north.size} x {east.size} grid "
                           f"(at least {MIN_GRID_POINTS} x {MIN_GRID_POINTS} needed on a "
                           f"{(n1 - n0) / 1000:.1f} x {(e1 - e0) / 1000:.1f} km map)")
    d_north, d_east = terrain.spacing_m
    off_n, off_e = subcell_offsets(cell_m, d_north), subcell_offsets(cell_m, d_east)
    total = np.zeros((north.size, east.size))
    rows_n = np.clip(north[:, None] + off_n[None, :], n0, n1)  # (nr, qn)
    for b in off_e:  # one column offset at a time keeps memory at (nr, qn, nc)
        cols = np.clip(east + b, e0, e1)
        grid_n = np.broadcast_to(rows_n[:, :, None], (north.size, off_n.size, east.size))
        grid_e = np.broadcast_to(cols[None, None, :], grid_n.shape)
        values = terrain.elevation(grid_n.ravel(), grid_e.ravel()).reshape(grid_n.shape)
        total += values.sum(axis=1)
    elevation = total / (off_n.size * off_e.size)
    label = name or f"{terrain.name or 'map'}@{cell_m:g}m"
    return TerrainMap(north, east, elevation, name=label, origin=terrain.origin)


def crop_map(terrain: TerrainMap, north_range_m, east_range_m, name: str | None = None) -> TerrainMap:
    """The samples of ``terrain`` with ``north`` in ``north_range_m`` and ``east`` in ``east_range_m``
    (closed intervals, local metres), in the same local coordinates and with the same origin."""
    (lo_n, hi_n), (lo_e, hi_e) = (sorted(map(float, north_range_m)), sorted(map(float, east_range_m)))
    keep_n = (terrain.north_m >= lo_n) & (terrain.north_m <= hi_n)
    keep_e = (terrain.east_m >= lo_e) & (terrain.east_m <= hi_e)
    if keep_n.sum() < MIN_GRID_POINTS or keep_e.sum() < MIN_GRID_POINTS:
        n0, n1, e0, e1 = terrain.extent
        raise TerrainError(f"{terrain.name or 'map'}: crop north {lo_n:g}..{hi_n:g} m, east {lo_e:g}..{hi_e:g} m keeps "
                           f"{int(keep_n.sum())} x {int(keep_e.sum())} samples of a map spanning north "
                           f"{n0:.0f}..{n1:.0f} m, east {e0:.0f}..{e1:.0f} m (at least {MIN_GRID_POINTS} x "
                           f"{MIN_GRID_POINTS} needed)")
    return TerrainMap(terrain.north_m[keep_n], terrain.east_m[keep_e], terrain.elevation_m[np.ix_(keep_n, keep_e)],
                      name=name or f"{terrain.name or 'map'} (crop)", origin=terrain.origin)
