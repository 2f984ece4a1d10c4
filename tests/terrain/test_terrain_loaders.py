"""Loaders: round trips for .npz/.asc/.hgt written here, void filling, jacksboro, and corrupt files."""

import zipfile

import numpy as np
import pytest

from dualnav.terrain import BUILTIN_MAPS, GeodeticOrigin, TerrainError, TerrainMap, geodetic_to_local, load_map
from dualnav.terrain.loaders import MAX_VOID_FRACTION, fill_voids, srtm_tile_corner
from dualnav.terrain.terrain_map import metres_per_radian


def smooth_field(rows: int, cols: int) -> np.ndarray:
    """A smooth, non-symmetric test surface on a (rows, cols) grid, metres."""
    r, c = np.meshgrid(np.arange(rows, dtype=float), np.arange(cols, dtype=float), indexing="ij")
    return 500.0 + 80.0 * np.sin(r / 37.0) * np.cos(c / 53.0) + 0.2 * r - 0.1 * c


def assert_names_file(info, path):
    message = str(info.value)
    assert str(path) in message, message
    assert "\n" not in message, message


# ------------------------------------------------------------------------------------------------
# void filling
# ------------------------------------------------------------------------------------------------


def test_fill_single_void_with_neighbour_mean_is_exact_for_a_plane():
    plane = 3.0 + 2.0 * np.arange(6)[:, None] - 0.5 * np.arange(7)[None, :]
    void = np.zeros(plane.shape, dtype=bool)
    void[2, 3] = void[4, 5] = True
    holed = np.where(void, -32768.0, plane)
    np.testing.assert_allclose(fill_voids(holed, void), plane, atol=1e-12)


def test_fill_large_hole_and_corner_stays_bounded_and_smooth():
    field = smooth_field(60, 70)
    void = np.zeros(field.shape, dtype=bool)
    void[20:32, 30:45] = True  # a 12 x 15 hole, filled from its rim inward
    void[:4, :3] = True  # a corner void
    filled = fill_voids(np.where(void, np.nan, field), void)
    assert np.all(np.isfinite(filled))
    np.testing.assert_array_equal(filled[~void], field[~void])
    rim = field[19:33, 29:46]
    assert rim.min() - 1e-9 <= filled[20:32, 30:45].min() and filled[20:32, 30:45].max() <= rim.max() + 1e-9
    assert np.max(np.abs(filled[void] - field[void])) < 10.0  # field varies by ~40 m across the hole


def test_fill_refuses_mostly_void():
    void = np.zeros((10, 10), dtype=bool)
    void[:6] = True
    with pytest.raises(TerrainError, match="tile.hgt: 60.0 % of the cells are void"):
        fill_voids(np.zeros((10, 10)), void, "tile.hgt")
    assert MAX_VOID_FRACTION == 0.5


# ------------------------------------------------------------------------------------------------
# .npz
# ------------------------------------------------------------------------------------------------


def test_npz_round_trip_with_origin(tmp_path):
    north = np.linspace(-100.0, 900.0, 41)
    east = np.linspace(0.0, 600.0, 31)
    original = TerrainMap(north, east, smooth_field(41, 31), name="hills", origin=GeodeticOrigin(46.5, 7.25, 412.0))
    path = tmp_path / "hills_copy.npz"
    original.save_npz(path)
    loaded = load_map(path)
    assert loaded.name == "hills"
    assert loaded.origin == original.origin
    np.testing.assert_array_equal(loaded.north_m, north)
    np.testing.assert_array_equal(loaded.east_m, east)
    np.testing.assert_array_equal(loaded.elevation_m, original.elevation_m)
    overridden = load_map(str(path), origin=GeodeticOrigin(1.0, 2.0))
    assert overridden.origin == GeodeticOrigin(1.0, 2.0, 0.0)


