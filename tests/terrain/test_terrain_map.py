"""TerrainMap: spline accuracy, agreement with scipy and CasADi, off-map behaviour, validation."""

import pickle

import casadi
import numpy as np
import pytest
from scipy.interpolate import RectBivariateSpline

from dualnav.terrain import GeodeticOrigin, TerrainError, TerrainMap, geodetic_to_local, local_to_geodetic
from dualnav.terrain.terrain_map import (cubic_bspline_weight_derivatives, cubic_bspline_weights, metres_per_radian,
                                         not_a_knot_coefficients)

SIDE_M = 1000.0


def analytic_surface(north, east):
    """Smooth test surface and its exact gradient (metres, slopes up to about 0.4)."""
    h = 300.0 + 50.0 * np.sin(north / 150.0 + 0.3) * np.cos(east / 200.0) + 1e-4 * north * east
    dh_dn = 50.0 / 150.0 * np.cos(north / 150.0 + 0.3) * np.cos(east / 200.0) + 1e-4 * east
    dh_de = -50.0 / 200.0 * np.sin(north / 150.0 + 0.3) * np.sin(east / 200.0) + 1e-4 * north
    return h, dh_dn, dh_de


def analytic_map(spacing_m: float) -> TerrainMap:
    axis = np.arange(0.0, SIDE_M + spacing_m / 2, spacing_m)
    return TerrainMap(axis, axis - 200.0, analytic_surface(axis[:, None], axis[None, :] - 200.0)[0], name="analytic")


@pytest.fixture(scope="module")
def rough_map() -> TerrainMap:
    rng = np.random.default_rng(7)
    north = np.linspace(-300.0, 1700.0, 81)
    east = np.linspace(100.0, 1300.0, 61)
    relief = 250.0 + 30.0 * np.sin(north[:, None] / 90.0) * np.cos(east[None, :] / 130.0)
    relief += rng.normal(0.0, 3.0, relief.shape)
    return TerrainMap(north, east, relief, name="rough", origin=GeodeticOrigin(45.0, 6.0))


def random_interior_points(terrain: TerrainMap, count: int, seed: int = 0):
    n0, n1, e0, e1 = terrain.extent
    rng = np.random.default_rng(seed)
    return rng.uniform(n0, n1, count), rng.uniform(e0, e1, count)


def test_weights_partition_of_unity_and_derivatives():
    u = np.linspace(0.0, 1.0, 11)
    weights = cubic_bspline_weights(u)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(weights[0], [1 / 6, 4 / 6, 1 / 6, 0.0], atol=1e-15)
    np.testing.assert_allclose(weights[-1], [0.0, 1 / 6, 4 / 6, 1 / 6], atol=1e-15)
    step = 1e-6
    finite_difference = (cubic_bspline_weights(u + step) - cubic_bspline_weights(u - step)) / (2 * step)
    np.testing.assert_allclose(cubic_bspline_weight_derivatives(u), finite_difference, atol=1e-8)


def test_not_a_knot_reproduces_cubics_exactly():
    """A cubic polynomial is its own not-a-knot interpolant (the spline space contains it)."""
    x = np.linspace(0.0, 9.0, 10)
    values = 2.0 - x + 0.5 * x**2 - 0.03 * x**3
    grid = np.tile(values[:, None], (1, 5))
    terrain = TerrainMap(x, np.arange(5.0), grid)
    query = np.linspace(0.0, 9.0, 37)
    h, dh_dn, dh_de = terrain.elevation_and_gradient(query, 2.3)
    np.testing.assert_allclose(h, 2.0 - query + 0.5 * query**2 - 0.03 * query**3, atol=1e-11)
    np.testing.assert_allclose(dh_dn, -1.0 + query - 0.09 * query**2, atol=1e-11)
    np.testing.assert_allclose(dh_de, 0.0, atol=1e-11)
    assert not_a_knot_coefficients(grid, axis=0).shape == (12, 5)


def test_interpolates_the_grid_values(rough_map):
    h = rough_map.elevation(rough_map.north_m[:, None], rough_map.east_m[None, :])
    np.testing.assert_allclose(h, rough_map.elevation_m, atol=1e-9)


def test_same_surface_as_scipy_not_a_knot_spline(rough_map):
    spline = RectBivariateSpline(rough_map.north_m, rough_map.east_m, rough_map.elevation_m, kx=3, ky=3, s=0)
    north, east = random_interior_points(rough_map, 2000)
    h, dh_dn, dh_de = rough_map.elevation_and_gradient(north, east)
    np.testing.assert_allclose(h, spline.ev(north, east), rtol=0, atol=1e-9)
    np.testing.assert_allclose(dh_dn, spline.ev(north, east, dx=1), rtol=0, atol=1e-10)
    np.testing.assert_allclose(dh_de, spline.ev(north, east, dy=1), rtol=0, atol=1e-10)


