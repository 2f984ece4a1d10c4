"""The windowed, parametric information field: equal to the field it crops inside the window, clamped at its
edge, unchanged by re-centring where two windows overlap, and the same in CasADi (values and gradients) as
in numpy."""

import casadi
import numpy as np
import pytest

from dualnav.companion.field_window import InformationWindow, WindowLevel, window_cells
from dualnav.companion.field_window_function import WindowMoments
from dualnav.companion.information_field import field_levels, smoothed_moments
from dualnav.terrain import load_map

LEVELS = field_levels(100.0)
N_CELLS = 40


@pytest.fixture(scope="module")
def terrain():
    return load_map("detour")


def window(terrain, level, centre):
    return WindowLevel.compute(terrain, LEVELS, level, centre, N_CELLS)


#: What the not-a-knot ends, ``SPLINE_MARGIN = 10`` nodes beyond the window, may change inside it: the spline's
#: influence decays by ``2 - √3`` per node, ``(2 - √3)^10 = 1.9e-6``, from at most a few times the field's
#: largest value; 2e-5 of it (a fixed number: a smaller margin must fail this).
END_EFFECT = 2e-5


def end_effect_bound(samples):
    return END_EFFECT * np.abs(samples).max(axis=(1, 2), keepdims=True)


def test_at_its_nodes_the_window_is_the_smoothed_field(terrain):
    level = window(terrain, 2, (3000.0, 5000.0))  # b = 200 m, nodes 100 m apart: plateau edge and relief
    spacing = LEVELS.sample_spacing_m[2]
    low = [c - N_CELLS // 2 for c in level.centre]
    # the nodes are every other point of the sample lattice (samples b/4, nodes b/2)
    reference = smoothed_moments(terrain, 200.0, spacing, (2 * low[0], 2 * low[1]),
                                 (2 * N_CELLS + 1, 2 * N_CELLS + 1))
    north = (low[0] + np.arange(N_CELLS + 1)) * level.spacing_m
    east = (low[1] + np.arange(N_CELLS + 1)) * level.spacing_m
    values = level.values(north[:, None], east[None, :])
    assert np.all(np.abs(values - reference[:, ::2, ::2]) <= end_effect_bound(reference))
    # between the nodes: the bicubic interpolant of a field smoothed by b, nodes b/2 apart. Its error is at most
    # (5/384) h⁴ |∂⁴f| per axis, |∂⁴f| <= E|He₄(X)| |m|max / b⁴ (the Gaussian's 4th derivative, X ~ N(0, 1)):
    x = np.linspace(-8, 8, 20001)
    he4 = np.trapezoid(np.abs(x**4 - 6 * x**2 + 3) * np.exp(-x**2 / 2) / np.sqrt(2 * np.pi), x)
    raw = np.abs(reference).max(axis=(1, 2))
    tolerance = 2 * (5 / 384) * (1 / 2) ** 4 * he4 * raw
    between = level.values(north[:-1, None] + level.spacing_m / 2, east[None, :-1] + level.spacing_m / 2)
    error = np.abs(between - reference[:, 1::2, 1::2]).max(axis=(1, 2))
    assert np.all(error <= tolerance), (error, tolerance)
    assert np.all(error <= 0.01 * raw)  # what that bound means: under 1 % of the moment's scale


def test_points_outside_the_window_are_clamped_to_its_edge(terrain):
    level = window(terrain, 0, (2000.0, 6000.0))
    n0, e0 = level.origin_m
    width = N_CELLS * level.spacing_m
    inside = level.values(np.array([n0, n0 + width, n0 + 0.3 * width]), np.array([e0 + 0.5 * width, e0, e0 + width]))
    outside = level.values(np.array([n0 - 500.0, n0 + width + 1e4, n0 + 0.3 * width]),
                           np.array([e0 + 0.5 * width, e0 - 1.0, e0 + width + 250.0]))
    assert np.array_equal(inside, outside)


def test_recentring_changes_nothing_where_the_windows_overlap(terrain):
    a = window(terrain, 1, (3000.0, 4500.0))
    b = window(terrain, 1, (3000.0 + 7 * a.spacing_m, 4500.0 - 5 * a.spacing_m))
    assert b.centre == (a.centre[0] + 7, a.centre[1] - 5)
    rng = np.random.default_rng(0)
    lo = np.maximum(a.origin_m, b.origin_m)
    hi = np.minimum(np.add(a.origin_m, N_CELLS * a.spacing_m), np.add(b.origin_m, N_CELLS * b.spacing_m))
    north, east = rng.uniform(lo[0], hi[0], 500), rng.uniform(lo[1], hi[1], 500)
    va, vb = a.values(north, east), b.values(north, east)
    scale = np.abs(va).max(axis=1, keepdims=True)
    assert np.all(np.abs(va - vb) <= END_EFFECT * scale)
    assert not np.array_equal(a.coefficients, b.coefficients)


def casadi_field(field, n_points, mode):
    """The window's CasADi function at ``n_points`` points: its values and its Jacobian by CasADi from the
    function's forward (``mode="forward"``) or reverse derivatives."""
    north, east = casadi.MX.sym("north", 1, n_points), casadi.MX.sym("east", 1, n_points)
    function = WindowMoments("field", field, n_points)
    moments = function(north, east)
    points = casadi.vertcat(casadi.vec(north), casadi.vec(east))
    jacobian = casadi.jacobian(casadi.vec(moments), points, {"compact": False} if mode == "forward" else {})
    if mode == "reverse":  # the rows one by one from the adjoint of each output, as a gradient is computed
        seeds = casadi.MX.sym("seeds", 5 * n_points)
        jacobian = casadi.jtimes(casadi.vec(moments), points, seeds, True)
        wrapped = casadi.Function("field", [north, east, seeds], [moments, jacobian])
        identity = np.eye(5 * n_points)
        return lambda n, e, keep=function: [np.array(wrapped(n[None, :], e[None, :], 0)[0]),
                             np.column_stack([np.array(wrapped(n[None, :], e[None, :], identity[:, r])[1])
                                              for r in range(5 * n_points)]).T]
    wrapped = casadi.Function("field", [north, east], [moments, jacobian])
    return lambda n, e, keep=function: [np.array(out) for out in wrapped(n[None, :], e[None, :])]  # keep: alive


@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_casadi_values_and_gradients_equal_numpy(terrain, mode):
    field = InformationWindow(terrain, LEVELS, N_CELLS, 1000.0)
    field.update((3000.0, 4700.0), 250.0, 250.0)  # between levels 2 and 3
    assert 0.0 < field.weights[1] < 1.0
    rng = np.random.default_rng(1)
    north, east = rng.uniform(0.0, 6000.0, 30), rng.uniform(2500.0, 7000.0, 30)  # inside and beyond the windows
    values, jacobian = casadi_field(field, 30, mode)(north, east)
    assert np.allclose(values, field.values(north, east), rtol=0, atol=1e-12 * np.abs(values).max())
    # d/dn and d/de of slot s: its moment splines' gradients (zero beyond the window, where the point is clamped)
    for axis, coordinate in ((1, north), (2, east)):
        expected = np.zeros((5, 30))
        for slot, level in enumerate(field.slots):
            low = level.origin_m[axis - 1]
            width = N_CELLS * level.spacing_m
            inside = (coordinate > low) & (coordinate < low + width)
            n0, e0 = level.origin_m
            cn, ce = np.clip(north, n0, n0 + width), np.clip(east, e0, e0 + width)
            for m, spline in enumerate(level.moment_maps):
                expected[m] += field.weights[slot] * np.where(inside, spline.elevation_and_gradient(cn, ce)[axis], 0.0)
        column = (axis - 1) * 30
        derivative = np.array([[jacobian[m + 5 * p, column + p] for p in range(30)] for m in range(5)])
        assert np.allclose(derivative, expected, rtol=1e-9, atol=1e-12 * np.abs(expected).max())
        off_diagonal = jacobian[:, column:column + 30].copy()  # moment m of point k moves with point k only
        off_diagonal[np.arange(150), np.repeat(np.arange(30), 5)] = 0.0
        assert np.all(off_diagonal == 0.0)


def test_the_window_function_reads_the_window_as_it_is_now(terrain):
    """The coefficients are the function's state: after the window moves, the same function gives the new field."""
    field = InformationWindow(terrain, LEVELS, N_CELLS, 1000.0)
    field.update((3000.0, 4700.0), 250.0, 250.0)
    function = WindowMoments("field", field, 4)
    north, east = np.array([3000.0, 3100.0, 3200.0, 9000.0]), np.array([4700.0, 4800.0, 4600.0, 4700.0])
    before = np.array(function(north[None, :], east[None, :]))
    assert field.update((3000.0, 4700.0), 250.0, 120.0)  # another pair of levels
    after = np.array(function(north[None, :], east[None, :]))
    assert not np.allclose(before, after)
    assert np.allclose(after, field.values(north, east), rtol=0, atol=1e-12 * np.abs(after).max())


def test_the_window_follows_the_cloud_and_keeps_the_other_level(terrain):
    field = InformationWindow(terrain, LEVELS, N_CELLS, 500.0)
    assert field.update((3000.0, 4000.0), 100.0, 100.0) == [0]  # at the floor: level 0 alone
    assert field.update((3010.0, 4010.0), 100.0, 105.0) == [1]  # level 1 weighs in; level 0 is still good
    assert field.update((3020.0, 4000.0), 100.0, 110.0) == []  # small drift, same levels: nothing recomputed
    half = field.slots[0].half_width_m
    assert field.update((3000.0 + half, 4000.0), 100.0, 105.0) == [0, 1]  # drifted past the margin
    assert field.update((3000.0 + half, 4000.0), 100.0, 150.0) == [0]  # one level up: level 1 stays in slot 1
    assert [s.level for s in field.slots] == [2, 1] and field.recomputations == 5


def test_the_window_covers_the_plan_the_cloud_and_a_margin():
    assert window_cells(1000.0, 1000.0, 100.0, 1.0) == 2 * int(np.ceil(2300.0 / 50.0))
    assert window_cells(1000.0, 1000.0, 100.0, 0.0) == 2 * int(np.ceil(2600.0 / 50.0))  # no blur: σ_0 = 2 b_0
    with pytest.raises(ValueError, match="n_cells"):
        InformationWindow(load_map("detour"), LEVELS, 41, 1000.0)
