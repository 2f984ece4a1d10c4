"""Grid helpers shared by every map reader: void filling, geodetic grids to local maps, one-line errors.

Voids are filled by :func:`fill_voids` (onion peeling from the valid border inward); a grid with more
than the allowed fraction of voids (default :data:`MAX_VOID_FRACTION`) is refused, a filled one is
reported with a WARNING naming the file and the filled fraction. :func:`geodetic_grid_to_map` maps a
regular latitude/longitude grid onto a regular local grid with the equirectangular projection.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from dualnav.terrain.terrain_map import MIN_GRID_POINTS, GeodeticOrigin, TerrainError, TerrainMap, geodetic_to_local

logger = logging.getLogger(__name__)

MAX_VOID_FRACTION = 0.5
"""Default largest fraction of void cells that :func:`fill_voids` accepts."""

NEIGHBOUR_STEPS = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)]


def fill_voids(
    elevation: np.ndarray, void: np.ndarray, source: str = "grid", max_fraction: float = MAX_VOID_FRACTION
) -> np.ndarray:
    """Fill void cells from their valid neighbours: ``(nr, nc)`` values and mask -> filled copy.

    Onion peeling: each pass gives every void cell that has at least one valid 8-neighbour the
    mean of those neighbours (all such cells at once, from the values of the previous pass), then
    marks them valid; passes repeat until no void is left. Values in void cells are ignored.
    Raises :class:`TerrainError` (naming ``source`` and the fraction) if more than ``max_fraction``
    (default :data:`MAX_VOID_FRACTION`) of the cells are void; otherwise a filled grid is reported
    by a logging WARNING naming ``source`` and the filled fraction.
    """
    void = np.asarray(void, dtype=bool)
    filled = np.array(elevation, dtype=float)
    n_void = int(np.count_nonzero(void))
    if n_void == 0:
        return filled
    fraction = n_void / void.size
    if fraction > max_fraction or n_void == void.size:
        raise TerrainError(
            f"{source}: {100 * fraction:.1f} % of the cells are void (at most {100 * max_fraction:g} % allowed)"
        )
    rows, cols = filled.shape
    width = cols + 2
    values = np.zeros((rows + 2, width))  # padded by one cell on each side; the padding is never valid
    values[1:-1, 1:-1] = np.where(void, 0.0, filled)
    valid = np.zeros((rows + 2, width), dtype=bool)
    valid[1:-1, 1:-1] = ~void
    pending = np.zeros((rows + 2, width), dtype=bool)
    pending[1:-1, 1:-1] = void
    values_flat, valid_flat, pending_flat = values.ravel(), valid.ravel(), pending.ravel()
    steps = np.array([dr * width + dc for dr, dc in NEIGHBOUR_STEPS])
    void_rows, void_cols = np.nonzero(void)
    frontier = (void_rows + 1) * width + void_cols + 1  # flat padded indices
    frontier = frontier[valid_flat[frontier[:, None] + steps].any(axis=1)]
    passes = 0
    while frontier.size:
        # every frontier cell has a valid neighbour; later frontiers are pending neighbours of the last pass
        neighbours = frontier[:, None] + steps  # (F, 8)
        neighbour_valid = valid_flat[neighbours]
        sums = np.where(neighbour_valid, values_flat[neighbours], 0.0).sum(axis=1)
        values_flat[frontier] = sums / neighbour_valid.sum(axis=1)
        valid_flat[frontier] = True
        pending_flat[frontier] = False
        candidates = np.unique(neighbours)
        frontier = candidates[pending_flat[candidates]]
        passes += 1
    if pending_flat.any():  # unreachable while at least one cell is valid; guards the result
        raise TerrainError(f"{source}: void cells with no valid cell to fill from")
    logger.warning(
        "%s: filled %d void cells (%.2f %% of the grid) in %d passes", source, n_void, 100 * fraction, passes
    )
    return values[1:-1, 1:-1].copy()


def geodetic_grid_to_map(
    elevation_north_first: np.ndarray,
    lat_south_deg: float,
    lon_west_deg: float,
    dlat_deg: float,
    dlon_deg: float,
    name: str,
    origin: GeodeticOrigin | None,
) -> TerrainMap:
    """Map a regular latitude/longitude grid to a local NED :class:`TerrainMap`.

    ``elevation_north_first`` ``(nr, nc)`` has row 0 at the north edge; sample ``(r, c)`` lies at
    latitude ``lat_south + (nr - 1 - r) dlat`` and longitude ``lon_west + c dlon``. Local axes are
    :func:`geodetic_to_local` of the sample latitudes and longitudes around ``origin`` (default:
    the south-west sample at 0 m), hence evenly spaced. Elevations must be finite (voids filled).
    """
    elevation = np.asarray(elevation_north_first, dtype=float)[::-1]  # row 0 = south
    rows, cols = elevation.shape
    if origin is None:
        origin = GeodeticOrigin(float(lat_south_deg), float(lon_west_deg), 0.0)
    latitudes = lat_south_deg + dlat_deg * np.arange(rows)
    longitudes = lon_west_deg + dlon_deg * np.arange(cols)
    north_m, _ = geodetic_to_local(latitudes, origin.lon_deg, origin)
    _, east_m = geodetic_to_local(origin.lat_deg, longitudes, origin)
    if origin.lat_deg == lat_south_deg and origin.lon_deg == lon_west_deg:
        north_m[0] = 0.0  # exact zero at the default origin, whatever the rounding
        east_m[0] = 0.0
    return TerrainMap(north_m, east_m, elevation, name=name, origin=origin)


def build_map(path: Path, label: str, build, /, *args, **kwargs) -> TerrainMap:
    """Call a map constructor; re-raise its :class:`TerrainError` as a one-liner naming ``path``."""
    try:
        return build(*args, **kwargs)
    except TerrainError as err:
        message = str(err)
        raise TerrainError(f"{path}: {message.removeprefix(label + ': ')}") from None


def require_file(path: Path) -> None:
    """Raise :class:`TerrainError` unless ``path`` is a file ("no such map file", "is a directory, not a map file")."""
    if path.is_dir():
        raise TerrainError(f"{path}: is a directory, not a map file")
    if not path.is_file():
        raise TerrainError(f"{path}: no such map file")


def check_grid_size(path: Path, shape: tuple[int, ...]) -> None:
    if len(shape) != 2:
        raise TerrainError(f"{path}: elevation grid must be 2-D, got shape {shape}")
    if min(shape) < MIN_GRID_POINTS:
        raise TerrainError(
            f"{path}: grid too small, {shape[0]} x {shape[1]} (need >= {MIN_GRID_POINTS} x {MIN_GRID_POINTS})"
        )


def void_limit(max_void_fraction: float | None) -> float:
    """The void fraction a reader refuses above: ``max_void_fraction``, or :data:`MAX_VOID_FRACTION` if None."""
    return MAX_VOID_FRACTION if max_void_fraction is None else max_void_fraction
