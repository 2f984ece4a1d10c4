"""Load terrain maps: built-in names and DEM files (``.npz``, ESRI ``.asc``, SRTM ``.hgt``).

``load_map(spec, origin=None)`` takes a built-in name (``"detour"``, ``"jacksboro"``, see
:mod:`terrain.builtin`) or a file path whose extension picks the reader:

``.npz``
    Our own format, what :meth:`TerrainMap.save_npz` writes: ``elevation_m (nr, nc)``,
    ``north_m (nr,)``, ``east_m (nc,)`` in local metres, optional ``name`` and
    ``origin_lat_deg``, ``origin_lon_deg``, ``origin_alt_m``. Also matplotlib's
    ``jacksboro_fault_dem.npz`` layout (DESIGN §11): ``elevation (nr, nc)`` with row 0 at the
    NORTH edge, ``dx``, ``dy`` (degrees of longitude and latitude per cell) and the bounds
    ``xmin, xmax`` (longitude) and ``ymin, ymax`` (latitude), in either order. If a bound span is
    ``n·d`` the bounds are cell edges (samples at the cell centres), if it is ``(n-1)·d`` they are
    sample positions; anything else is an error.
``.asc``
    ESRI ASCII grid: header lines ``ncols``, ``nrows``, ``xllcorner|xllcenter``,
    ``yllcorner|yllcenter``, ``cellsize`` (or ``dx`` and ``dy``), optional ``NODATA_value``, then
    ``nrows x ncols`` numbers, first row at the north edge. Coordinates are taken as projected
    metres (x east, y north); the local origin is the lower-left (south-west) sample, so local
    north runs ``0 .. (nrows-1) dy`` and east ``0 .. (ncols-1) dx``.
``.hgt``
    SRTM tile: big-endian int16, ``1201 x 1201`` (3 arc-second) or ``3601 x 3601`` (1 arc-second),
    south-west corner from the file name (``N45E006.hgt``, ``S12W077.hgt``), void ``-32768``,
    row 0 at the north edge; samples lie on whole fractions of a degree including both edges.

Geodetic grids (``.hgt``, the matplotlib layout) are mapped to the local NED frame with the
equirectangular projection of :func:`terrain.terrain_map.geodetic_to_local` around ``origin``
(default: the DEM's south-west sample at altitude 0 m, so local north runs ``0 .. H`` and east
``0 .. W``). That projection is linear in latitude and longitude, so every DEM sample lands on a
regular local grid at the DEM's native spacing (``Δφ·M`` north by ``Δλ·N cos φ0`` east): no
resampling, no interpolation error. ``origin`` moves the local origin (and the scale factors,
which are those of the origin's latitude); for ``.asc`` and our ``.npz`` it is only recorded in
:attr:`TerrainMap.origin`.

Voids (``.asc`` NODATA cells; SRTM ``-32768``; in the matplotlib layout NaN, or ``-32768`` in an
integer grid) are filled by :func:`fill_voids`: layer by layer from the valid border inward, each
void cell takes the mean of its valid 8-neighbours. A grid with more than
:data:`MAX_VOID_FRACTION` void cells is refused.

Every unusable file raises :class:`TerrainError` with a one-line message naming the file.
"""

from __future__ import annotations

import logging
import math
import os
import re
import zipfile
from pathlib import Path

import numpy as np

from terrain.terrain_map import (
    MIN_GRID_POINTS,
    GeodeticOrigin,
    TerrainError,
    TerrainMap,
    geodetic_to_local,
)

logger = logging.getLogger(__name__)

MAX_VOID_FRACTION = 0.5
"""Largest fraction of void cells that :func:`fill_voids` accepts."""

SRTM_VOID = -32768
"""Void marker of SRTM tiles (int16)."""

SRTM_SIZES = {1201: 3.0, 3601: 1.0}
"""SRTM samples per side -> arc-seconds per sample."""

OWN_NPZ_KEYS = ("elevation_m", "north_m", "east_m")
MATPLOTLIB_NPZ_KEYS = ("elevation", "dx", "dy", "xmin", "xmax", "ymin", "ymax")
ASC_REQUIRED_KEYS = ("ncols", "nrows")
ASC_KNOWN_KEYS = (
    "ncols", "nrows", "xllcorner", "xllcenter", "yllcorner", "yllcenter", "cellsize", "dx", "dy", "nodata_value",
)

