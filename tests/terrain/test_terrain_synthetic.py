"""Synthetic relief and the detour map: statistics, flatness of the plateau, determinism."""

import dataclasses

import numpy as np
import pytest

from dualnav.terrain import GeodeticOrigin, TerrainError, detour_map, synthetic_map
from dualnav.terrain.synthetic import (DetourRecipe, detour_map_from_recipe, gaussian_random_field, load_detour_recipe,
                                       plateau_blend, smooth_step)


@pytest.fixture(scope="module")
def detour():
    return detour_map()


def sample_grid(north_range, east_range, count_north, count_east):
    return np.meshgrid(np.linspace(*north_range, count_north), np.linspace(*east_range, count_east), indexing="ij")


# ------------------------------------------------------------------------------------------------
# building blocks
# ------------------------------------------------------------------------------------------------


def test_smooth_step_values_symmetry_and_flat_ends():
    t = np.linspace(-0.5, 1.5, 201)
    w = smooth_step(t)
    assert np.all(w[t <= 0.0] == 0.0) and np.all(w[t >= 1.0] == 1.0)
    assert smooth_step(0.5) == pytest.approx(0.5)
    np.testing.assert_allclose(smooth_step(1.0 - t), 1.0 - w, atol=1e-15)
    assert np.all(np.diff(w) >= 0.0)
    assert smooth_step(0.05) < 1e-8  # every derivative vanishes at the ends


def test_plateau_blend_band():
    east = np.array([3000.0, 4000.0, 5000.0, 2800.0, 5200.0, 2600.0, 5400.0, 0.0])
    np.testing.assert_allclose(plateau_blend(east, 4000.0, 1000.0, 400.0), [0, 0, 0, 0.5, 0.5, 1, 1, 1], atol=1e-15)


def test_gaussian_random_field_statistics():
    """Standardised field; slope std per axis near 1/l (covariance exp(-r²/(2 l²)))."""
    correlation_cells = 8.0
    field = gaussian_random_field(np.random.default_rng(0), (400, 400), correlation_cells)
    assert field.mean() == pytest.approx(0.0, abs=1e-12)
    assert field.std() == pytest.approx(1.0, rel=1e-12)
    slope_std = np.std(np.diff(field, axis=1))  # per cell; a finite difference slightly underestimates
    assert slope_std == pytest.approx(1.0 / correlation_cells, rel=0.1)
    lag = int(correlation_cells)
    correlation = np.mean(field[:, :-lag] * field[:, lag:])
    assert correlation == pytest.approx(np.exp(-0.5), abs=0.05)


# ------------------------------------------------------------------------------------------------
# synthetic_map
# ------------------------------------------------------------------------------------------------


def test_synthetic_map_determinism_and_parameters():
    settings = {"size_m": 2000.0, "spacing_m": 20.0, "mean_elevation_m": 500.0, "relief_std_m": 25.0}
    first = synthetic_map(np.random.default_rng(123), **settings)
    again = synthetic_map(np.random.default_rng(123), **settings)
    other = synthetic_map(np.random.default_rng(124), **settings)
    np.testing.assert_array_equal(first.elevation_m, again.elevation_m)
    assert np.max(np.abs(first.elevation_m - other.elevation_m)) > 10.0
    assert first.elevation_m.shape == (101, 101)
    assert first.extent == (0.0, 2000.0, 0.0, 2000.0)
    assert first.elevation_m.mean() == pytest.approx(500.0)
    assert first.elevation_m.std() == pytest.approx(25.0)
    assert first.name == "synthetic" and first.origin is None


def test_synthetic_map_default_size():
    terrain = synthetic_map(np.random.default_rng(5))
    assert terrain.elevation_m.shape == (321, 321)
    assert terrain.spacing_m == (25.0, 25.0)


@pytest.mark.parametrize(
    ("kwargs", "problem"),
    [
        ({"spacing_m": 0.0}, "spacing_m"),
        ({"size_m": 1010.0, "spacing_m": 25.0}, "whole multiple"),
        ({"relief_std_m": -1.0}, "relief_std_m"),
    ],
)
def test_synthetic_map_rejects_bad_parameters(kwargs, problem):
    with pytest.raises(TerrainError, match=problem):
        synthetic_map(np.random.default_rng(0), **kwargs)


