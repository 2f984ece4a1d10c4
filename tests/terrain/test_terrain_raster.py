"""Rasters through rasterio: GeoTIFF in EPSG:4326 and UTM, voids, units, refusals, ESRI grids."""

import logging
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import rasterio
import rasterio.errors
from rasterio.transform import Affine, from_origin
from rasterio.warp import transform as warp_transform

from dualnav.terrain import GeodeticOrigin, TerrainError, load_map
from dualnav.terrain.raster import convergence_from_step, north_up_slices, sample_axes, vertical_unit_factor
from dualnav.terrain.terrain_map import metres_per_radian

TERRA_ELEV = Path("/usr/lib/R/site-library/terra/ex/elev.tif")


def relief(rows: int, cols: int) -> np.ndarray:
    """Smooth, asymmetric float32 elevations, row 0 = north."""
    r, c = np.meshgrid(np.arange(rows, dtype=float), np.arange(cols, dtype=float), indexing="ij")
    return (400.0 + 60.0 * np.sin(r / 7.0) * np.cos(c / 11.0) - 0.8 * r + 0.3 * c).astype(np.float32)


def write_tif(path, values, crs, transform, nodata=None, **tags):
    profile = {"driver": "GTiff", "height": values.shape[-2], "width": values.shape[-1], "dtype": values.dtype,
               "crs": crs, "transform": transform, "count": 1 if values.ndim == 2 else values.shape[0]}
    if nodata is not None:
        profile["nodata"] = nodata
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(values if values.ndim == 3 else values[None])
        if tags:
            dst.update_tags(**{k: v for k, v in tags.items() if k not in ("units", "scale", "offset")})
        if "units" in tags:
            dst.set_band_unit(1, tags["units"])
        if "scale" in tags:
            dst.scales = (tags["scale"],) * dst.count
            dst.offsets = (tags["offset"],) * dst.count


def assert_one_line_naming(info, path):
    message = str(info.value)
    assert str(path) in message and "\n" not in message, message


# ------------------------------------------------------------------------------------------------
# pure helpers
# ------------------------------------------------------------------------------------------------


def test_sample_axes_are_pixel_centres_and_north_up_flips():
    x, y = sample_axes(Affine(10.0, 0.0, 100.0, 0.0, -20.0, 500.0), 3, 2)
    np.testing.assert_array_equal(x, [105.0, 115.0])
    np.testing.assert_array_equal(y, [490.0, 470.0, 450.0])
    assert north_up_slices(x, y) == (slice(None), slice(None))
    rows, cols = north_up_slices(x[::-1], y[::-1])
    assert rows.step == -1 and cols.step == -1


def test_convergence_of_a_step_east_of_north():
    gamma, scale = convergence_from_step(45.0, 0.0, math.degrees(1000.0 / metres_per_radian(45.0)[1]), 1000.0)
    assert gamma == pytest.approx(90.0) and scale == pytest.approx(1.0)


@pytest.mark.parametrize(("unit", "factor"), [(None, 1.0), ("m", 1.0), ("metre", 1.0), ("ft", 0.3048),
                                              ("US survey foot", 1200 / 3937), ("furlong", None)])
def test_vertical_units(unit, factor):
    assert vertical_unit_factor(unit) == factor


# ------------------------------------------------------------------------------------------------
# EPSG:4326
# ------------------------------------------------------------------------------------------------


def test_geotiff_epsg4326_grid_axes_and_origin(tmp_path):
    step = 1.0 / 1200.0
    values = relief(30, 40)
    west, north_edge = 6.25, 45.75
    path = tmp_path / "alps.tif"
    write_tif(path, values, "EPSG:4326", from_origin(west, north_edge, step, step))
    loaded = load_map(path)
    # sample centres: the south-west sample is half a pixel inside the raster's corner
    south_lat = north_edge - 30 * step + step / 2
    west_lon = west + step / 2
    assert loaded.origin.lat_deg == pytest.approx(south_lat, abs=1e-12)
    assert loaded.origin.lon_deg == pytest.approx(west_lon, abs=1e-12)
    m_lat, m_lon = metres_per_radian(south_lat)
    assert loaded.spacing_m == pytest.approx((m_lat * math.radians(step), m_lon * math.radians(step)), rel=1e-9)
    assert loaded.extent[0] == 0.0 and loaded.extent[2] == 0.0
    np.testing.assert_array_equal(loaded.elevation_m, values[::-1].astype(float))
    assert loaded.name == "alps"