_HGT_NAME = re.compile(r"^([NS])(\d{2})([EW])(\d{3})", re.IGNORECASE)

NEIGHBOUR_STEPS = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)]


# --------------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------------


def load_map(spec: str | os.PathLike, origin: GeodeticOrigin | None = None) -> TerrainMap:
    """Load a built-in map by name or a DEM file by path (extension ``.npz``, ``.asc``, ``.hgt``).

    ``origin`` overrides the geodetic local origin (see the module docstring). Built-in maps without
    ``origin`` are cached and shared (their arrays are read-only).
    """
    from terrain.builtin import BUILTIN_MAPS, load_builtin

    if isinstance(spec, str) and spec in BUILTIN_MAPS:
        return load_builtin(spec, origin)
    path = Path(spec)
    readers = {".npz": load_npz, ".asc": load_esri_ascii, ".hgt": load_srtm_hgt}
    extension = path.suffix.lower()
    if extension not in readers:
        raise TerrainError(
            f"{path}: unknown map extension {extension!r} (expected .npz, .asc, .hgt "
            f"or a built-in name: {', '.join(sorted(BUILTIN_MAPS))})"
        )
    _require_file(path)
    terrain = readers[extension](path, origin)
    n0, n1, e0, e1 = terrain.extent
    logger.info(
        "loaded %s: %d x %d, north %.0f..%.0f m, east %.0f..%.0f m, elevation %.1f..%.1f m",
        path, *terrain.elevation_m.shape, n0, n1, e0, e1, terrain.elevation_m.min(), terrain.elevation_m.max(),
    )
    return terrain


# --------------------------------------------------------------------------------------------------
# Shared helpers (pure functions)
# --------------------------------------------------------------------------------------------------


