"""Load terrain maps: the dispatcher from a built-in name, a file, a folder or a glob to a reader.

``load_map(spec, origin=None, *, max_void_fraction=None, sea_level_m=None)`` takes a built-in name
(``"detour"``, ``"jacksboro"``, see :mod:`terrain.builtin`), a :class:`MapSource` (what a mission's
``[map]`` section resolves to) or a path. The full reference of formats, frames and limits is
``docs/maps.md``. A path is

- a **file**, whose extension picks the reader:

  ``.npz``
      Our own format, what :meth:`TerrainMap.save_npz` writes: ``elevation_m (nr, nc)``,
      ``north_m (nr,)``, ``east_m (nc,)`` in local metres, optional ``name``, ``sea_level_m`` and
      ``origin_lat_deg``, ``origin_lon_deg``, ``origin_alt_m``. Also matplotlib's
      ``jacksboro_fault_dem.npz`` layout: ``elevation (nr, nc)`` with row 0 at the NORTH edge,
      ``dx``, ``dy`` (degrees of longitude and latitude per cell) and the bounds ``xmin, xmax``
      (longitude) and ``ymin, ymax`` (latitude), in either order. If a bound span is ``n·d`` the
      bounds are cell edges (samples at the cell centres), if it is ``(n-1)·d`` they are sample
      positions; anything else is an error.
  ``.asc``
      ESRI ASCII grid: header lines ``ncols``, ``nrows``, ``xllcorner|xllcenter``,
      ``yllcorner|yllcenter``, ``cellsize`` (or ``dx`` and ``dy``), optional ``NODATA_value``, then
      ``nrows x ncols`` numbers, first row at the north edge. Coordinates are taken as projected
      metres (x east, y north); the local origin is the lower-left (south-west) sample, so local
      north runs ``0 .. (nrows-1) dy`` and east ``0 .. (ncols-1) dx``.
  ``.hgt``, ``.hgt.zip``
      SRTM tile (:mod:`terrain.mosaic`): big-endian int16, ``1201 x 1201`` or ``3601 x 3601``,
      south-west corner from the file name (``N45E006.hgt``), void ``-32768``.
  anything else (``.tif``, ``.tiff``, ``.flt`` with its ``.hdr``, ``.adf``, ``.img``, ``.dem``, ``.vrt`` ...)
      Band 1 of a raster GDAL reads, through ``rasterio`` with its CRS (:mod:`terrain.raster`).

- a **folder**: an ArcInfo binary grid if it holds ``hdr.adf`` (read by GDAL), else the mosaic of
  every ``.hgt`` / ``.hgt.zip`` tile in it (:mod:`terrain.mosaic`); a folder with neither is an error;
- a **glob pattern** (``*``, ``?``, ``[...]``, when no file has that very name): the files it
  matches, sorted; one file is read as above, several must all be SRTM tiles and form a mosaic; a
  pattern that matches nothing is an error.

Geodetic grids (``.hgt`` tiles and mosaics, the matplotlib layout, rasters in a geographic CRS) are
mapped to the local NED frame with the equirectangular projection of
:func:`terrain.terrain_map.geodetic_to_local` around ``origin`` (default: the DEM's south-west sample
at altitude 0 m, so local north runs ``0 .. H`` and east ``0 .. W``). That projection is linear in
latitude and longitude, so every DEM sample lands on a regular local grid at the DEM's native
spacing (``Δφ·M`` north by ``Δλ·N cos φ0`` east): no resampling, no interpolation error. ``origin``
moves the local origin (and the scale factors, which are those of the origin's latitude). Rasters in
a projected CRS keep their x/y axes as east/north, with the origin transformed by PROJ (grid
convergence logged; :mod:`terrain.raster`). For ``.asc``, rasters without a CRS and our ``.npz`` the
origin is only recorded in :attr:`TerrainMap.origin`.

Voids (``.asc`` NODATA cells; SRTM ``-32768``; a raster's nodata or mask and NaN; in the
matplotlib layout NaN, or ``-32768`` in an integer grid) are filled by :func:`fill_voids` and
reported with a WARNING naming the file and the filled fraction; a grid with more than
``max_void_fraction`` (default :data:`MAX_VOID_FRACTION`, 0.5) void cells is refused.
``sea_level_m`` sets the water surface the altimeter sees (:class:`TerrainMap`).

Every unusable file raises :class:`TerrainError` with a one-line message naming the file.
"""

from __future__ import annotations