def test_npz_without_origin_or_name(tmp_path):
    path = tmp_path / "plain.npz"
    np.savez(path, elevation_m=np.ones((4, 5)), north_m=np.arange(4.0), east_m=np.arange(5.0) * 2.0)
    loaded = load_map(path)
    assert loaded.origin is None and loaded.name == "plain"
    assert loaded.spacing_m == (1.0, 2.0)


def write_matplotlib_layout(path, elevation, lat_south, lon_west, step, edges=True, north_bound_first=True):
    rows, cols = elevation.shape
    span_lat = (rows if edges else rows - 1) * step
    span_lon = (cols if edges else cols - 1) * step
    lat_bounds = (lat_south + span_lat, lat_south) if north_bound_first else (lat_south, lat_south + span_lat)
    np.savez(
        path, elevation=elevation, dx=step, dy=step,
        xmin=lon_west, xmax=lon_west + span_lon, ymin=lat_bounds[0], ymax=lat_bounds[1],
    )


@pytest.mark.parametrize("edges", [True, False], ids=["cell-edge bounds", "sample bounds"])
@pytest.mark.parametrize("north_bound_first", [True, False])
def test_matplotlib_layout_geodetic_placement(tmp_path, edges, north_bound_first):
    step = 1.0 / 1200.0
    elevation = smooth_field(30, 40).astype(np.int16)
    path = tmp_path / "dem.npz"
    write_matplotlib_layout(path, elevation, 36.5, -84.25, step, edges, north_bound_first)
    loaded = load_map(path)
    first_lat = 36.5 + (step / 2 if edges else 0.0)
    first_lon = -84.25 + (step / 2 if edges else 0.0)
    assert loaded.origin == GeodeticOrigin(first_lat, first_lon, 0.0)
    m_lat, m_lon = metres_per_radian(first_lat)
    assert loaded.extent == pytest.approx((0.0, 29 * np.radians(step) * m_lat, 0.0, 39 * np.radians(step) * m_lon))
    np.testing.assert_array_equal(loaded.elevation_m, elevation[::-1])  # row 0 of the file is the north edge


# ------------------------------------------------------------------------------------------------
# .asc
# ------------------------------------------------------------------------------------------------


def write_asc(path, grid_north_first, header_lines):
    body = "\n".join(" ".join(f"{value:g}" for value in row) for row in grid_north_first)
    path.write_text("\n".join(header_lines) + "\n" + body + "\n", encoding="ascii")


def test_asc_round_trip_orientation_and_nodata(tmp_path):
    field = np.round(smooth_field(12, 9), 3)
    holed = field.copy()
    holed[5, 4] = -9999.0
    path = tmp_path / "valley.asc"
    header = ["ncols 9", "nrows 12", "xllcorner 350000.0", "yllcorner 5000000.0", "cellsize 30", "NODATA_value -9999"]
    write_asc(path, holed, header)
    loaded = load_map(path)
    assert loaded.name == "valley" and loaded.origin is None
    assert loaded.extent == (0.0, 330.0, 0.0, 240.0)
    assert loaded.spacing_m == (30.0, 30.0)
    expected = field[::-1]
    void_local = (12 - 1 - 5, 4)
    mask = np.ones(field.shape, dtype=bool)
    mask[void_local] = False
    np.testing.assert_allclose(loaded.elevation_m[mask], expected[mask], atol=1e-9)
    neighbours = expected[void_local[0] - 1 : void_local[0] + 2, 3:6]
    assert loaded.elevation_m[void_local] == pytest.approx((neighbours.sum() - expected[void_local]) / 8.0)
    # the first data row is the north edge: the top-left value is at local (north max, east 0)
    assert float(loaded.elevation(330.0, 0.0)) == pytest.approx(field[0, 0], abs=1e-9)