def test_accuracy_against_analytic_surface_converges_at_cubic_rates():
    """Max error over interior points falls like h^4 (value) and h^3 (gradient) as the grid refines."""
    value_errors, gradient_errors = [], []
    spacings = [50.0, 25.0, 12.5]
    for spacing in spacings:
        terrain = analytic_map(spacing)
        north, east = random_interior_points(terrain, 4000, seed=3)
        h, dh_dn, dh_de = terrain.elevation_and_gradient(north, east)
        h_true, dn_true, de_true = analytic_surface(north, east)
        value_errors.append(np.max(np.abs(h - h_true)))
        gradient_errors.append(max(np.max(np.abs(dh_dn - dn_true)), np.max(np.abs(dh_de - de_true))))
    value_orders = np.log2(np.array(value_errors[:-1]) / value_errors[1:])
    gradient_orders = np.log2(np.array(gradient_errors[:-1]) / gradient_errors[1:])
    assert np.all(value_orders > 3.5), (value_errors, value_orders)
    assert np.all(gradient_orders > 2.5), (gradient_errors, gradient_orders)
    assert value_errors[0] < 0.05  # 50 m grid on 150 m wavelengths/(2 pi): still centimetre level
    assert gradient_errors[-1] < 1e-4


def test_outside_is_nan_and_contains(rough_map):
    n0, n1, e0, e1 = rough_map.extent
    north = np.array([n0, n1, n0 - 1e-6, n1 + 1.0, 0.5 * (n0 + n1), np.nan, 0.5 * (n0 + n1)])
    east = np.array([e0, e1, e0, e1, e1 + 0.01, e0, np.inf])
    expected_inside = np.array([True, True, False, False, False, False, False])
    np.testing.assert_array_equal(rough_map.contains(north, east), expected_inside)
    h, dh_dn, dh_de = rough_map.elevation_and_gradient(north, east)
    for values in (h, dh_dn, dh_de):
        assert np.all(np.isfinite(values[expected_inside]))
        assert np.all(np.isnan(values[~expected_inside]))
    np.testing.assert_allclose(h[:2], [rough_map.elevation_m[0, 0], rough_map.elevation_m[-1, -1]], atol=1e-9)


def test_shapes_broadcast_and_scalars(rough_map):
    north, east = random_interior_points(rough_map, 12)
    h = rough_map.elevation(north.reshape(3, 4), east.reshape(3, 4))
    assert h.shape == (3, 4)
    grid = rough_map.elevation(north[:, None], east[None, :5])
    assert grid.shape == (12, 5)
    np.testing.assert_allclose(grid[:, 0], rough_map.elevation(north, east[0]))
    scalar = rough_map.elevation(float(north[0]), float(east[0]))
    assert np.ndim(scalar) == 0 and float(scalar) == pytest.approx(h.ravel()[0])
    h0, dn0, de0 = rough_map.elevation_and_gradient(north[0], east[0])
    assert np.ndim(h0) == np.ndim(dn0) == np.ndim(de0) == 0
    assert rough_map.elevation(np.empty(0), np.empty(0)).shape == (0,)


def test_large_query_matches_in_chunks(rough_map):
    """Chunked evaluation of many points equals point-by-point blocks (no chunk-boundary mixing)."""
    north, east = random_interior_points(rough_map, 20001, seed=5)
    h, dh_dn, dh_de = rough_map.elevation_and_gradient(north, east)
    h_small, dn_small, de_small = rough_map.elevation_and_gradient(north[-7:], east[-7:])
    np.testing.assert_array_equal(h[-7:], h_small)
    np.testing.assert_array_equal(dh_dn[-7:], dn_small)
    np.testing.assert_array_equal(rough_map.elevation(north, east), h)


def test_properties(rough_map):
    assert rough_map.spacing_m == pytest.approx((25.0, 20.0))
    assert rough_map.extent == pytest.approx((-300.0, 1700.0, 100.0, 1300.0))
    assert rough_map.bspline_coefficients.shape == (83, 63)
    with pytest.raises(ValueError):
        rough_map.elevation_m[0, 0] = 1.0  # read-only: the cached CasADi function cannot go stale