import glob
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dualnav.terrain.grids import (  # noqa: F401  (fill_voids, geodetic_grid_to_map: part of this module's API)
    MAX_VOID_FRACTION,
    build_map,
    check_grid_size,
    fill_voids,
    geodetic_grid_to_map,
    require_file,
    void_limit,
)
from dualnav.terrain.npz_files import MATPLOTLIB_NPZ_KEYS, OWN_NPZ_KEYS, load_npz  # noqa: F401
from dualnav.terrain.mosaic import SRTM_VOID, is_srtm_file, load_srtm_mosaic, srtm_tile_corner  # noqa: F401
from dualnav.terrain.resample import crop_map, resample_map
from dualnav.terrain.terrain_map import GeodeticOrigin, TerrainError, TerrainMap

logger = logging.getLogger(__name__)

ASC_REQUIRED_KEYS = ("ncols", "nrows")
ASC_KNOWN_KEYS = (
    "ncols", "nrows", "xllcorner", "xllcenter", "yllcorner", "yllcenter", "cellsize", "dx", "dy", "nodata_value",
)
ARCINFO_GRID_HEADER = "hdr.adf"
"""The file that makes a folder an ArcInfo binary grid."""


@dataclass(frozen=True)
class MapSource(os.PathLike):
    """What to load and how: a built-in name or a path (file, folder, glob), with the load options.

    A path-like object (``os.fspath`` gives ``spec``), so code that takes a map path keeps working;
    :func:`load_map` reads the options from it. ``origin`` overrides the local origin,
    ``max_void_fraction`` the void limit (None: :data:`MAX_VOID_FRACTION`), ``sea_level_m`` sets a
    water surface (None: none). ``crop_north_m``/``crop_east_m`` keep the samples in those local
    ranges, and ``cell_m`` resamples to square cells of that size (area means when coarser, the
    spline when finer; :mod:`terrain.resample`), in that order, before the sea level applies.
    """

    spec: str
    origin: GeodeticOrigin | None = None
    max_void_fraction: float | None = None
    sea_level_m: float | None = None
    crop_north_m: tuple[float, float] | None = None
    crop_east_m: tuple[float, float] | None = None
    cell_m: float | None = None

    def __fspath__(self) -> str:
        return self.spec

    def __str__(self) -> str:
        return self.spec


# --------------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------------


def load_map(
    spec: str | os.PathLike | MapSource,
    origin: GeodeticOrigin | None = None,
    *,
    max_void_fraction: float | None = None,
    sea_level_m: float | None = None,
) -> TerrainMap:
    """Load a built-in map by name, or a DEM file, folder or glob by path (module docstring).

    ``origin`` overrides the geodetic local origin; ``max_void_fraction`` the void limit; ``sea_level_m``
    sets the water surface. A :class:`MapSource` carries all three (explicit arguments win). Built-in
    maps without ``origin`` and sea level are cached and shared (their arrays are read-only).
    """
    from dualnav.terrain.builtin import BUILTIN_MAPS, load_builtin

    shape: dict = {}
    if isinstance(spec, MapSource):
        origin = spec.origin if origin is None else origin
        max_void_fraction = spec.max_void_fraction if max_void_fraction is None else max_void_fraction
        sea_level_m = spec.sea_level_m if sea_level_m is None else sea_level_m
        shape = {"crop_north_m": spec.crop_north_m, "crop_east_m": spec.crop_east_m, "cell_m": spec.cell_m}
        spec = spec.spec
    if isinstance(spec, str) and spec in BUILTIN_MAPS:
        return reshape_map(load_builtin(spec, origin), **shape).with_sea_level(sea_level_m)
    if isinstance(spec, str) and not Path(spec).suffix and not Path(spec).exists() and not glob.has_magic(spec):
        builtins = ", ".join(sorted(BUILTIN_MAPS))
        raise TerrainError(f"{spec}: no such map file, and not a built-in map (built-in: {builtins})")
    files = resolve_map_files(spec)
    label = os.fspath(spec)
    if len(files) > 1 or (files[0].is_dir() and not (files[0] / ARCINFO_GRID_HEADER).is_file()):
        tiles = files if len(files) > 1 else srtm_tiles_in(files[0])
        terrain = load_srtm_mosaic(tiles, origin, max_void_fraction, label=label)
    else:
        terrain = _read_file(files[0], origin, max_void_fraction)
    terrain = reshape_map(terrain, **shape).with_sea_level(sea_level_m)
    n0, n1, e0, e1 = terrain.extent
    logger.info(
        "loaded %s: %d x %d, north %.0f..%.0f m, east %.0f..%.0f m, elevation %.1f..%.1f m%s",
        label, *terrain.elevation_m.shape, n0, n1, e0, e1, terrain.elevation_m.min(), terrain.elevation_m.max(),
        "" if sea_level_m is None else f", sea level {sea_level_m:g} m",
    )
    return terrain


