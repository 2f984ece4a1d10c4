"""Read ``.npz`` terrain maps: our own format and matplotlib's ``jacksboro_fault_dem.npz`` layout.

Our format is what :meth:`TerrainMap.save_npz` writes: ``elevation_m (nr, nc)``, ``north_m (nr,)``,
``east_m (nc,)`` in local metres, optional ``name``, ``sea_level_m`` and ``origin_lat_deg``,
``origin_lon_deg``, ``origin_alt_m``. The matplotlib layout is ``elevation (nr, nc)`` with row 0 at the
NORTH edge, ``dx``, ``dy`` (degrees of longitude and latitude per cell) and the bounds ``xmin, xmax``
(longitude) and ``ymin, ymax`` (latitude), in either order: if a bound span is ``n·d`` the bounds are
cell edges (samples at the cell centres), if it is ``(n-1)·d`` they are sample positions; anything else
is an error. The geodetic grid is mapped to local metres by
:func:`dualnav.terrain.grids.geodetic_grid_to_map`. Every unusable file raises :class:`TerrainError`
naming the file. :func:`dualnav.terrain.loaders.load_map` dispatches ``.npz`` files here.
"""

from __future__ import annotations

import math
import os
import zipfile
from pathlib import Path

import numpy as np

from dualnav.terrain.grids import build_map, check_grid_size, fill_voids, geodetic_grid_to_map, require_file, void_limit
from dualnav.terrain.mosaic import SRTM_VOID
from dualnav.terrain.terrain_map import GeodeticOrigin, TerrainError, TerrainMap

__all__ = ["load_npz", "OWN_NPZ_KEYS", "MATPLOTLIB_NPZ_KEYS"]

OWN_NPZ_KEYS = ("elevation_m", "north_m", "east_m")
MATPLOTLIB_NPZ_KEYS = ("elevation", "dx", "dy", "xmin", "xmax", "ymin", "ymax")


def _npz_scalar(path: Path, archive, key: str) -> float:
    array = archive[key]
    if array.size != 1 or not np.issubdtype(array.dtype, np.number):
        raise TerrainError(
            f"{path}: key {key!r} must be a single number, got {array.dtype} array of shape {array.shape}"
        )
    value = float(array.reshape(()))
    if not math.isfinite(value):
        raise TerrainError(f"{path}: key {key!r} is not finite ({value})")
    return value


def _npz_array(path: Path, archive, key: str) -> np.ndarray:
    array = archive[key]
    if not (np.issubdtype(array.dtype, np.number) and not np.issubdtype(array.dtype, np.complexfloating)):
        raise TerrainError(f"{path}: key {key!r} must be real numbers, got dtype {array.dtype}")
    return array.astype(float)


def load_npz(
    path: str | os.PathLike,
    origin: GeodeticOrigin | None = None,
    name: str | None = None,
    max_void_fraction: float | None = None,
) -> TerrainMap:
    """Read our ``.npz`` format or the matplotlib ``jacksboro_fault_dem.npz`` layout (module docstring)."""
    path = Path(path)
    require_file(path)
    name = path.stem if name is None else name
    if not zipfile.is_zipfile(path):
        raise TerrainError(f"{path}: not a readable .npz archive (not a zip file)")
    try:
        with np.load(path, allow_pickle=False) as archive:
            keys = set(archive.files)
            if set(OWN_NPZ_KEYS) <= keys:
                return _load_own_npz(path, archive, origin, name)
            if set(MATPLOTLIB_NPZ_KEYS) <= keys:
                return _load_matplotlib_npz(path, archive, origin, name, max_void_fraction)
            if "elevation" in keys and not keys & set(OWN_NPZ_KEYS):
                missing = [key for key in MATPLOTLIB_NPZ_KEYS if key not in keys]
            else:
                missing = [key for key in OWN_NPZ_KEYS if key not in keys]
            raise TerrainError(
                f"{path}: missing key(s) {', '.join(missing)} (expected {', '.join(OWN_NPZ_KEYS)} "
                f"or the matplotlib DEM layout {', '.join(MATPLOTLIB_NPZ_KEYS)}; "
                f"found {', '.join(sorted(keys)) or 'none'})"
            )
    except TerrainError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        reason = f"{type(err).__name__}: {err}".replace("\n", " ")
        raise TerrainError(f"{path}: not a readable .npz archive ({reason})") from None