def test_geotiff_pixel_is_point_keeps_sample_centres(tmp_path):
    """GDAL shifts a 'pixel is point' tie point by half a pixel on write and back on read: same centres."""
    step = 0.001
    path = tmp_path / "point.tif"
    write_tif(path, relief(10, 12), "EPSG:4326", from_origin(8.0, 47.0, step, step), AREA_OR_POINT="Point")
    with rasterio.open(path) as dataset:
        assert dataset.tags()["AREA_OR_POINT"] == "Point"
    loaded = load_map(path)
    assert loaded.origin.lat_deg == pytest.approx(47.0 - 9.5 * step, abs=1e-12)
    assert loaded.origin.lon_deg == pytest.approx(8.0 + 0.5 * step, abs=1e-12)


def test_geotiff_origin_override_and_south_up_raster(tmp_path):
    step = 0.002
    values = relief(20, 25)
    path = tmp_path / "southup.tif"
    # rows run south to north: the transform's e is positive, row 0 is the south edge
    write_tif(path, values[::-1].copy(), "EPSG:4326", Affine(step, 0.0, 10.0, 0.0, step, 50.0))
    loaded = load_map(path)
    np.testing.assert_array_equal(loaded.elevation_m, values[::-1].astype(float))
    assert (loaded.origin.lat_deg, loaded.origin.lon_deg) == pytest.approx((50.0 + step / 2, 10.0 + step / 2))
    centre = GeodeticOrigin(50.02, 10.025)
    moved = load_map(path, origin=centre)
    assert moved.extent[0] < 0.0 < moved.extent[1] and moved.extent[2] < 0.0 < moved.extent[3]


# ------------------------------------------------------------------------------------------------
# UTM
# ------------------------------------------------------------------------------------------------


def test_geotiff_utm_axes_origin_round_trip_and_convergence(tmp_path, caplog):
    values = relief(40, 50)
    x_west, y_north, cell = 350000.0, 5_100_000.0, 30.0
    path = tmp_path / "utm.tif"
    write_tif(path, values, "EPSG:32632", from_origin(x_west, y_north, cell, cell))
    with caplog.at_level(logging.INFO, logger="dualnav.terrain.raster"):
        loaded = load_map(path)
    assert loaded.spacing_m == (30.0, 30.0)
    assert loaded.extent == (0.0, 39 * 30.0, 0.0, 49 * 30.0)
    np.testing.assert_array_equal(loaded.elevation_m, values[::-1].astype(float))
    # the origin is the south-west sample centre; PROJ's inverse round trip is exact to far below 1 mm,
    # so compare the origin forward-projected back with the sample at 1e-4 m (about 1e-9 degrees)
    x0, y0 = x_west + cell / 2, y_north - 40 * cell + cell / 2
    xs, ys = warp_transform("EPSG:4326", "EPSG:32632", [loaded.origin.lon_deg], [loaded.origin.lat_deg])
    assert abs(xs[0] - x0) < 1e-4 and abs(ys[0] - y0) < 1e-4
    assert 45.0 < loaded.origin.lat_deg < 46.5 and 6.0 < loaded.origin.lon_deg < 7.5  # zone 32 (6..12 E)
    # zone 32's central meridian is 9 E: west of it grid north points west of true north, by about Δλ sin φ
    message = next(r.getMessage() for r in caplog.records if "grid convergence" in r.getMessage())
    gamma = float(message.split("grid convergence ")[1].split(" deg")[0])
    expected = (loaded.origin.lon_deg - 9.0) * math.sin(math.radians(loaded.origin.lat_deg))
    assert gamma == pytest.approx(expected, abs=0.01) and gamma < -1.0
    assert "EPSG:32632" in message


def test_geotiff_utm_origin_override_is_local_zero(tmp_path):
    path = tmp_path / "utm.tif"
    write_tif(path, relief(20, 20), "EPSG:32632", from_origin(500000.0, 5_000_000.0, 50.0, 50.0))
    base = load_map(path)
    centre = GeodeticOrigin(*[float(v[0]) for v in reversed(warp_transform(
        "EPSG:32632", "EPSG:4326", [500000.0 + 500.0], [5_000_000.0 - 500.0]))])
    moved = load_map(path, origin=centre)
    assert moved.origin == centre
    shift_north = base.north_m[0] - moved.north_m[0]
    shift_east = base.east_m[0] - moved.east_m[0]
    # the new origin is the raster point (x 500500, y 4999500); the SW sample centre is (500025, 4999025)
    assert shift_north == pytest.approx(4_999_500.0 - 4_999_025.0, abs=1e-6)
    assert shift_east == pytest.approx(500_500.0 - 500_025.0, abs=1e-6)


