"""SRTM ``.hgt`` tiles, alone or as a mosaic of several, into one local map.

A tile is big-endian int16, ``1201 x 1201`` (3 arc-second) or ``3601 x 3601`` (1 arc-second), row 0
at its north edge, void ``-32768``; its south-west corner comes from the file name (``N45E006.hgt``,
``S12W077.hgt``). A tile may be zipped (``N45E006.hgt.zip`` holding one ``.hgt``).

A mosaic is a rectangle of whole-degree tiles, all of one resolution. Adjacent tiles share their
edge row or column (both hold the samples on the whole degree), so ``n_lat x n_lon`` tiles of side
``n`` make one grid of ``n_lat (n - 1) + 1`` by ``n_lon (n - 1) + 1`` samples: each shared sample
appears once, with the mean of the tiles' valid values there (identical in real tiles; a void in
one tile is taken from its neighbour). Refused, naming the files: two tiles of different
resolutions, the same tile twice, and a tile missing inside the bounding rectangle (the message
names the missing tile; it is not filled as void, since a whole missing degree is a data problem
the user should see). Voids left after the merge are filled as for any map
(:func:`terrain.loaders.fill_voids`). The mosaic is mapped to the local frame by
:func:`terrain.loaders.geodetic_grid_to_map` (default origin: its south-west sample).

Limits: a 2 x 2 mosaic of 1 arc-second tiles is 7201 x 7201 samples, about 0.4 GB per copy of the
grid in float64 (the map keeps the grid and its spline coefficients, the loader a few temporaries).
"""

from __future__ import annotations

import logging
import os
import re
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dualnav.terrain.grids import MAX_VOID_FRACTION, build_map, fill_voids, geodetic_grid_to_map, require_file
from dualnav.terrain.terrain_map import GeodeticOrigin, TerrainError, TerrainMap

logger = logging.getLogger(__name__)

SRTM_VOID = -32768
"""Void marker of SRTM tiles (int16)."""

SRTM_SIZES = {1201: 3.0, 3601: 1.0}
"""SRTM samples per side -> arc-seconds per sample."""

_HGT_NAME = re.compile(r"^([NS])(\d{2})([EW])(\d{3})", re.IGNORECASE)


# --------------------------------------------------------------------------------------------------
# Pure functions
# --------------------------------------------------------------------------------------------------


def tile_name(lat: int, lon: int) -> str:
    """SRTM tile name of a south-west corner: ``(45, 6)`` -> ``"N45E006"``."""
    return f"{'N' if lat >= 0 else 'S'}{abs(lat):02d}{'E' if lon >= 0 else 'W'}{abs(lon):03d}"


def mosaic_shape(lats: list[int], lons: list[int], side: int) -> tuple[int, int]:
    """Samples ``(rows, cols)`` of the mosaic spanning the tiles: ``(n_lat (side-1) + 1, n_lon (side-1) + 1)``."""
    return (max(lats) - min(lats) + 1) * (side - 1) + 1, (max(lons) - min(lons) + 1) * (side - 1) + 1


def missing_tiles(corners: set[tuple[int, int]]) -> list[tuple[int, int]]:
    """Corners inside the bounding rectangle of ``corners`` that are not in it, south-west first."""
    lats = [lat for lat, _ in corners]
    lons = [lon for _, lon in corners]
    return [
        (lat, lon)
        for lat in range(min(lats), max(lats) + 1)
        for lon in range(min(lons), max(lons) + 1)
        if (lat, lon) not in corners
    ]


def assemble_tiles(tiles: dict[tuple[int, int], np.ndarray], side: int) -> tuple[np.ndarray, np.ndarray]:
    """Merge tiles into one north-first grid and its void mask.

    ``tiles`` maps south-west corners ``(lat, lon)`` to ``(side, side)`` int16 grids (row 0 north).
    Tile ``(lat, lon)`` starts at row ``(lat_max - lat) (side - 1)`` and column
    ``(lon - lon_min) (side - 1)``; a sample shared by several tiles gets the mean of their valid
    (not :data:`SRTM_VOID`) values, and is void only where every tile has it void.
    """
    lats = [lat for lat, _ in tiles]
    lons = [lon for _, lon in tiles]
    shape = mosaic_shape(lats, lons, side)
    total = np.zeros(shape)
    count = np.zeros(shape, dtype=np.int8)
    for (lat, lon), raw in tiles.items():
        r0 = (max(lats) - lat) * (side - 1)
        c0 = (lon - min(lons)) * (side - 1)
        valid = raw != SRTM_VOID
        total[r0 : r0 + side, c0 : c0 + side] += np.where(valid, raw, 0)
        count[r0 : r0 + side, c0 : c0 + side] += valid
    void = count == 0
    return np.divide(total, count, out=np.zeros(shape), where=~void), void