def fill_voids(elevation: np.ndarray, void: np.ndarray, source: str = "grid") -> np.ndarray:
    """Fill void cells from their valid neighbours: ``(nr, nc)`` values and mask -> filled copy.

    Onion peeling: each pass gives every void cell that has at least one valid 8-neighbour the
    mean of those neighbours (all such cells at once, from the values of the previous pass), then
    marks them valid; passes repeat until no void is left. Values in void cells are ignored.
    Raises :class:`TerrainError` (naming ``source``) if more than :data:`MAX_VOID_FRACTION` of the
    cells are void.
    """
    void = np.asarray(void, dtype=bool)
    filled = np.array(elevation, dtype=float)
    n_void = int(np.count_nonzero(void))
    if n_void == 0:
        return filled
    fraction = n_void / void.size
    if fraction > MAX_VOID_FRACTION:
        raise TerrainError(
            f"{source}: {100 * fraction:.1f} % of the cells are void (at most {100 * MAX_VOID_FRACTION:.0f} % allowed)"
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
    logger.info("%s: filled %d void cells (%.2f %%) in %d passes", source, n_void, 100 * fraction, passes)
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


def _build(path: Path, label: str, build, /, *args, **kwargs) -> TerrainMap:
    """Call a map constructor; re-raise its :class:`TerrainError` as a one-liner naming ``path``."""
    try:
        return build(*args, **kwargs)
    except TerrainError as err:
        message = str(err)
        raise TerrainError(f"{path}: {message.removeprefix(label + ': ')}") from None


def _require_file(path: Path) -> None:
    if not path.is_file():
        raise TerrainError(f"{path}: no such map file")


def _check_grid_size(path: Path, shape: tuple[int, ...]) -> None:
    if len(shape) != 2:
        raise TerrainError(f"{path}: elevation grid must be 2-D, got shape {shape}")
    if min(shape) < MIN_GRID_POINTS:
        raise TerrainError(
            f"{path}: grid too small, {shape[0]} x {shape[1]} (need >= {MIN_GRID_POINTS} x {MIN_GRID_POINTS})"
        )


# --------------------------------------------------------------------------------------------------
# .npz
# --------------------------------------------------------------------------------------------------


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


def load_npz(path: str | os.PathLike, origin: GeodeticOrigin | None = None, name: str | None = None) -> TerrainMap:
    """Read our ``.npz`` format or the matplotlib ``jacksboro_fault_dem.npz`` layout (module docstring)."""
    path = Path(path)
    _require_file(path)
    name = path.stem if name is None else name
    if not zipfile.is_zipfile(path):
        raise TerrainError(f"{path}: not a readable .npz archive (not a zip file)")
    try:
        with np.load(path, allow_pickle=False) as archive:
            keys = set(archive.files)
            if set(OWN_NPZ_KEYS) <= keys:
                return _load_own_npz(path, archive, origin, name)
            if set(MATPLOTLIB_NPZ_KEYS) <= keys:
                return _load_matplotlib_npz(path, archive, origin, name)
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
        _check_grid_size(path, elevation.shape)
    return _build(path, name, TerrainMap, north, east, elevation, name=name, origin=origin)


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


def _load_matplotlib_npz(path: Path, archive, origin: GeodeticOrigin | None, name: str) -> TerrainMap:
    raw = archive["elevation"]
    if not np.issubdtype(raw.dtype, np.number):
        raise TerrainError(f"{path}: key 'elevation' must be numbers, got dtype {raw.dtype}")
    _check_grid_size(path, raw.shape)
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
    elevation = fill_voids(elevation, void, str(path))
    return _build(path, name, geodetic_grid_to_map, elevation, lat_south, lon_west, dlat, dlon, name, origin)


# --------------------------------------------------------------------------------------------------
# .asc
# --------------------------------------------------------------------------------------------------


def _parse_asc_header(path: Path, lines: list[str]) -> tuple[dict[str, str], int]:
    """Header ``key value`` lines -> (lower-case key -> value text, number of header lines)."""
    header: dict[str, str] = {}
    for count, line in enumerate(lines):
        tokens = line.split()
        if not tokens:
            continue
        if not tokens[0][0].isalpha() or tokens[0].lower() in ("nan", "inf", "infinity"):
            return header, count
        key = tokens[0].lower()
        if key not in ASC_KNOWN_KEYS:
            raise TerrainError(f"{path}: bad .asc header, unknown key {tokens[0]!r} on line {count + 1}")
        if len(tokens) != 2:
            raise TerrainError(f"{path}: bad .asc header, line {count + 1} must be 'key value', got {line.strip()!r}")
        if key in header:
            raise TerrainError(f"{path}: bad .asc header, duplicate key {tokens[0]!r}")
        header[key] = tokens[1]
    return header, len(lines)


def _asc_number(path: Path, header: dict[str, str], key: str, integer: bool = False, positive: bool = False) -> float:
    text = header[key]
    try:
        value = int(text) if integer else float(text)
    except ValueError:
        kind = "an integer" if integer else "a number"
        raise TerrainError(f"{path}: bad .asc header, {key} must be {kind}, got {text!r}") from None
    if not math.isfinite(value) or (positive and value <= 0):
        requirement = "positive" if positive else "finite"
        raise TerrainError(f"{path}: bad .asc header, {key} must be {requirement}, got {text!r}")
    return value


def load_esri_ascii(path: str | os.PathLike, origin: GeodeticOrigin | None = None) -> TerrainMap:
    """Read an ESRI ASCII grid (module docstring); the local origin is the lower-left sample."""
    path = Path(path)
    _require_file(path)
    try:
        text = path.read_text(encoding="ascii")
    except UnicodeDecodeError:
        raise TerrainError(f"{path}: not an ASCII text file") from None
    except OSError as err:
        raise TerrainError(f"{path}: cannot read ({err.strerror or err})") from None
    lines = text.splitlines()
    header, header_lines = _parse_asc_header(path, lines)
    missing = [key for key in ASC_REQUIRED_KEYS if key not in header]
    for corner, centre in (("xllcorner", "xllcenter"), ("yllcorner", "yllcenter")):
        if corner in header and centre in header:
            raise TerrainError(f"{path}: bad .asc header, both {corner} and {centre} given")
        if corner not in header and centre not in header:
            missing.append(f"{corner}|{centre}")
    if "cellsize" not in header and not ("dx" in header and "dy" in header):
        missing.append("cellsize")
    if missing:
        raise TerrainError(f"{path}: bad .asc header, missing {', '.join(missing)}")
    ncols = int(_asc_number(path, header, "ncols", integer=True, positive=True))
    nrows = int(_asc_number(path, header, "nrows", integer=True, positive=True))
    if "cellsize" in header:
        dx = dy = _asc_number(path, header, "cellsize", positive=True)
    else:
        dx = _asc_number(path, header, "dx", positive=True)
        dy = _asc_number(path, header, "dy", positive=True)
    x_corner = "xllcorner" in header
    y_corner = "yllcorner" in header
    x0 = _asc_number(path, header, "xllcorner" if x_corner else "xllcenter") + (0.5 * dx if x_corner else 0.0)
    y0 = _asc_number(path, header, "yllcorner" if y_corner else "yllcenter") + (0.5 * dy if y_corner else 0.0)
    _check_grid_size(path, (nrows, ncols))
    tokens = " ".join(lines[header_lines:]).split()
    if len(tokens) != nrows * ncols:
        raise TerrainError(
            f"{path}: expected {nrows * ncols} values ({nrows} rows x {ncols} columns), found {len(tokens)}"
        )
    try:
        values = np.array(tokens, dtype=float)
    except ValueError:
        bad = next(token for token in tokens if not _is_float(token))
        raise TerrainError(f"{path}: non-numeric value {bad!r} in the grid") from None
    void = np.zeros(values.shape, dtype=bool)
    if "nodata_value" in header:
        nodata = _asc_number(path, header, "nodata_value")
        void = np.isclose(values, nodata, rtol=0.0, atol=1e-9 * max(1.0, abs(nodata)))
    if not np.all(np.isfinite(values[~void])):
        raise TerrainError(f"{path}: non-finite values in the grid")
    grid = fill_voids(values.reshape(nrows, ncols), void.reshape(nrows, ncols), str(path))[::-1]  # row 0 = south
    logger.info("%s: local origin is the lower-left sample at projected (x %.3f, y %.3f)", path, x0, y0)
    name = path.stem
    return _build(path, name, TerrainMap, dy * np.arange(nrows), dx * np.arange(ncols), grid, name=name, origin=origin)


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


# --------------------------------------------------------------------------------------------------
# .hgt
# --------------------------------------------------------------------------------------------------


def srtm_tile_corner(path: str | os.PathLike) -> tuple[int, int]:
    """South-west corner ``(lat, lon)`` in whole degrees from an SRTM file name such as ``N45E006.hgt``."""
    path = Path(path)
    match = _HGT_NAME.match(path.name)
    if match is None:
        raise TerrainError(f"{path}: SRTM file name must start like N45E006 or S12W077 (hemisphere, degrees)")
    lat = int(match.group(2)) * (1 if match.group(1).upper() == "N" else -1)
    lon = int(match.group(4)) * (1 if match.group(3).upper() == "E" else -1)
    if not (-90 <= lat < 90 and -180 <= lon < 180):
        raise TerrainError(f"{path}: tile corner lat {lat}, lon {lon} out of range")
    return lat, lon


def load_srtm_hgt(path: str | os.PathLike, origin: GeodeticOrigin | None = None) -> TerrainMap:
    """Read an SRTM ``.hgt`` tile (module docstring); voids are filled, then mapped to the local frame."""
    path = Path(path)
    _require_file(path)
    lat, lon = srtm_tile_corner(path)
    size = path.stat().st_size
    side = next((n for n in SRTM_SIZES if size == 2 * n * n), None)
    if side is None:
        raise TerrainError(
            f"{path}: {size} bytes is not an SRTM tile (expected {2 * 1201 * 1201} for 1201 x 1201 "
            f"or {2 * 3601 * 3601} for 3601 x 3601; truncated or not an .hgt file)"
        )
    raw = np.fromfile(path, dtype=">i2").reshape(side, side)
    elevation = fill_voids(raw.astype(float), raw == SRTM_VOID, str(path))
    step = 1.0 / (side - 1)
    name = path.stem
    return _build(path, name, geodetic_grid_to_map, elevation, float(lat), float(lon), step, step, name, origin)