@pytest.mark.parametrize(
    ("north", "east", "elevation", "problem"),
    [
        (np.arange(3.0), np.arange(5.0), np.zeros((3, 5)), "grid too small"),
        (np.arange(4.0), np.arange(5.0), np.zeros((5, 4)), "expected (4, 5)"),
        (np.arange(4.0)[::-1], np.arange(5.0), np.zeros((4, 5)), "not strictly ascending"),
        (np.array([0.0, 1.0, 2.0, 4.0]), np.arange(5.0), np.zeros((4, 5)), "not evenly spaced"),
        (np.arange(4.0), np.arange(5.0), np.full((4, 5), np.nan), "non-finite values in elevation_m"),
        (np.array([0.0, 1.0, np.inf, 3.0]), np.arange(5.0), np.zeros((4, 5)), "non-finite values in north_m"),
    ],
)
def test_validation(north, east, elevation, problem):
    with pytest.raises(TerrainError, match="^bad: ") as info:
        TerrainMap(north, east, elevation, name="bad")
    assert problem in str(info.value)
    assert "\n" not in str(info.value)


def test_pickle_round_trip_drops_casadi_cache(rough_map):
    rough_map.casadi_function()
    copy = pickle.loads(pickle.dumps(rough_map))
    north, east = random_interior_points(rough_map, 50)
    np.testing.assert_array_equal(copy.elevation(north, east), rough_map.elevation(north, east))
    expected = float(rough_map.elevation(north[0], east[0]))
    assert float(copy.casadi_function()(north[0], east[0])) == pytest.approx(expected)
    assert not copy.elevation_m.flags.writeable


# ------------------------------------------------------------------------------------------------
# CasADi
# ------------------------------------------------------------------------------------------------


def test_casadi_function_signature_and_cache(rough_map):
    function = rough_map.casadi_function()
    assert function is rough_map.casadi_function()
    assert function.name() == "terrain_elevation"
    assert function.n_in() == 2 and function.n_out() == 1
    assert function.name_in() == ["north", "east"]
    assert function.size_in(0) == (1, 1) and function.size_in(1) == (1, 1) and function.size_out(0) == (1, 1)


def _casadi_value_and_gradient(function: casadi.Function, symbol_type, north, east):
    point = symbol_type.sym("p", 2)
    h = function(point[0], point[1])
    evaluate = casadi.Function("value_and_gradient", [point], [h, casadi.gradient(h, point)])
    batch = evaluate.map(north.size)
    values, gradients = batch(np.vstack((north, east)))
    return np.asarray(values).ravel(), np.asarray(gradients)


@pytest.mark.parametrize("symbol_type", [casadi.MX, casadi.SX], ids=["MX", "SX"])
def test_casadi_agrees_with_numpy_inside(rough_map, symbol_type):
    north, east = random_interior_points(rough_map, 300, seed=11)
    values, gradients = _casadi_value_and_gradient(rough_map.casadi_function(), symbol_type, north, east)
    h, dh_dn, dh_de = rough_map.elevation_and_gradient(north, east)
    np.testing.assert_allclose(values, h, rtol=1e-6)
    gradient_scale = np.max(np.abs(np.concatenate((dh_dn, dh_de))))
    np.testing.assert_allclose(gradients[0], dh_dn, rtol=1e-6, atol=1e-6 * gradient_scale)
    np.testing.assert_allclose(gradients[1], dh_de, rtol=1e-6, atol=1e-6 * gradient_scale)


def test_casadi_hessian_matches_finite_differences_of_numpy_gradient(rough_map):
    point = casadi.SX.sym("p", 2)
    h = rough_map.casadi_function()(point[0], point[1])
    hessian = casadi.Function("hessian", [point], [casadi.hessian(h, point)[0]])
    north, east, step = 512.3, 733.1, 1e-3
    numeric = np.array(hessian([north, east]))
    _, dn_plus, de_plus = rough_map.elevation_and_gradient(north + step, east)
    _, dn_minus, de_minus = rough_map.elevation_and_gradient(north - step, east)
    column = [(dn_plus - dn_minus) / (2 * step), (de_plus - de_minus) / (2 * step)]
    np.testing.assert_allclose(numeric[:, 0], column, rtol=1e-4, atol=1e-8)


def test_casadi_clamps_outside(rough_map):
    n0, n1, e0, e1 = rough_map.extent
    function = rough_map.casadi_function()
    cases = [((n0 - 500.0, 700.0), (n0, 700.0)), ((n1 + 1.0, e1 + 1e4), (n1, e1)), ((800.0, e0 - 3.0), (800.0, e0))]
    for (north, east), (north_in, east_in) in cases:
        assert float(function(north, east)) == pytest.approx(float(rough_map.elevation(north_in, east_in)), rel=1e-12)
    north_out, east_in = n0 - 100.0, 700.0
    values, gradients = _casadi_value_and_gradient(function, casadi.MX, np.array([north_out]), np.array([east_in]))
    _, _, dh_de = rough_map.elevation_and_gradient(n0, east_in)
    assert gradients[0, 0] == 0.0  # constant extension across the southern border
    assert gradients[1, 0] == pytest.approx(float(dh_de), rel=1e-6)