# ------------------------------------------------------------------------------------------------
# detour_map
# ------------------------------------------------------------------------------------------------


def test_detour_geometry(detour):
    assert detour.name == "detour"
    assert detour.extent == (0.0, 8000.0, 0.0, 8000.0)
    assert detour.spacing_m == (25.0, 25.0)
    assert detour.origin == GeodeticOrigin(45.0, 6.0, 0.0)


def test_detour_plateau_is_flat_at_300(detour):
    north, east = sample_grid((0.0, 8000.0), (3000.0, 5000.0), 641, 321)  # 12.5 m x 6.25 m, off-grid points
    h, dh_dn, dh_de = detour.elevation_and_gradient(north, east)
    assert np.max(np.hypot(dh_dn, dh_de)) < 1e-3
    assert np.max(np.abs(h - 300.0)) < 0.01
    band = np.abs(detour.east_m - 4000.0) <= 1000.0
    assert np.all(detour.elevation_m[:, band] == 300.0)
    # the straight line of the default mission, (1000, 4000) -> (7000, 4000) at 600 m, is on the plateau
    line_h, _, _ = detour.elevation_and_gradient(np.linspace(1000.0, 7000.0, 601), 4000.0)
    np.testing.assert_allclose(line_h, 300.0, atol=1e-9)


@pytest.mark.parametrize("side", [(0.0, 2600.0), (5400.0, 8000.0)], ids=["west", "east"])
def test_detour_sides_are_rough(detour, side):
    north, east = sample_grid((0.0, 8000.0), side, 320, 105)
    h, dh_dn, dh_de = detour.elevation_and_gradient(north, east)
    slope = np.hypot(dh_dn, dh_de)
    assert 0.1 <= np.median(slope) <= 0.3
    assert np.mean(slope < 0.02) < 0.02  # almost nowhere flat
    assert 30.0 < np.std(h) < 50.0
    assert 150.0 <= h.min() and h.max() <= 450.0


def test_detour_elevation_range_and_smooth_transition(detour):
    assert 150.0 <= detour.elevation_m.min() and detour.elevation_m.max() <= 450.0
    north, east = sample_grid((0.0, 8000.0), (2500.0, 3100.0), 161, 241)
    _, dh_dn, dh_de = detour.elevation_and_gradient(north, east)
    assert np.max(np.hypot(dh_dn, dh_de)) < 1.5  # no cliffs in the transition


def test_detour_is_deterministic():
    first = detour_map()
    np.testing.assert_array_equal(first.elevation_m, detour_map().elevation_m)
    other = detour_map_from_recipe(dataclasses.replace(load_detour_recipe(), seed=1))
    assert np.max(np.abs(other.elevation_m - first.elevation_m)) > 50.0


def test_detour_recipe_is_the_packaged_file():
    recipe = load_detour_recipe()
    assert recipe.seed == 2018
    band = (recipe.plateau_centre_east_m, recipe.plateau_half_width_m, recipe.transition_width_m)
    assert band == (4000.0, 1000.0, 400.0)
    assert recipe.origin == GeodeticOrigin(45.0, 6.0, 0.0)


def test_detour_recipe_validation():
    table = dataclasses.asdict(load_detour_recipe())
    with pytest.raises(TerrainError, match="recipe.toml: unknown key\\(s\\) colour"):
        DetourRecipe.from_mapping({**table, "colour": "green"}, "recipe.toml")
    with pytest.raises(TerrainError, match="recipe.toml: missing key\\(s\\) seed"):
        DetourRecipe.from_mapping({k: v for k, v in table.items() if k != "seed"}, "recipe.toml")
    with pytest.raises(TerrainError, match="seed must be an integer"):
        DetourRecipe.from_mapping({**table, "seed": 1.5}, "recipe.toml")
    with pytest.raises(TerrainError, match="spacing_m must be > 0"):
        DetourRecipe.from_mapping({**table, "spacing_m": 0}, "recipe.toml")
