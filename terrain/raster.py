"""Read any raster GDAL reads through ``rasterio``: GeoTIFF, ESRI ``.flt``/``.hdr``, ArcInfo ``.adf``, ``.img``, ...

Band 1 is the elevation (a multi-band raster is read from band 1, logged at INFO). Values are
``raw · scale + offset`` (the band's scale and offset, GDAL's convention) in the band's vertical
unit: metres when none is given, international or US survey feet converted to metres
(:data:`VERTICAL_UNITS`); any other unit is refused. Void cells are the band's nodata value or mask,
and NaN; they are filled by :func:`terrain.loaders.fill_voids` (more than ``max_void_fraction``:
refused).

Samples are the pixel centres: GDAL's geotransform always locates the outer corner of the first
pixel (for a "pixel is point" GeoTIFF GDAL shifts the tie point by half a pixel when it reads it),
so sample ``(r, c)`` lies at ``T · (c + ½, r + ½)``. A rotated or sheared geotransform is refused;
columns running west or rows running south are flipped.

Mapping to the local NED frame, by the raster's CRS:

Geographic (latitude/longitude, e.g. EPSG:4326)
    The samples form a regular latitude/longitude grid, mapped exactly onto a regular local grid by
    the equirectangular projection of :func:`terrain.loaders.geodetic_grid_to_map` around
    ``origin`` (default: the south-west sample at 0 m). The latitudes and longitudes are taken as
    WGS84 ones (another datum, e.g. NAD83 or ED50, shifts the whole map rigidly by its datum offset;
    logged at INFO).
Projected (metres or feet, e.g. UTM)
    The raster's x and y axes are taken as east and north, scaled to metres by the CRS's linear unit:
    ``east = (x - x0) k_u``, ``north = (y - y0) k_u`` with ``(x0, y0)`` the south-west sample (or
    ``origin`` projected into the CRS). The geodetic origin is ``(x0, y0)`` transformed to WGS84
    latitude/longitude with ``rasterio.warp.transform`` (PROJ). Approximations: grid north is not
    true north, it is turned by the grid convergence ``γ`` (for UTM ``γ ≈ Δλ sin φ``, up to about
    2.5° at the edge of a zone at 45° N), and grid metres are true metres times the point scale
    factor ``k`` (0.9996..1.001 in a UTM zone). Both are computed at the origin and logged at INFO
    (:func:`grid_convergence`); over a 30 km map at ``γ = 2°`` a point 15 km from the origin sits
    about 500 m east or west of where true-north axes would put it, but the map, the vehicle and
    the companion all use the same local frame, so navigation is consistent.
No CRS
    As ``.asc``: projected metres, east and north, with a WARNING; ``origin`` is only recorded. A
    raster with no georeferencing at all (no geotransform) is refused.

Every unusable file raises :class:`TerrainError` with one line naming the file.
"""

from __future__ import annotations

import logging
import math
import os
import warnings
from pathlib import Path

import numpy as np

from dualnav.terrain.grids import MAX_VOID_FRACTION, build_map, check_grid_size, fill_voids, geodetic_grid_to_map
from dualnav.terrain.terrain_map import GeodeticOrigin, TerrainError, TerrainMap, metres_per_radian

logger = logging.getLogger(__name__)

VERTICAL_UNITS = {
    "": 1.0, "m": 1.0, "metre": 1.0, "metres": 1.0, "meter": 1.0, "meters": 1.0,
    "ft": 0.3048, "foot": 0.3048, "feet": 0.3048, "international foot": 0.3048,
    "us survey foot": 1200.0 / 3937.0, "us-ft": 1200.0 / 3937.0, "ftus": 1200.0 / 3937.0,
    "foot_us": 1200.0 / 3937.0,
}
"""Band unit (lower case) -> metres per unit."""

SHEAR_RTOL = 1e-9
"""Largest ``|b|, |d|`` of a geotransform, relative to the pixel size, taken as no rotation."""

CONVERGENCE_STEP_M = 1000.0
"""Grid-north step used to measure the grid convergence and scale factor."""


# --------------------------------------------------------------------------------------------------
# Pure functions
# --------------------------------------------------------------------------------------------------