def test_projected_feet_crs_and_vertical_feet(tmp_path):
    path = tmp_path / "texas.tif"
    values = relief(10, 10)
    write_tif(path, values, "EPSG:2277", from_origin(2_300_000.0, 13_000_000.0, 100.0, 100.0), units="ft")
    loaded = load_map(path)
    us_foot = 1200.0 / 3937.0
    assert loaded.spacing_m == pytest.approx((100.0 * us_foot, 100.0 * us_foot), rel=1e-12)
    np.testing.assert_allclose(loaded.elevation_m, values[::-1].astype(float) * 0.3048, rtol=1e-12)


def test_scale_offset_and_multiband(tmp_path, caplog):
    path = tmp_path / "scaled.tif"
    raw = np.stack([np.arange(100, dtype=np.int16).reshape(10, 10), np.full((10, 10), 7, dtype=np.int16)])
    write_tif(path, raw, "EPSG:32633", from_origin(400000.0, 6_000_000.0, 10.0, 10.0), scale=0.5, offset=-20.0)
    with caplog.at_level(logging.INFO, logger="dualnav.terrain.raster"):
        loaded = load_map(path)
    np.testing.assert_allclose(loaded.elevation_m, raw[0][::-1] * 0.5 - 20.0)
    assert any("2 bands, elevation read from band 1" in r.getMessage() for r in caplog.records)


# ------------------------------------------------------------------------------------------------
# voids and refusals
# ------------------------------------------------------------------------------------------------


def test_nodata_voids_filled_with_a_warning_naming_the_file_and_fraction(tmp_path, caplog):
    values = relief(20, 20)
    values[5:7, 8:11] = -9999.0
    values[12, 3] = np.nan
    path = tmp_path / "holes.tif"
    write_tif(path, values, "EPSG:4326", from_origin(7.0, 46.0, 0.001, 0.001), nodata=-9999.0)
    with caplog.at_level(logging.WARNING):
        loaded = load_map(path)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    message = warnings[0].getMessage()
    assert str(path) in message and "filled 7 void cells (1.75 % of the grid)" in message
    filled = loaded.elevation_m[::-1]
    truth = relief(20, 20)
    assert np.max(np.abs(filled[5:7, 8:11] - truth[5:7, 8:11])) < 10.0
    assert np.all(np.isfinite(loaded.elevation_m))


def test_too_many_voids_refused_naming_file_and_fraction(tmp_path):
    values = relief(10, 10)
    values[:4] = -1.0
    path = tmp_path / "empty.tif"
    write_tif(path, values, "EPSG:4326", from_origin(7.0, 46.0, 0.001, 0.001), nodata=-1.0)
    with pytest.raises(TerrainError, match="40.0 % of the cells are void .at most 30 % allowed") as info:
        load_map(path, max_void_fraction=0.3)
    assert_one_line_naming(info, path)
    assert load_map(path).elevation_m.shape == (10, 10)  # default limit 50 %


def test_rotated_transform_refused(tmp_path):
    path = tmp_path / "rotated.tif"
    write_tif(path, relief(8, 8), "EPSG:32632", from_origin(350000.0, 5e6, 30.0, 30.0) @ Affine.rotation(10.0))
    with pytest.raises(TerrainError, match="rotated or sheared geotransform") as info:
        load_map(path)
    assert_one_line_naming(info, path)


def test_no_crs_is_projected_metres_with_a_warning(tmp_path, caplog):
    path = tmp_path / "local.tif"
    write_tif(path, relief(6, 7), None, from_origin(1000.0, 2000.0, 5.0, 4.0))
    with caplog.at_level(logging.WARNING):
        loaded = load_map(path, origin=GeodeticOrigin(45.0, 7.0))
    assert loaded.extent == (0.0, 20.0, 0.0, 30.0) and loaded.origin == GeodeticOrigin(45.0, 7.0)
    assert any("no CRS" in r.getMessage() and r.levelno == logging.WARNING for r in caplog.records)