def test_asc_centre_registration_dx_dy_and_origin(tmp_path):
    field = smooth_field(5, 6)
    path = tmp_path / "rect.ASC"
    write_asc(path, field, ["NCOLS 6", "NROWS 5", "XLLCENTER 10", "YLLCENTER -20", "DX 10", "DY 20"])
    loaded = load_map(path, origin=GeodeticOrigin(40.0, -3.0))
    assert loaded.spacing_m == (20.0, 10.0)
    assert loaded.extent == (0.0, 80.0, 0.0, 50.0)
    assert loaded.origin == GeodeticOrigin(40.0, -3.0, 0.0)


# ------------------------------------------------------------------------------------------------
# .hgt
# ------------------------------------------------------------------------------------------------


def srtm_test_tile(lat_south: int, lon_west: int) -> np.ndarray:
    """(1201, 1201) int16 elevations with row 0 at the north edge, a smooth function of lat/lon."""
    lat = lat_south + 1.0 - np.arange(1201) / 1200.0
    lon = lon_west + np.arange(1201) / 1200.0
    value = 1000.0 + 400.0 * np.sin(3.0 * (lat[:, None] - lat_south)) * np.cos(5.0 * (lon[None, :] - lon_west))
    return np.round(value).astype(np.int16)


def test_hgt_round_trip_void_fill_and_projection(tmp_path):
    tile = srtm_test_tile(-12, -77)
    tile[600:603, 800:802] = -32768
    path = tmp_path / "S12W077.hgt"
    tile.astype(">i2").tofile(path)
    loaded = load_map(path)
    assert loaded.elevation_m.shape == (1201, 1201)
    assert loaded.origin == GeodeticOrigin(-12.0, -77.0, 0.0)
    m_lat, m_lon = metres_per_radian(-12.0)
    assert loaded.extent == pytest.approx((0.0, np.radians(1.0) * m_lat, 0.0, np.radians(1.0) * m_lon))
    assert loaded.spacing_m[0] == pytest.approx(92.16, abs=0.05)  # 3 arc-seconds of latitude
    # a sample at a known lat/lon: row r (from the north), column c
    r, c = 100, 900
    north, east = geodetic_to_local(-12.0 + 1.0 - r / 1200.0, -77.0 + c / 1200.0, loaded.origin)
    assert float(loaded.elevation(north, east)) == pytest.approx(float(tile[r, c]), abs=1e-6)
    # voids filled from neighbours: close to the smooth truth
    truth = srtm_test_tile(-12, -77)[600:603, 800:802].astype(float)
    filled = loaded.elevation_m[::-1][600:603, 800:802]
    assert np.max(np.abs(filled - truth)) < 3.0
    assert loaded.elevation_m.min() > 500.0


def test_hgt_origin_override_moves_the_local_frame(tmp_path):
    path = tmp_path / "n45e006.hgt"
    srtm_test_tile(45, 6).astype(">i2").tofile(path)
    centre = GeodeticOrigin(45.5, 6.5, 0.0)
    loaded = load_map(path, origin=centre)
    n0, n1, e0, e1 = loaded.extent
    assert n0 == pytest.approx(-n1) and e0 == pytest.approx(-e1)
    assert float(loaded.elevation(0.0, 0.0)) == pytest.approx(float(srtm_test_tile(45, 6)[600, 600]), abs=1e-6)


@pytest.mark.parametrize(
    ("name", "corner"), [("N45E006.hgt", (45, 6)), ("s12w077.hgt", (-12, -77)), ("N00W180.SRTMGL3.hgt", (0, -180))]
)
def test_srtm_tile_corner(name, corner):
    assert srtm_tile_corner(name) == corner


# ------------------------------------------------------------------------------------------------
# built-in maps
# ------------------------------------------------------------------------------------------------