@pytest.mark.parametrize("expand", [False, True])
def test_casadi_function_in_ipopt(rough_map, expand):
    """Ipopt (MX graph, optionally expanded to SX with a call node) finds a stationary point of the terrain."""
    x = casadi.MX.sym("x", 2)
    centre = np.array([700.0, 700.0])
    regularisation = 1e-4
    objective = rough_map.casadi_function()(x[0], x[1]) + regularisation * casadi.sumsqr(x - centre)
    solver = casadi.nlpsol(
        "terrain_min",
        "ipopt",
        {"x": x, "f": objective},
        {"expand": expand, "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes"},
    )
    n0, n1, e0, e1 = rough_map.extent
    result = solver(x0=centre, lbx=[n0 + 50, e0 + 50], ubx=[n1 - 50, e1 - 50])
    assert solver.stats()["success"]
    north, east = np.asarray(result["x"]).ravel()
    _, dh_dn, dh_de = rough_map.elevation_and_gradient(north, east)
    assert n0 + 51 < north < n1 - 51 and e0 + 51 < east < e1 - 51  # an interior local minimum
    # stationarity: grad h = -2 r (x - centre), checked with the numpy gradient
    np.testing.assert_allclose([dh_dn, dh_de], -2 * regularisation * (np.array([north, east]) - centre), atol=1e-6)
    assert np.hypot(dh_dn, dh_de) > 1e-3  # the regularisation matters, so the check has teeth


# ------------------------------------------------------------------------------------------------
# Projection
# ------------------------------------------------------------------------------------------------


def test_projection_round_trip_and_scale():
    origin = GeodeticOrigin(45.0, 6.0, 0.0)
    lat = np.array([45.0, 45.1, 44.95])
    lon = np.array([6.0, 6.2, 5.9])
    north, east = geodetic_to_local(lat, lon, origin)
    back_lat, back_lon = local_to_geodetic(north, east, origin)
    np.testing.assert_allclose(back_lat, lat, atol=1e-12)
    np.testing.assert_allclose(back_lon, lon, atol=1e-12)
    assert north[0] == 0.0 and east[0] == 0.0
    # WGS84 at 45 deg: 1 deg of latitude is 111 132 m, 1 deg of longitude 78 847 m.
    m_lat, m_lon = metres_per_radian(45.0)
    assert np.radians(1.0) * m_lat == pytest.approx(111132.0, abs=2.0)
    assert np.radians(1.0) * m_lon == pytest.approx(78847.0, abs=2.0)


@pytest.mark.parametrize("values", [(91.0, 0.0), (0.0, 400.0), (np.nan, 0.0)])
def test_origin_validation(values):
    with pytest.raises(TerrainError, match="GeodeticOrigin"):
        GeodeticOrigin(*values)


# ------------------------------------------------------------------------------------------------
# Sea level
# ------------------------------------------------------------------------------------------------

COAST_SPACING_M = 30.0
CLIFF_M = 500.0


def steep_coast(sea_level_m: float | None) -> tuple[TerrainMap, np.ndarray]:
    """A 500 m cliff over one 30 m cell along a wavy coast line, sea floor 40 m below the sea level 0."""
    axis = np.arange(40) * COAST_SPACING_M
    coast_col = 20 + np.round(3 * np.sin(np.arange(40) / 5.0)).astype(int)
    land = np.arange(40)[None, :] >= coast_col[:, None]
    grid = np.where(land, CLIFF_M + 0.05 * axis[:, None], -40.0)
    return TerrainMap(axis, axis, grid, name="coast", sea_level_m=sea_level_m), grid


def dense_points(terrain: TerrainMap, per_cell: int = 8):
    n = np.linspace(*terrain.extent[:2], (terrain.north_m.size - 1) * per_cell + 1)
    e = np.linspace(*terrain.extent[2:], (terrain.east_m.size - 1) * per_cell + 1)
    north, east = np.meshgrid(n, e, indexing="ij")
    return north.ravel(), east.ravel()