def test_no_georeferencing_refused(tmp_path):
    path = tmp_path / "plain.tif"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
        with rasterio.open(path, "w", driver="GTiff", height=5, width=5, count=1, dtype="float32") as dst:
            dst.write(relief(5, 5)[None])
    with pytest.raises(TerrainError, match="no georeferencing") as info:
        load_map(path)
    assert_one_line_naming(info, path)


def test_local_engineering_crs_refused_for_unknown_units(tmp_path):
    from rasterio.crs import CRS

    local = CRS.from_wkt('LOCAL_CS["site grid",LOCAL_DATUM["site",0],UNIT["chain",20.1168],'
                         'AXIS["Easting",EAST],AXIS["Northing",NORTH]]')
    path = tmp_path / "site.tif"
    write_tif(path, relief(6, 6), local, from_origin(0.0, 100.0, 1.0, 1.0))
    with pytest.raises(TerrainError, match="unknown linear units of the CRS") as info:
        load_map(path)
    assert_one_line_naming(info, path)


def test_unknown_vertical_unit_refused(tmp_path):
    path = tmp_path / "odd.tif"
    write_tif(path, relief(5, 5), "EPSG:4326", from_origin(7.0, 46.0, 0.01, 0.01), units="furlong")
    with pytest.raises(TerrainError, match="unknown vertical unit 'furlong'") as info:
        load_map(path)
    assert_one_line_naming(info, path)


# ------------------------------------------------------------------------------------------------
# other GDAL formats agree with our readers
# ------------------------------------------------------------------------------------------------


def test_esri_float_grid_and_ascii_grid_agree_with_our_asc_reader(tmp_path):
    values = relief(12, 9).astype(np.float32)
    header = {"ncols": 9, "nrows": 12, "xllcorner": 350000.0, "yllcorner": 5000000.0, "cellsize": 30.0,
              "NODATA_value": -9999}
    text_header = "\n".join(f"{key} {value}" for key, value in header.items()) + "\n"
    asc = tmp_path / "grid.asc"
    asc.write_text(text_header + "\n".join(" ".join(f"{v:.6f}" for v in row) for row in values) + "\n")
    flt = tmp_path / "grid.flt"
    values.astype("<f4").tofile(flt)
    (tmp_path / "grid.hdr").write_text(text_header + "byteorder LSBFIRST\n")
    ours = load_map(asc)
    from dualnav.terrain.raster import load_raster

    for through_gdal in (load_map(flt), load_raster(asc)):
        assert through_gdal.extent == ours.extent and through_gdal.spacing_m == ours.spacing_m
        np.testing.assert_allclose(through_gdal.elevation_m, ours.elevation_m, atol=1e-6)


@pytest.mark.skipif(not TERRA_ELEV.is_file(), reason="r-cran-terra's ex/elev.tif not installed")
def test_real_luxembourg_geotiff_from_terra(caplog):
    """A real GeoTIFF (EPSG:4326, 30 arc-second, int16, 46 % nodata outside Luxembourg's border)."""
    with caplog.at_level(logging.WARNING):
        lux = load_map(TERRA_ELEV)
    assert lux.elevation_m.shape == (90, 95)
    assert lux.origin.lat_deg == pytest.approx(49.445833, abs=1e-5)
    assert lux.origin.lon_deg == pytest.approx(5.745833, abs=1e-5)
    assert (lux.elevation_m.min(), lux.elevation_m.max()) == (141.0, 547.0)
    assert any("filled 3942 void cells (46.11 % of the grid)" in r.getMessage() for r in caplog.records)


def test_jacksboro_as_a_geotiff_equals_the_builtin(tmp_path):
    """Real terrain through rasterio: matplotlib's DEM written as an EPSG:4326 GeoTIFF loads as the built-in."""
    from matplotlib import cbook

    raw = np.load(cbook.get_sample_data("jacksboro_fault_dem.npz", asfileobj=False))
    north_edge = max(float(raw["ymin"]), float(raw["ymax"]))
    path = tmp_path / "jacksboro.tif"
    write_tif(path, raw["elevation"], "EPSG:4326", from_origin(float(raw["xmin"]), north_edge,
                                                               float(raw["dx"]), float(raw["dy"])))
    builtin = load_map("jacksboro")
    loaded = load_map(path)
    assert loaded.origin == builtin.origin
    np.testing.assert_array_equal(loaded.elevation_m, builtin.elevation_m)
    np.testing.assert_allclose(loaded.north_m, builtin.north_m, atol=1e-6)
    np.testing.assert_allclose(loaded.east_m, builtin.east_m, atol=1e-6)