def _load_own_npz(path: Path, archive, origin: GeodeticOrigin | None, name: str) -> TerrainMap:
    elevation = _npz_array(path, archive, "elevation_m")
    north = _npz_array(path, archive, "north_m")
    east = _npz_array(path, archive, "east_m")
    if "name" in archive.files and archive["name"].dtype.kind == "U" and archive["name"].size == 1:
        name = str(archive["name"].reshape(())) or name
    sea_level = _npz_scalar(path, archive, "sea_level_m") if "sea_level_m" in archive.files else None
    if origin is None and "origin_lat_deg" in archive.files:
        if "origin_lon_deg" not in archive.files:
            raise TerrainError(f"{path}: origin_lat_deg given without origin_lon_deg")
        alt = _npz_scalar(path, archive, "origin_alt_m") if "origin_alt_m" in archive.files else 0.0
        try:
            lat = _npz_scalar(path, archive, "origin_lat_deg")
            origin = GeodeticOrigin(lat, _npz_scalar(path, archive, "origin_lon_deg"), alt)
        except TerrainError as err:
            raise TerrainError(f"{path}: {err}") from None
    if elevation.ndim == 2:
        check_grid_size(path, elevation.shape)
    return build_map(path, name, TerrainMap, north, east, elevation, name=name, origin=origin, sea_level_m=sea_level)


def _bounds_registration(path: Path, low: float, high: float, step: float, count: int, label: str) -> float:
    """First sample coordinate of a bounded axis: cell-edge bounds (span = count·step) or sample bounds."""
    lo, hi = min(low, high), max(low, high)
    span = hi - lo
    if math.isclose(span, count * step, rel_tol=1e-6):
        return lo + 0.5 * step
    if math.isclose(span, (count - 1) * step, rel_tol=1e-6):
        return lo
    raise TerrainError(
        f"{path}: {label} bounds span {span:g} deg matches neither {count} cells nor {count} samples of {step:g} deg"
    )


def _load_matplotlib_npz(
    path: Path, archive, origin: GeodeticOrigin | None, name: str, max_void_fraction: float | None
) -> TerrainMap:
    raw = archive["elevation"]
    if not np.issubdtype(raw.dtype, np.number):
        raise TerrainError(f"{path}: key 'elevation' must be numbers, got dtype {raw.dtype}")
    check_grid_size(path, raw.shape)
    dlon, dlat = _npz_scalar(path, archive, "dx"), _npz_scalar(path, archive, "dy")
    if dlon <= 0.0 or dlat <= 0.0:
        raise TerrainError(f"{path}: dx and dy must be > 0 degrees, got {dlon:g}, {dlat:g}")
    rows, cols = raw.shape
    x_bounds = (_npz_scalar(path, archive, "xmin"), _npz_scalar(path, archive, "xmax"))
    y_bounds = (_npz_scalar(path, archive, "ymin"), _npz_scalar(path, archive, "ymax"))
    lon_west = _bounds_registration(path, *x_bounds, dlon, cols, "x (longitude)")
    lat_south = _bounds_registration(path, *y_bounds, dlat, rows, "y (latitude)")
    if not (-90.0 <= lat_south and lat_south + (rows - 1) * dlat <= 90.0):
        raise TerrainError(f"{path}: latitudes {lat_south:g}..{lat_south + (rows - 1) * dlat:g} deg out of range")
    elevation = raw.astype(float)
    if np.any(np.isinf(elevation)):
        raise TerrainError(f"{path}: infinite values in 'elevation'")
    void = np.isnan(elevation)
    if np.issubdtype(raw.dtype, np.integer):
        void |= raw == SRTM_VOID
    elevation = fill_voids(elevation, void, str(path), void_limit(max_void_fraction))
    return build_map(path, name, geodetic_grid_to_map, elevation, lat_south, lon_west, dlat, dlon, name, origin)
