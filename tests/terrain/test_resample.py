"""Resampling a DEM: area means when coarser (known answers on a plane and a sinusoid), the spline when finer."""

import math

import numpy as np
import pytest

from dualnav.terrain import TerrainError, TerrainMap
from dualnav.terrain.resample import crop_map, resample_axis, resample_map, subcell_offsets


def grid_map(f, spacing=50.0, size=20000.0):
    axis = np.arange(0.0, size + 0.5 * spacing, spacing)
    n, e = np.meshgrid(axis, axis, indexing="ij")
    return TerrainMap(axis, axis, f(n, e), name="test")


def test_axis_and_offsets():
    np.testing.assert_allclose(resample_axis(0.0, 1000.0, 300.0), [0.0, 300.0, 600.0, 900.0])
    np.testing.assert_allclose(resample_axis(0.0, 900.0, 300.0), [0.0, 300.0, 600.0, 900.0])
    np.testing.assert_allclose(subcell_offsets(100.0, 50.0), [-25.0, 25.0])
    np.testing.assert_allclose(subcell_offsets(30.0, 90.0), [0.0])  # finer: the node itself


def test_area_mean_of_a_plane_is_the_plane_inside_the_map():
    plane = grid_map(lambda n, e: 300.0 + 0.01 * n - 0.02 * e)
    coarse = resample_map(plane, 1000.0)
    n, e = np.meshgrid(coarse.north_m, coarse.east_m, indexing="ij")
    inside = (n > 500) & (n < 19500) & (e > 500) & (e < 19500)
    np.testing.assert_allclose(coarse.elevation_m[inside], (300.0 + 0.01 * n - 0.02 * e)[inside], atol=1e-9)
    assert coarse.spacing_m == (1000.0, 1000.0) and coarse.extent == (0.0, 20000.0, 0.0, 20000.0)


def test_area_mean_attenuates_a_sinusoid_by_the_discrete_sinc():
    wavelength = 4000.0
    wave = grid_map(lambda n, e: 500.0 + 100.0 * np.sin(2 * math.pi * n / wavelength) + 0.0 * e)
    cell = 1000.0
    coarse = resample_map(wave, cell)
    q = subcell_offsets(cell, 50.0).size
    x = math.pi * cell / wavelength
    factor = math.sin(x) / (q * math.sin(x / q))  # the midpoint rule's average of a sinusoid over a cell
    rows = (coarse.north_m > 1000) & (coarse.north_m < 19000)
    expected = 500.0 + 100.0 * factor * np.sin(2 * math.pi * coarse.north_m[rows] / wavelength)
    np.testing.assert_allclose(coarse.elevation_m[rows, 5], expected, atol=0.05)  # the 50 m spline's own error
    assert factor < 0.91  # a point sample would not attenuate: this is an area mean


def test_a_finer_grid_samples_the_spline():
    rough = grid_map(lambda n, e: 400.0 + 50.0 * np.sin(n / 700.0) * np.cos(e / 900.0), spacing=200.0, size=8000.0)
    fine = resample_map(rough, 60.0)
    n, e = np.meshgrid(fine.north_m, fine.east_m, indexing="ij")
    np.testing.assert_allclose(fine.elevation_m, rough.elevation(n.ravel(), e.ravel()).reshape(n.shape), atol=1e-9)


def test_bad_cells_name_the_problem():
    small = grid_map(lambda n, e: 0.0 * n, spacing=100.0, size=2000.0)
    with pytest.raises(TerrainError, match="4 x 4"):
        resample_map(small, 1500.0)
    with pytest.raises(TerrainError, match="positive"):
        resample_map(small, -5.0)


def test_crop_keeps_the_samples_and_the_coordinates():
    m = grid_map(lambda n, e: n + 2 * e, spacing=100.0, size=2000.0)
    crop = crop_map(m, (500.0, 1000.0), (1200.0, 300.0))
    assert crop.extent == (500.0, 1000.0, 300.0, 1200.0)
    np.testing.assert_allclose(crop.elevation(np.array([700.0]), np.array([800.0])), [700.0 + 1600.0])
    with pytest.raises(TerrainError, match="crop"):
        crop_map(m, (0.0, 100.0), (0.0, 2000.0))


def test_a_map_source_crops_then_resamples_then_floors_at_the_sea_level():
    from dualnav.terrain import load_map
    from dualnav.terrain.loaders import MapSource

    source = MapSource("topobathy", sea_level_m=0.0, crop_north_m=(10000.0, 50000.0),
                       crop_east_m=(130000.0, 170000.0), cell_m=600.0)
    t = load_map(source)
    assert t.spacing_m == (600.0, 600.0) and t.sea_level_m == 0.0
    n0, n1, e0, e1 = t.extent
    assert 10000.0 <= n0 < 12500.0 and 47500.0 < n1 <= 50000.0 and 130000.0 <= e0 < 132500.0
    assert t.elevation_m.min() == 0.0  # the sea floor is under the water surface
    raw = load_map("topobathy")
    inside = np.array([[25000.0, 150000.0], [30000.0, 140000.0]])
    np.testing.assert_allclose(t.elevation(inside[:, 0], inside[:, 1]),
                               np.maximum(raw.elevation(inside[:, 0], inside[:, 1]), 0.0), atol=40.0)


def test_mission_map_keys_are_checked():
    from dualnav.missions import MissionError, load_mission, with_settings

    mission = load_mission("detour")
    assert with_settings(mission, ["map.cell_m=50.0"]).resolve_map_path().cell_m == 50.0
    for bad, message in (("map.cell_m=0.0", "map.cell_m: must be > 0"),
                         ("map.crop_north_m=[5.0, 1.0]", "map.crop_north_m: must be \\[low, high\\]"),
                         ("map.crop_east_m=[1.0]", "map.crop_east_m: must be a list of 2 numbers")):
        with pytest.raises(MissionError, match=message):
            with_settings(mission, [bad])