def test_jacksboro_loads_with_shape_range_and_extent():
    from matplotlib import cbook

    jacksboro = load_map("jacksboro")
    assert jacksboro is BUILTIN_MAPS["jacksboro"]()
    raw = np.load(cbook.get_sample_data("jacksboro_fault_dem.npz", asfileobj=False))
    assert jacksboro.elevation_m.shape == (344, 403)
    assert (jacksboro.elevation_m.min(), jacksboro.elevation_m.max()) == (236.0, 1076.0)
    np.testing.assert_array_equal(jacksboro.elevation_m[::-1], raw["elevation"])
    assert jacksboro.spacing_m == pytest.approx((92.47, 74.71), abs=0.01)
    assert jacksboro.extent == pytest.approx((0.0, 31718.2, 0.0, 30033.6), abs=0.1)
    assert jacksboro.origin.lat_deg == pytest.approx(36.44625 + 0.5 / 1200)
    assert jacksboro.origin.lon_deg == pytest.approx(-84.41375 + 0.5 / 1200)
    centred = load_map("jacksboro", origin=GeodeticOrigin(36.6, -84.25))
    assert centred.extent[0] < 0.0 < centred.extent[1]
    assert centred.elevation_m is not jacksboro.elevation_m


def test_detour_by_name_with_origin_override():
    detour = load_map("detour")
    assert detour is BUILTIN_MAPS["detour"]()
    moved = load_map("detour", origin=GeodeticOrigin(10.0, 20.0))
    assert moved.origin == GeodeticOrigin(10.0, 20.0) and detour.origin == GeodeticOrigin(45.0, 6.0)
    np.testing.assert_array_equal(moved.elevation_m, detour.elevation_m)


# ------------------------------------------------------------------------------------------------
# corrupt and missing files
# ------------------------------------------------------------------------------------------------

AXIS4 = np.arange(4.0)
GOOD_ASC_HEADER = ["ncols 4", "nrows 4", "xllcorner 0", "yllcorner 0", "cellsize 10"]
GOOD_ASC_BODY = "\n".join(["1 2 3 4"] * 4)


def _asc(header, body=GOOD_ASC_BODY):
    return "\n".join(header) + "\n" + body + "\n"


CORRUPT_FILES = {
    "truncated hgt": ("N45E006.hgt", b"\x00\x01" * 1000, "is not an SRTM tile"),
    "odd-size hgt": ("N45E006.hgt", b"\x00" * (2 * 1201 * 1201 + 1), "truncated or not an .hgt file"),
    "hgt bad name": ("tile.hgt", b"\x00" * (2 * 1201 * 1201), "SRTM file name"),
    "asc missing cellsize": ("a.asc", _asc(GOOD_ASC_HEADER[:4]), "bad .asc header, missing cellsize"),
    "asc non-integer ncols": ("a.asc", _asc(["ncols four"] + GOOD_ASC_HEADER[1:]), "ncols must be an integer"),
    "asc unknown key": ("a.asc", _asc(GOOD_ASC_HEADER + ["projection utm"]), "unknown key 'projection'"),
    "asc no xll": ("a.asc", _asc(["ncols 4", "nrows 4", "yllcorner 0", "cellsize 10"]), "missing xllcorner|xllcenter"),
    "asc wrong count": (
        "a.asc", _asc(GOOD_ASC_HEADER, "\n".join(["1 2 3 4"] * 3)), "expected 16 values (4 rows x 4 columns), found 12"
    ),
    "asc non-numeric": ("a.asc", _asc(GOOD_ASC_HEADER, GOOD_ASC_BODY.replace("3", "x3", 1)), "non-numeric value 'x3'"),
    "asc non-finite": ("a.asc", _asc(GOOD_ASC_HEADER, GOOD_ASC_BODY.replace("3", "nan", 1)), "non-finite values"),
    "asc too small": (
        "a.asc", _asc(["ncols 3"] + GOOD_ASC_HEADER[1:], "\n".join(["1 2 3"] * 4)), "grid too small"
    ),
    "asc mostly nodata": (
        "a.asc", _asc(GOOD_ASC_HEADER + ["nodata_value -1"], "\n".join(["-1 -1 -1 4"] * 4)),
        "75.0 % of the cells are void"
    ),
    "npz not a zip": ("m.npz", b"this is not a zip archive", "not a readable .npz archive"),
    "truncated tif": ("m.tif", b"II*\x00", "not a raster GDAL can read"),
    "unknown extension": ("m.xyz", b"not a raster at all", "not a raster GDAL can read"),
}


