"""The smoothed information field: the moment identity, Gaussian smoothing against closed forms, blocks that
agree where they overlap, the level rule, and a slope towards the relief over a wide flat area."""

import casadi
import numpy as np
import pytest

from dualnav.companion.fisher import expected_measurement_information
from dualnav.companion.information_field import (blur_interpolation, casadi_moment_measurement_information,
                                                 field_levels, moment_measurement_information, smoothed_moments,
                                                 stage_distance_m, terrain_moments)
from dualnav.terrain import TerrainMap, load_map


def test_moment_form_equals_the_scenario_average_of_outer_products():
    rng = np.random.default_rng(0)
    grad_n, grad_e = rng.normal(0, 0.2, 7), rng.normal(0, 0.2, 7)
    r = np.array([[4.0, 0.01, 0, 0], [0.01, 0.02, 0, 0], [0, 0, 0.01, 0], [0, 0, 0, 0.03]])  # coupled rows too
    moments = terrain_moments(grad_n, grad_e).mean(axis=0)
    expected = expected_measurement_information(grad_n, grad_e, r)
    assert np.allclose(moment_measurement_information(moments, r), expected, atol=1e-12)
    symbolic = casadi_moment_measurement_information(casadi.DM(moments), r)
    assert np.allclose(np.array(symbolic), expected, atol=1e-12)


def sine_map(amplitude=50.0, wavelength=2000.0, spacing=20.0, size=12000.0):
    """``h = A sin(k n)``: ``h_n = A k cos(k n)``, ``h_n² = A² k² (1 + cos 2kn) / 2``, ``h_e = 0``."""
    axis = np.arange(0.0, size + spacing / 2, spacing)
    k = 2 * np.pi / wavelength
    return TerrainMap(axis, axis, amplitude * np.sin(k * axis)[:, None] * np.ones(axis.size)), amplitude, k


def test_smoothing_matches_the_gaussian_of_a_sine_in_closed_form():
    """A Gaussian of std ``b`` multiplies ``cos(k n)`` by ``exp(-k² b²/2)``. The filter sampled on the lattice of
    ``b/4`` and truncated at 4 std reproduces it to 1e-4 of the moment's scale: sampling at 4 per std errs by
    ~exp(-2π² 4²) (nothing), the truncation by the Gaussian's mass beyond 4 std, 2 Φ(-4) = 6.3e-5, and the
    spline of the 20 m map by ~(kh)⁴/384 ≈ 1e-7."""
    terrain, a, k = sine_map()
    for blur in (100.0, 400.0, 1000.0):
        spacing = blur / 4
        first = (int(4000 / spacing), int(4000 / spacing))
        block = smoothed_moments(terrain, blur, spacing, first, (9, 3))
        north = (first[0] + np.arange(9)) * spacing
        expected_hn = a * k * np.cos(k * north) * np.exp(-0.5 * (k * blur) ** 2)
        expected_hnn = 0.5 * a**2 * k**2 * (1 + np.cos(2 * k * north) * np.exp(-2 * (k * blur) ** 2))
        assert np.allclose(block[0], expected_hn[:, None], atol=1e-4 * a * k)
        assert np.allclose(block[2], expected_hnn[:, None], atol=1e-4 * (a * k) ** 2)
        assert np.allclose(block[[1, 3, 4]], 0.0, atol=1e-12)


def test_a_plane_keeps_its_moments_beyond_the_map_and_blocks_agree_where_they_overlap():
    axis = np.linspace(0.0, 3000.0, 31)
    plane = TerrainMap(axis, axis, 0.1 * axis[:, None] - 0.05 * axis[None, :])
    block = smoothed_moments(plane, 200.0, 50.0, (-20, -20), (100, 100))  # -1 km .. 4 km: beyond the map too
    assert np.allclose(block.reshape(5, -1).T, [0.1, -0.05, 0.01, -0.005, 0.0025], atol=1e-12)
    terrain = load_map("detour")
    a = smoothed_moments(terrain, 300.0, 75.0, (20, 40), (30, 30))
    b = smoothed_moments(terrain, 300.0, 75.0, (35, 30), (30, 30))
    assert np.array_equal(a[:, 15:, :20], b[:, :15, 10:])  # the same lattice points: the same values, bit for bit


def test_the_levels_start_at_the_stage_distance_and_interpolate_linearly():
    assert stage_distance_m(5, 1.0, 2.0, 0.1) == pytest.approx(100.0)
    levels = field_levels(100.0)
    assert levels.blur_m[0] == 100.0 and levels.blur_m[-1] == pytest.approx(1600.0)
    assert np.allclose(np.diff(np.log(levels.blur_m)), 0.5 * np.log(2.0))
    assert levels.sample_spacing_m[0] == 25.0 and levels.node_spacing_m[0] == 50.0
    assert blur_interpolation(levels.blur_m, 0.0) == (0, 0.0)  # the floor
    k, w = blur_interpolation(levels.blur_m, 170.0)
    assert k == 1 and w == pytest.approx((170.0 - levels.blur_m[1]) / (levels.blur_m[2] - levels.blur_m[1]))
    assert blur_interpolation(levels.blur_m, 1e6) == (len(levels.blur_m) - 2, 1.0)
    with pytest.raises(ValueError, match="stage distance"):
        field_levels(0.0)


def test_smoothing_makes_the_flat_plateau_slope_towards_the_relief():
    """On the plateau's centre line the exact squared slope is zero; smoothed by 300-900 m it is positive and
    grows towards the rough side (east of 5000 m), so an optimiser has a gradient."""
    terrain = load_map("detour")
    _, grad_n, grad_e = terrain.elevation_and_gradient(3000.0, 4000.0)
    assert abs(grad_n) + abs(grad_e) < 1e-12
    for blur in (300.0, 650.0, 900.0):
        spacing = blur / 4
        row = int(round(3000.0 / spacing))
        columns = [int(round(east / spacing)) for east in (4000.0, 4250.0, 4500.0, 4750.0)]
        squared_slope = [float(sum(smoothed_moments(terrain, blur, spacing, (row, j), (1, 1))[[2, 4], 0, 0]))
                         for j in columns]
        assert squared_slope[0] > 0.0
        assert np.all(np.diff(squared_slope) > 0.0)
