"""The ``topobathy`` built-in: matplotlib's real coastal grid on a regular local grid, sea floor below 0 m."""

import numpy as np

from dualnav.terrain import load_map, local_to_geodetic


def test_topobathy_is_the_strait_of_georgia_on_a_regular_grid():
    t = load_map("topobathy")
    assert t.elevation_m.shape == (91, 120)
    d_north, d_east = t.spacing_m
    assert 2400 < d_north < 2460 and 2460 < d_east < 2520  # 0.0223° of latitude, 0.0333° of longitude at 48-50 N
    lat, lon = local_to_geodetic(np.array([0.0, t.extent[1]]), np.array([0.0, t.extent[3]]), t.origin)
    np.testing.assert_allclose(lat, [48.0164, 49.9842], atol=1e-3)
    np.testing.assert_allclose(lon, [-125.9833, -122.0166], atol=1e-3)
    assert t.elevation_m.min() < -1000 and t.elevation_m.max() > 2000  # sea floor and mountains
    assert 0.3 < float(np.mean(t.elevation_m <= 0)) < 0.6  # about half of it is sea