def test_plain_spline_rings_below_the_sea_at_a_steep_coast():
    """The problem the sea level solves: the interpolant of max(h, 0) dips tens of metres below 0."""
    plain, grid = steep_coast(None)
    floored_grid = TerrainMap(plain.north_m, plain.east_m, np.maximum(grid, 0.0))
    assert float(np.min(floored_grid.elevation(*dense_points(floored_grid)))) < -30.0


def test_sea_level_no_value_below_the_water_numpy_and_casadi():
    coast, grid = steep_coast(0.0)
    spline = TerrainMap(coast.north_m, coast.east_m, np.maximum(grid, 0.0))  # the same surface without the floor
    north, east = dense_points(coast)
    h, dh_dn, dh_de = coast.elevation_and_gradient(north, east)
    raw = spline.elevation(north, east)
    assert h.min() >= 0.0
    np.testing.assert_array_equal(coast.elevation(north, east), h)
    water = raw < 0.0
    assert water.mean() > 0.1 and np.all(h[water] == 0.0)
    assert np.all(dh_dn[water] == 0.0) and np.all(dh_de[water] == 0.0)
    np.testing.assert_array_equal(h[~water], raw[~water])
    subset = slice(None, None, 7)
    values, gradients = _casadi_value_and_gradient(coast.casadi_function(), casadi.MX, north[subset], east[subset])
    assert values.min() >= -1e-9
    np.testing.assert_allclose(values, h[subset], atol=1e-9)
    n0, n1, e0, e1 = coast.extent  # off the waterline, where the floor has a kink, and off the border
    clear = (np.abs(raw[subset]) > 1e-6) & (north[subset] > n0) & (north[subset] < n1)
    clear &= (east[subset] > e0) & (east[subset] < e1)
    np.testing.assert_allclose(gradients[0][clear], dh_dn[subset][clear], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(gradients[1][clear], dh_de[subset][clear], rtol=1e-6, atol=1e-6)


def test_sea_level_exact_at_every_grid_point():
    coast, grid = steep_coast(0.0)
    nodes = coast.elevation(coast.north_m[:, None], coast.east_m[None, :])
    np.testing.assert_allclose(nodes, np.maximum(grid, 0.0), atol=1e-9)
    np.testing.assert_array_equal(coast.elevation_m, np.maximum(grid, 0.0))


def test_sea_level_survives_npz_pickle_and_origin_change(tmp_path):
    from dualnav.terrain import load_map

    coast, _ = steep_coast(-2.5)
    path = tmp_path / "coast.npz"
    coast.save_npz(path)
    for copy in (load_map(path), pickle.loads(pickle.dumps(coast)), coast.with_origin(GeodeticOrigin(1.0, 2.0))):
        assert copy.sea_level_m == -2.5
        assert float(np.min(copy.elevation(*dense_points(copy, 3)))) >= -2.5
    assert "sea level -2.5 m" in repr(coast)
    with pytest.raises(TerrainError, match="sea_level_m must be finite"):
        TerrainMap(coast.north_m, coast.east_m, coast.elevation_m, sea_level_m=float("nan"))


@pytest.mark.parametrize("sea_level_m", [None, 0.0])
def test_elevation_at_one_point_is_the_one_point_array_value_bit_for_bit(sea_level_m):
    terrain, _ = steep_coast(sea_level_m)
    n0, n1, e0, e1 = terrain.extent
    rng = np.random.default_rng(7)
    points = np.column_stack([rng.uniform(n0 - 300, n1 + 300, 3000), rng.uniform(e0 - 300, e1 + 300, 3000)])
    # the corners, the edges, the last cell's far side, a NaN
    points[:6] = [[n0, e0], [n1, e1], [n0, e1], [n1, e0], [0.5 * (n0 + n1), e1], [np.nan, e0]]
    batch = terrain.elevation(points[:, 0], points[:, 1])
    # a batch's weights come from one matrix product over all its points, whose rounding may differ from a
    # one-point product in the last bit: the value is a convex combination of 16 coefficients, so the two
    # differ by at most a few ulp of max|C| (8 eps max|C| bounds it)
    bound = 8 * np.finfo(float).eps * np.abs(terrain.bspline_coefficients).max()
    for (north, east), in_batch in zip(points, batch):
        got = terrain.elevation_at(float(north), float(east))
        alone = terrain.elevation(np.array([north]), np.array([east]))[0]
        assert isinstance(got, float)
        assert got == alone or (np.isnan(got) and np.isnan(alone)), (north, east, got, alone)
        assert abs(got - in_batch) <= bound or (np.isnan(got) and np.isnan(in_batch))
    assert np.isnan(batch).sum() > 100 and (sea_level_m is None or (batch == sea_level_m).sum() > 100)
