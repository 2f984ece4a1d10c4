"""The truth simulator's process noise: the discrete draws."""

import numpy as np
import pytest

from dualnav.sim.disturbance import DisturbanceError, draw_process_noise


def test_process_noise_statistics():
    rng = np.random.default_rng(2024)
    n = 20000
    draws = [draw_process_noise(rng, 1.5, 0.2) for _ in range(n)]
    xi = np.array([np.concatenate(d) for d in draws])  # (n, 6)
    sigma = np.array([1.5] * 3 + [0.2] * 3)
    assert np.all(np.abs(xi.mean(axis=0)) < 5 * sigma / np.sqrt(n))
    np.testing.assert_allclose(xi.std(axis=0), sigma, rtol=0.03)
    correlation = np.corrcoef(xi.T)
    assert np.max(np.abs(correlation - np.eye(6))) < 0.04


def test_process_noise_is_the_generator_stream_in_order():
    xi_p, xi_v = draw_process_noise(np.random.default_rng(5), 2.0, 0.5)
    normals = np.random.default_rng(5).standard_normal(6)
    np.testing.assert_array_equal(xi_p, 2.0 * normals[:3])
    np.testing.assert_array_equal(xi_v, 0.5 * normals[3:])
    assert xi_p.shape == xi_v.shape == (3,)


def test_process_noise_is_deterministic_per_seed():
    first = [draw_process_noise(np.random.default_rng(11), 1.0, 0.1) for _ in range(2)]
    np.testing.assert_array_equal(first[0][0], first[1][0])
    np.testing.assert_array_equal(first[0][1], first[1][1])
    other = draw_process_noise(np.random.default_rng(12), 1.0, 0.1)
    assert not np.array_equal(first[0][0], other[0])


def test_process_noise_with_zero_sigma_is_zero():
    xi_p, xi_v = draw_process_noise(np.random.default_rng(0), 0.0, 0.0)
    np.testing.assert_array_equal(xi_p, np.zeros(3))
    np.testing.assert_array_equal(xi_v, np.zeros(3))


@pytest.mark.parametrize(("rng", "sigma_p", "sigma_v", "message"), [
    (np.random.default_rng(0), -1.0, 0.1, "sigma_p"),
    (np.random.default_rng(0), 1.0, float("nan"), "sigma_v"),
    (np.random.RandomState(0), 1.0, 0.1, "Generator"),
])
def test_process_noise_rejects_bad_values(rng, sigma_p, sigma_v, message):
    with pytest.raises(DisturbanceError, match=message):
        draw_process_noise(rng, sigma_p, sigma_v)
