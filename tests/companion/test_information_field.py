"""The smoothed information field: exact moments at zero smoothing, the scenario-average identity,
and a slope towards the relief over a wide flat area when smoothed."""

import casadi
import numpy as np
import pytest

from companion.fisher import expected_measurement_information
from companion.information_field import (
    InformationField,
    casadi_moment_measurement_information,
    moment_measurement_information,
    terrain_moments,
)
from terrain import load_map

R = np.diag([4.0, 0.01, 0.01, 0.01])


@pytest.fixture(scope="module")
def detour_field():
    return InformationField(load_map("detour"))


def test_moment_form_equals_the_scenario_average_of_outer_products():
    rng = np.random.default_rng(0)
    grad_n, grad_e = rng.normal(0, 0.2, 7), rng.normal(0, 0.2, 7)
    r = np.array([[4.0, 0.01, 0, 0], [0.01, 0.02, 0, 0], [0, 0, 0.01, 0], [0, 0, 0, 0.03]])  # coupled rows too
    moments = terrain_moments(grad_n, grad_e).mean(axis=0)
    expected = expected_measurement_information(grad_n, grad_e, r)
    assert np.allclose(moment_measurement_information(moments, r), expected, atol=1e-12)
    symbolic = casadi_moment_measurement_information(casadi.DM(moments), r)
    assert np.allclose(np.array(symbolic), expected, atol=1e-12)


def test_unsmoothed_field_matches_the_spline_gradient(detour_field):
    terrain = detour_field.terrain
    rng = np.random.default_rng(1)
    north, east = rng.uniform(200, 7700, 40), rng.uniform(200, 7700, 40)
    _, grad_n, grad_e = terrain.elevation_and_gradient(north, east)
    exact = terrain_moments(grad_n, grad_e)
    function = detour_field.casadi_function()
    field = np.array([np.array(function(n, e, 0.0)).ravel() for n, e in zip(north, east)])
    # The field interpolates the moments from the grid nodes: a small interpolation error only.
    scale = np.abs(exact).max(axis=0)
    assert np.all(np.abs(field - exact).max(axis=0) <= 0.02 * scale)


def test_field_reproduces_its_tables_at_nodes_and_is_linear_between_levels(detour_field):
    function = detour_field.casadi_function()
    terrain = detour_field.terrain
    i, j = 120, 60
    n, e = terrain.north_m[i], terrain.east_m[j]
    levels = detour_field.levels_m
    for k in (0, 3, len(levels) - 1):
        assert np.allclose(np.array(function(n, e, levels[k])).ravel(), detour_field.tables[:, i, j, k], atol=1e-12)
    middle = 0.5 * (levels[3] + levels[4])
    halfway = 0.5 * (detour_field.tables[:, i, j, 3] + detour_field.tables[:, i, j, 4])
    assert np.allclose(np.array(function(n, e, middle)).ravel(), halfway, atol=1e-12)


def test_smoothing_makes_the_flat_plateau_slope_towards_the_relief(detour_field):
    """On the plateau's centre line the exact squared slope is zero; smoothed by 300-900 m it is
    positive and grows towards the rough side (east of 5000 m), so an optimiser has a gradient."""
    function = detour_field.casadi_function()
    exact = np.array(function(3000.0, 4000.0, 0.0)).ravel()
    assert abs(exact[2]) + abs(exact[4]) < 1e-12
    for blur in (300.0, 650.0, 900.0):
        across = [np.array(function(3000.0, east, blur)).ravel() for east in (4000.0, 4250.0, 4500.0, 4750.0)]
        squared_slope = np.array([m[2] + m[4] for m in across])
        assert squared_slope[0] > 0.0
        assert np.all(np.diff(squared_slope) > 0.0)


def test_bad_levels_are_rejected():
    terrain = load_map("detour")
    with pytest.raises(ValueError, match="levels_m"):
        InformationField(terrain, levels_m=(10.0, 20.0))