def sample_axes(transform, rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates of a north-up geotransform: ``(x (cols,), y (rows,))``.

    ``x_c = x_0 + a (c + ½)``, ``y_r = y_0 + e (r + ½)`` for ``T = (a, b, x_0, d, e, y_0)`` with
    ``b = d = 0``.
    """
    x = transform.c + transform.a * (np.arange(cols) + 0.5)
    y = transform.f + transform.e * (np.arange(rows) + 0.5)
    return x, y


def north_up_slices(x: np.ndarray, y: np.ndarray) -> tuple[slice, slice]:
    """``(rows, cols)`` slices that make ``x`` (columns) ascend and ``y`` (rows) descend: row 0 north."""
    rows = slice(None, None, -1) if y[-1] > y[0] else slice(None)
    cols = slice(None, None, -1) if x[-1] < x[0] else slice(None)
    return rows, cols


def vertical_unit_factor(unit: str | None) -> float | None:
    """Metres per vertical unit (:data:`VERTICAL_UNITS`); None for an unknown unit."""
    return VERTICAL_UNITS.get((unit or "").strip().lower())


def convergence_from_step(lat_deg: float, dlat_deg: float, dlon_deg: float, step_m: float) -> tuple[float, float]:
    """Grid convergence and scale from one grid-north step of ``step_m`` grid metres.

    The step moves ``dN = M(φ) Δφ`` north and ``dE = N(φ) cos φ Δλ`` east (true metres), so
    ``γ = atan2(dE, dN)`` (degrees, positive when grid north points east of true north) and
    ``k = sqrt(dN² + dE²) / step_m``.
    """
    m_lat, m_lon = metres_per_radian(lat_deg)
    d_north = m_lat * math.radians(dlat_deg)
    d_east = m_lon * math.radians(dlon_deg)
    return math.degrees(math.atan2(d_east, d_north)), math.hypot(d_north, d_east) / step_m


# --------------------------------------------------------------------------------------------------
# I/O
# --------------------------------------------------------------------------------------------------


def crs_label(crs) -> str:
    """A short name of a CRS for messages: ``EPSG:32632``, else its PROJ projection name."""
    epsg = crs.to_epsg()
    if epsg is not None:
        return f"EPSG:{epsg}"
    return f"proj={crs.to_dict().get('proj', 'unknown')}"


def grid_convergence(crs, x: float, y: float, metres_per_unit: float) -> tuple[float, float]:
    """``(γ degrees, k)`` of a projected CRS at ``(x, y)`` (:func:`convergence_from_step`, via PROJ)."""
    from rasterio.warp import transform as warp_transform

    step = CONVERGENCE_STEP_M / metres_per_unit
    lons, lats = warp_transform(crs, "EPSG:4326", [x, x], [y, y + step])
    return convergence_from_step(lats[0], lats[1] - lats[0], lons[1] - lons[0], CONVERGENCE_STEP_M)


def _read_band(path: Path, dataset) -> tuple[np.ndarray, np.ndarray]:
    """Band 1 in metres and its void mask (nodata, mask band, NaN)."""
    if dataset.count > 1:
        logger.info("%s: %d bands, elevation read from band 1", path, dataset.count)
    unit = dataset.units[0] if dataset.units else None
    to_metres = vertical_unit_factor(unit)
    if to_metres is None:
        raise TerrainError(f"{path}: unknown vertical unit {unit!r} of band 1 (known: metres, feet, US survey feet)")
    band = dataset.read(1, masked=True)
    values = np.asarray(band.data, dtype=float)
    void = np.ma.getmaskarray(band) | np.isnan(values)
    if np.any(np.isinf(values[~void])):
        raise TerrainError(f"{path}: infinite values in band 1")
    scale = dataset.scales[0] if dataset.scales else 1.0
    offset = dataset.offsets[0] if dataset.offsets else 0.0
    values = (np.where(void, 0.0, values) * scale + offset) * to_metres
    if to_metres != 1.0:
        logger.info("%s: elevations in %s, converted to metres (x %.10g)", path, unit, to_metres)
    return values, void


def _gdal_reason(err: Exception, path: Path) -> str:
    """GDAL's first message line without the file name it repeats."""
    text = (str(err).splitlines() or [""])[0]
    for name in (str(path), path.name):
        text = text.replace(f"'{name}'", "").replace(name, "")
    return text.strip(" :") or type(err).__name__


def _check_transform(path: Path, transform) -> None:
    size = max(abs(transform.a), abs(transform.e))
    if abs(transform.b) > SHEAR_RTOL * size or abs(transform.d) > SHEAR_RTOL * size:
        raise TerrainError(
            f"{path}: rotated or sheared geotransform (b = {transform.b:g}, d = {transform.d:g}); "
            "warp it north-up first (gdalwarp)"
        )
    if transform.a == 0.0 or transform.e == 0.0:
        raise TerrainError(f"{path}: degenerate geotransform (pixel size {transform.a:g} x {transform.e:g})")


def load_raster(
    path: str | os.PathLike, origin: GeodeticOrigin | None = None, max_void_fraction: float | None = None
) -> TerrainMap:
    """Read band 1 of a raster GDAL reads and map it to the local NED frame (module docstring)."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioError

    path = Path(path)
    max_void_fraction = MAX_VOID_FRACTION if max_void_fraction is None else max_void_fraction
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with rasterio.open(path) as dataset:
                crs, transform = dataset.crs, dataset.transform
                if crs is None and transform.is_identity:
                    raise TerrainError(f"{path}: no georeferencing (no CRS and no geotransform)")
                _check_transform(path, transform)
                values, void = _read_band(path, dataset)
    except TerrainError:
        raise
    except (RasterioError, OSError, ValueError) as err:
        reason = _gdal_reason(err, path)
        raise TerrainError(f"{path}: not a raster GDAL can read ({reason})") from None
    rows, cols = values.shape
    check_grid_size(path, (rows, cols))
    x, y = sample_axes(transform, rows, cols)
    row_order, col_order = north_up_slices(x, y)
    values, void, x, y = values[row_order, col_order], void[row_order, col_order], x[col_order], y[row_order]
    elevation = fill_voids(values, void, str(path), max_void_fraction)
    name = path.stem
    if crs is not None and crs.is_geographic:
        unit_name, radians_per_unit = crs.units_factor
        to_degrees = radians_per_unit / math.radians(1.0)
        if crs.to_epsg() != 4326:
            logger.info("%s: geographic CRS %s taken as WGS84 latitude/longitude", path, crs_label(crs))
        lon_west, lat_south = x[0] * to_degrees, y[-1] * to_degrees
        dlon, dlat = (x[1] - x[0]) * to_degrees, (y[0] - y[1]) * to_degrees
        if not (-90.0 < lat_south and lat_south + (rows - 1) * dlat < 90.0):
            raise TerrainError(f"{path}: latitudes {lat_south:g}..{lat_south + (rows - 1) * dlat:g} deg out of range")
        return build_map(path, name, geodetic_grid_to_map, elevation, lat_south, lon_west, dlat, dlon, name, origin)
    if crs is None:
        logger.warning(
            "%s: no CRS; x and y taken as projected metres (east, north), origin at the south-west sample", path
        )
        north, east = y[::-1] - y[-1], x - x[0]
        return build_map(path, name, TerrainMap, north, east, elevation[::-1], name=name, origin=origin)
    return _projected_map(path, name, crs, x, y, elevation, origin)


def _projected_map(path: Path, name: str, crs, x, y, elevation, origin: GeodeticOrigin | None) -> TerrainMap:
    """Local map of a projected raster: x, y as east, north in metres around the origin (module docstring)."""
    from rasterio.errors import CRSError
    from rasterio.warp import transform as warp_transform

    try:
        unit_name, to_metres = crs.linear_units_factor
    except CRSError:
        to_metres = None
    if not to_metres or not math.isfinite(to_metres):
        raise TerrainError(
            f"{path}: unknown linear units of the CRS {crs_label(crs)} (not a geographic or projected CRS GDAL knows)"
        )
    if origin is None:
        x0, y0 = float(x[0]), float(y[-1])
        lons, lats = warp_transform(crs, "EPSG:4326", [x0], [y0])
        try:
            origin = GeodeticOrigin(float(lats[0]), float(lons[0]), 0.0)
        except TerrainError as err:
            label = crs_label(crs)
            raise TerrainError(f"{path}: the south-west sample has no WGS84 position in {label} ({err})") from None
    else:
        xs, ys = warp_transform("EPSG:4326", crs, [origin.lon_deg], [origin.lat_deg])
        x0, y0 = float(xs[0]), float(ys[0])
        if not (math.isfinite(x0) and math.isfinite(y0)):
            raise TerrainError(f"{path}: origin {origin.lat_deg:g} N {origin.lon_deg:g} E is outside {crs_label(crs)}")
    gamma, scale = grid_convergence(crs, x0, y0, to_metres)
    logger.info(
        "%s: projected CRS %s (%s); local origin at x %.3f, y %.3f = %.6f N, %.6f E; grid convergence %.3f deg "
        "(grid north east of true north), scale factor %.6f",
        path, crs_label(crs), unit_name, x0, y0, origin.lat_deg, origin.lon_deg, gamma, scale,
    )
    north = (y[::-1] - y0) * to_metres
    east = (x - x0) * to_metres
    return build_map(path, name, TerrainMap, north, east, elevation[::-1], name=name, origin=origin)