# --------------------------------------------------------------------------------------------------
# I/O
# --------------------------------------------------------------------------------------------------


def is_srtm_file(path: str | os.PathLike) -> bool:
    """The file name ends in ``.hgt`` or ``.hgt.zip`` (any case)."""
    name = Path(path).name.lower()
    return name.endswith(".hgt") or name.endswith(".hgt.zip")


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


def _tile_bytes(path: Path) -> bytes:
    """The raw bytes of a ``.hgt`` file, or of the single ``.hgt`` inside a ``.hgt.zip``."""
    require_file(path)
    if not path.name.lower().endswith(".zip"):
        try:
            return path.read_bytes()
        except OSError as err:
            raise TerrainError(f"{path}: cannot read ({err.strerror or err})") from None
    try:
        with zipfile.ZipFile(path) as archive:
            members = [info for info in archive.infolist() if info.filename.lower().endswith(".hgt")]
            if len(members) != 1:
                raise TerrainError(f"{path}: a zipped SRTM tile must hold exactly one .hgt file, found {len(members)}")
            return archive.read(members[0])
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        raise TerrainError(f"{path}: not a readable zip file ({err})") from None


def read_srtm_tile(path: str | os.PathLike) -> np.ndarray:
    """``(side, side)`` int16 samples of one tile, row 0 at the north edge; the size must be an SRTM size."""
    path = Path(path)
    data = _tile_bytes(path)
    side = next((n for n in SRTM_SIZES if len(data) == 2 * n * n), None)
    if side is None:
        raise TerrainError(
            f"{path}: {len(data)} bytes is not an SRTM tile (expected {2 * 1201 * 1201} for 1201 x 1201 "
            f"or {2 * 3601 * 3601} for 3601 x 3601; truncated or not an .hgt file)"
        )
    return np.frombuffer(data, dtype=">i2").reshape(side, side).astype(np.int16)


def load_srtm_mosaic(
    paths: Sequence[str | os.PathLike],
    origin: GeodeticOrigin | None = None,
    max_void_fraction: float | None = None,
    label: str | None = None,
) -> TerrainMap:
    """Read one SRTM tile or a rectangle of them into one map (module docstring).

    ``label`` (the folder or glob the tiles came from) names the mosaic in messages, its last part
    is the map's name (default: the single tile's stem, or ``"<first>..<last>"`` of the tile names).
    """
    tile_paths = [Path(path) for path in paths]
    if not tile_paths:
        raise TerrainError(f"{label or 'mosaic'}: no SRTM tiles given")
    corners: dict[tuple[int, int], Path] = {}
    tiles: dict[tuple[int, int], np.ndarray] = {}
    first_side: tuple[int, Path] | None = None
    for path in tile_paths:
        corner = srtm_tile_corner(path)
        if corner in corners:
            raise TerrainError(f"{path}: tile {tile_name(*corner)} given twice (also {corners[corner]})")
        raw = read_srtm_tile(path)
        if first_side is None:
            first_side = (raw.shape[0], path)
        elif raw.shape[0] != first_side[0]:
            raise TerrainError(
                f"{path}: {raw.shape[0]} x {raw.shape[0]} samples, but {first_side[1]} has "
                f"{first_side[0]} x {first_side[0]}: a mosaic needs tiles of one resolution"
            )
        corners[corner] = path
        tiles[corner] = raw
    if len(tile_paths) == 1:
        name = tile_paths[0].name.split(".")[0]
        source = str(tile_paths[0])
    else:
        ordered = sorted(corners)
        name = Path(label).name if label else f"{tile_name(*ordered[0])}..{tile_name(*ordered[-1])}"
        source = label or name
    missing = missing_tiles(set(corners))
    if missing:
        names = ", ".join(tile_name(*corner) for corner in missing)
        raise TerrainError(f"{source}: tile(s) {names} missing inside the mosaic's bounding rectangle")
    assert first_side is not None  # set by the first of the (non-empty) tiles
    side = first_side[0]
    grid, void = assemble_tiles(tiles, side)
    limit = MAX_VOID_FRACTION if max_void_fraction is None else max_void_fraction
    elevation = fill_voids(grid, void, source, limit)
    lat_south = float(min(lat for lat, _ in corners))
    lon_west = float(min(lon for _, lon in corners))
    step = 1.0 / (side - 1)
    if len(tile_paths) > 1:
        logger.info("%s: mosaic of %d SRTM tiles, %d x %d samples", source, len(tile_paths), *grid.shape)
    return build_map(Path(source), name, geodetic_grid_to_map, elevation, lat_south, lon_west, step, step, name, origin)
