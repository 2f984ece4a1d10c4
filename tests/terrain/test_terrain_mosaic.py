"""SRTM mosaics: real-size 1201 x 1201 tiles written here, named by folder, glob or zipped."""

import logging
import zipfile

import numpy as np
import pytest

from dualnav.terrain import GeodeticOrigin, TerrainError, geodetic_to_local, load_map
from dualnav.terrain.mosaic import assemble_tiles, missing_tiles, mosaic_shape, tile_name

SIDE = 1201


def tile_values(lat_south: int, lon_west: int) -> np.ndarray:
    """(1201, 1201) int16, row 0 north: one smooth function of (lat, lon), so shared edges agree."""
    lat = lat_south + 1.0 - np.arange(SIDE) / (SIDE - 1)
    lon = lon_west + np.arange(SIDE) / (SIDE - 1)
    value = 900.0 + 300.0 * np.sin(2.0 * lat[:, None]) * np.cos(3.0 * lon[None, :]) + 50.0 * (lon[None, :] - 6.0)
    return np.round(value).astype(np.int16)


def write_tile(folder, lat, lon, values=None, zipped=False):
    values = tile_values(lat, lon) if values is None else values
    name = tile_name(lat, lon) + ".hgt"
    if not zipped:
        path = folder / name
        values.astype(">i2").tofile(path)
        return path
    path = folder / (name + ".zip")
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(name, values.astype(">i2").tobytes())
    return path


# ------------------------------------------------------------------------------------------------
# pure functions
# ------------------------------------------------------------------------------------------------


def test_tile_names_shape_and_missing():
    assert tile_name(45, 6) == "N45E006" and tile_name(-12, -77) == "S12W077"
    assert mosaic_shape([45, 45], [6, 7], 1201) == (1201, 2401)
    assert missing_tiles({(45, 6), (46, 7)}) == [(45, 7), (46, 6)]


def test_assemble_shares_edges_and_takes_a_void_from_the_neighbour():
    west = np.arange(16, dtype=np.int16).reshape(4, 4)
    east = west + 3
    west[1, 3] = -32768  # void on the shared column in the west tile only
    grid, void = assemble_tiles({(0, 0): west, (0, 1): east}, 4)
    assert grid.shape == (4, 7) and not void.any()
    np.testing.assert_array_equal(grid[:, 4:], east[:, 1:])
    assert grid[1, 3] == east[1, 0]
    assert grid[0, 3] == (west[0, 3] + east[0, 0]) / 2  # disagreeing shared samples: their mean


# ------------------------------------------------------------------------------------------------
# 2-tile mosaic
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def two_tiles(tmp_path_factory):
    folder = tmp_path_factory.mktemp("srtm")
    write_tile(folder, 45, 6)
    write_tile(folder, 45, 7, zipped=True)
    return folder


def test_two_tile_mosaic_edge_once_continuous_and_equal_to_each_tile(two_tiles):
    mosaic = load_map(two_tiles)
    assert mosaic.elevation_m.shape == (SIDE, 2 * SIDE - 1)  # the shared column appears once
    assert mosaic.origin == GeodeticOrigin(45.0, 6.0, 0.0)
    west, east = load_map(two_tiles / "N45E006.hgt"), load_map(two_tiles / "N45E007.hgt.zip")
    np.testing.assert_array_equal(mosaic.elevation_m[:, :SIDE], west.elevation_m)
    np.testing.assert_array_equal(mosaic.elevation_m[:, SIDE - 1 :], east.elevation_m)
    assert mosaic.spacing_m == pytest.approx(west.spacing_m, rel=1e-12)
    # the east tile's samples sit at the mosaic's local coordinates of their latitude/longitude
    north, east_m = geodetic_to_local(45.0 + 300 / 1200, 7.0 + 450 / 1200, mosaic.origin)
    assert float(mosaic.elevation(north, east_m)) == pytest.approx(float(tile_values(45, 7)[900, 450]), abs=1e-6)
    # continuous across the 7 E seam: no step between the last columns of one tile and the first of the next
    seam = SIDE - 1
    steps = np.abs(np.diff(mosaic.elevation_m[:, seam - 3 : seam + 4], axis=1))
    assert steps.max() <= np.abs(np.diff(mosaic.elevation_m[:, 100:107], axis=1)).max() + 2.0
    north_line = np.linspace(1000.0, 90000.0, 50)
    east_seam = mosaic.east_m[seam]
    left = mosaic.elevation(north_line, east_seam - 1e-6)
    right = mosaic.elevation(north_line, east_seam + 1e-6)
    np.testing.assert_allclose(left, right, atol=1e-3)


def test_mosaic_by_glob_equals_mosaic_by_folder(two_tiles):
    by_glob = load_map(str(two_tiles / "N45E00[67].hgt*"))
    by_folder = load_map(two_tiles)
    np.testing.assert_array_equal(by_glob.elevation_m, by_folder.elevation_m)
    assert by_glob.name == "N45E00[67].hgt*" and by_folder.name == two_tiles.name


def test_mosaic_voids_filled_with_warning(tmp_path, caplog):
    values = tile_values(10, 20)
    values[100:110, 200:210] = -32768
    write_tile(tmp_path, 10, 20, values)
    write_tile(tmp_path, 11, 20)
    with caplog.at_level(logging.WARNING):
        mosaic = load_map(tmp_path)
    assert mosaic.elevation_m.shape == (2 * SIDE - 1, SIDE)
    message = " ".join(r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    assert f"{tmp_path}: filled 100 void cells (0.00 % of the grid)" in message


# ------------------------------------------------------------------------------------------------
# refusals
# ------------------------------------------------------------------------------------------------


def test_missing_tile_inside_the_rectangle_is_named(tmp_path):
    write_tile(tmp_path, 45, 6)
    write_tile(tmp_path, 46, 7)
    with pytest.raises(TerrainError, match=r"tile\(s\) N45E007, N46E006 missing") as info:
        load_map(tmp_path)
    assert str(tmp_path) in str(info.value)


def test_mixed_resolutions_name_both_files(tmp_path):
    first = write_tile(tmp_path, 45, 6)
    second = tmp_path / "N45E007.hgt"
    np.zeros((3601, 3601), dtype=">i2").tofile(second)
    with pytest.raises(TerrainError, match="one resolution") as info:
        load_map(tmp_path)
    assert str(first) in str(info.value) and str(second) in str(info.value)


def test_same_tile_twice_refused(tmp_path):
    write_tile(tmp_path, 45, 6)
    write_tile(tmp_path, 45, 6, zipped=True)
    with pytest.raises(TerrainError, match="tile N45E006 given twice"):
        load_map(tmp_path)


def test_folder_without_tiles_empty_glob_and_mixed_glob(tmp_path):
    (tmp_path / "notes.txt").write_text("no tiles here")
    with pytest.raises(TerrainError, match="a folder with no .hgt tiles") as info:
        load_map(tmp_path)
    assert str(tmp_path) in str(info.value)
    with pytest.raises(TerrainError, match="no file matches this pattern"):
        load_map(str(tmp_path / "*.hgt"))
    write_tile(tmp_path, 45, 6)
    with pytest.raises(TerrainError, match="only if all are SRTM tiles"):
        load_map(str(tmp_path / "*"))


def test_zip_without_a_tile_refused(tmp_path):
    path = tmp_path / "N45E006.hgt.zip"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("readme.txt", "nothing")
    with pytest.raises(TerrainError, match="exactly one .hgt file, found 0") as info:
        load_map(path)
    assert str(path) in str(info.value)