@pytest.mark.parametrize("case", sorted(CORRUPT_FILES))
def test_corrupt_files_raise_terrain_error_naming_the_file(tmp_path, case):
    name, content, problem = CORRUPT_FILES[case]
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="ascii")
    with pytest.raises(TerrainError) as info:
        load_map(path)
    assert problem in str(info.value)
    assert_names_file(info, path)


@pytest.mark.parametrize(
    ("arrays", "problem"),
    [
        ({"elevation_m": np.ones((4, 4)), "north_m": np.arange(4.0)}, "missing key(s) east_m"),
        ({"elevation": np.ones((4, 4)), "dx": 0.1, "dy": 0.1, "xmin": 0.0}, "missing key(s) xmax, ymin, ymax"),
        ({"something": np.ones(3)}, "missing key(s) elevation_m, north_m, east_m"),
        ({"elevation_m": np.full((4, 4), np.inf), "north_m": AXIS4, "east_m": AXIS4},
         "non-finite values in elevation_m"),
        ({"elevation_m": np.ones((3, 4)), "north_m": np.arange(3.0), "east_m": np.arange(4.0)}, "grid too small"),
        ({"elevation_m": np.ones((4, 4)), "north_m": np.arange(5.0), "east_m": np.arange(4.0)}, "expected (5, 4)"),
        ({"elevation_m": np.full((4, 4), "a"), "north_m": AXIS4, "east_m": AXIS4}, "must be real numbers"),
        (
            {"elevation": np.ones((5, 5)), "dx": 0.1, "dy": 0.1, "xmin": 0.0, "xmax": 0.3, "ymin": 0.0, "ymax": 0.5},
            "bounds span 0.3 deg",
        ),
    ],
)
def test_bad_npz_contents(tmp_path, arrays, problem):
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(TerrainError) as info:
        load_map(path)
    assert problem in str(info.value)
    assert_names_file(info, path)


def test_npz_with_object_array_is_refused(tmp_path):
    path = tmp_path / "pickled.npz"
    np.savez(path, elevation_m=np.array([object()] * 16, dtype=object).reshape(4, 4), north_m=AXIS4, east_m=AXIS4)
    assert zipfile.is_zipfile(path)
    with pytest.raises(TerrainError) as info:
        load_map(path)
    assert_names_file(info, path)


@pytest.mark.parametrize("name", ["missing.npz", "missing.asc", "N45E006.hgt"])
def test_missing_file(tmp_path, name):
    path = tmp_path / name
    with pytest.raises(TerrainError, match="no such map file") as info:
        load_map(path)
    assert_names_file(info, path)


@pytest.mark.parametrize("name", ["map.npz", "map.asc", "N45E006.hgt", "dem.tif"])
def test_a_map_file_that_is_a_directory_says_so(tmp_path, name):
    path = tmp_path / name
    path.mkdir()
    with pytest.raises(TerrainError, match="is a directory, not a map file") as info:
        load_map(path)
    assert_names_file(info, path)
    if name.endswith((".npz", ".asc")):
        from dualnav.terrain.loaders import load_esri_ascii, load_npz

        with pytest.raises(TerrainError, match="is a directory, not a map file"):
            (load_npz if name.endswith(".npz") else load_esri_ascii)(path)


def test_unknown_builtin_name_lists_the_builtins():
    with pytest.raises(TerrainError, match="detuor: no such map file, and not a built-in map .*detour, jacksboro"):
        load_map("detuor")