def reshape_map(terrain: TerrainMap, crop_north_m=None, crop_east_m=None, cell_m: float | None = None) -> TerrainMap:
    """``terrain`` cropped to the given local ranges (either may be None: the whole axis), then resampled
    to ``cell_m`` cells (None: its own grid); see :mod:`terrain.resample`."""
    if crop_north_m is not None or crop_east_m is not None:
        n0, n1, e0, e1 = terrain.extent
        terrain = crop_map(terrain, crop_north_m or (n0, n1), crop_east_m or (e0, e1), name=terrain.name)
    if cell_m is not None:
        terrain = resample_map(terrain, cell_m, name=f"{terrain.name}@{cell_m:g}m")
        logger.info("%s: resampled to %g m cells (%d x %d)", terrain.name, cell_m, *terrain.elevation_m.shape)
    return terrain


def resolve_map_files(spec: str | os.PathLike) -> list[Path]:
    """The paths a map spec names: ``[file]``, ``[folder]``, or the sorted matches of a glob pattern.

    Raises :class:`TerrainError` for a missing file or folder, a pattern that matches nothing, or a
    pattern matching several files that are not all SRTM tiles.
    """
    text = os.fspath(spec)
    path = Path(text)
    if path.exists():
        return [path]
    if glob.has_magic(text):
        matches = sorted(Path(match) for match in glob.glob(os.path.expanduser(text)))
        if not matches:
            raise TerrainError(f"{text}: no file matches this pattern")
        if len(matches) > 1 and not all(is_srtm_file(match) for match in matches):
            others = ", ".join(str(match) for match in matches if not is_srtm_file(match))
            raise TerrainError(
                f"{text}: a pattern may match several files only if all are SRTM tiles (also matched {others})"
            )
        return matches
    raise TerrainError(f"{path}: no such map file")


def srtm_tiles_in(folder: Path) -> list[Path]:
    """The ``.hgt`` and ``.hgt.zip`` files in ``folder`` (not its sub-folders), sorted; none is an error."""
    tiles = sorted(entry for entry in folder.iterdir() if entry.is_file() and is_srtm_file(entry))
    if not tiles and folder.suffix:  # named like a file (m.npz, n45e006.hgt, dem.tif): meant as one
        raise TerrainError(f"{folder}: is a directory, not a map file (and holds no .hgt tiles or ArcInfo grid, "
                           f"{ARCINFO_GRID_HEADER})")
    if not tiles:
        raise TerrainError(
            f"{folder}: a folder with no .hgt tiles and no ArcInfo grid ({ARCINFO_GRID_HEADER}); name a map file"
        )
    return tiles


def _read_file(path: Path, origin: GeodeticOrigin | None, max_void_fraction: float | None) -> TerrainMap:
    """One file (or an ArcInfo grid folder) through the reader its name picks."""
    extension = path.suffix.lower()
    if extension == ".npz":
        return load_npz(path, origin, max_void_fraction=max_void_fraction)
    if extension == ".asc":
        return load_esri_ascii(path, origin, max_void_fraction)
    if is_srtm_file(path):
        return load_srtm_mosaic([path], origin, max_void_fraction)
    from dualnav.terrain.raster import load_raster

    return load_raster(path, origin, max_void_fraction)


def load_srtm_hgt(
    path: str | os.PathLike, origin: GeodeticOrigin | None = None, max_void_fraction: float | None = None
) -> TerrainMap:
    """Read one SRTM ``.hgt`` or ``.hgt.zip`` tile (a mosaic of one, :mod:`terrain.mosaic`)."""
    return load_srtm_mosaic([path], origin, max_void_fraction)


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


def load_esri_ascii(
    path: str | os.PathLike, origin: GeodeticOrigin | None = None, max_void_fraction: float | None = None
) -> TerrainMap:
    """Read an ESRI ASCII grid (module docstring); the local origin is the lower-left sample."""
    path = Path(path)
    require_file(path)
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
    check_grid_size(path, (nrows, ncols))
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
    limit = void_limit(max_void_fraction)
    grid = fill_voids(values.reshape(nrows, ncols), void.reshape(nrows, ncols), str(path), limit)[::-1]  # row 0 south
    logger.info("%s: local origin is the lower-left sample at projected (x %.3f, y %.3f)", path, x0, y0)
    name = path.stem
    north, east = dy * np.arange(nrows), dx * np.arange(ncols)
    return build_map(path, name, TerrainMap, north, east, grid, name=name, origin=origin)


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True
