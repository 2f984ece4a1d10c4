"""The textbook bootstrap filter against the exact Kalman filter on the linear-Gaussian case of
test_particle_filter (a plane terrain, both sensors reweighting), and the observation models it shares
with the flown filter.

Tolerances: without resampling the filter is self-normalised importance sampling, so its error is that
of ESS independent draws (Kong's rule), as in test_particle_filter: 5 on ``sqrt(ESS) z`` and
``5 sqrt(1 + δ_ij)`` on ``sqrt(ESS) W``. With resampling, the ancestry coalesces; the bound of
test_particle_filter's resampling test (16 on ``sqrt(N) z``, 25 on ``sqrt(N) W``) holds here too. Both
comparisons fail for an altimeter likelihood with ``σ`` in place of ``σ²`` (checked by hand: the largest
whitened covariance error is then 29 and 77, against 5·√2 and 25).

Every filter test runs on both implementations (``kernels``): the compiled one draws other random numbers
from the same generator, so it is held to the same statistical bounds, not to the numpy path's numbers; on
the map's own spline (a TerrainMap), where the compiled path fuses the lookup, the two are compared with
each other at the end.
"""

import math

import numpy as np
import pytest
from test_particle_filter import (MODEL, PRIOR_MEAN, PRIOR_STD, SIGMA_ALT, VELOCITY_COV, PlaneTerrain,
                                  kalman_reference, simulate_measurements)

from dualnav.companion.bootstrap_filter import BootstrapFilter
from dualnav.companion.observation_models import AltimeterModel, VelocitySensorModel
from dualnav.terrain import load_map

KERNELS = pytest.mark.parametrize("kernels", ["numpy", "numba"])


@pytest.fixture(scope="module")
def measurements():
    return simulate_measurements(123)


def run(measurements, seed, n, **settings):
    pf = BootstrapFilter(MODEL, AltimeterModel(PlaneTerrain(), SIGMA_ALT), n, PRIOR_MEAN, PRIOR_STD,
                         np.random.default_rng(seed), **settings)
    for time_s, control, altimeter, velocity in measurements:
        pf.update_altitude(time_s, altimeter, control)
        pf.update_velocity(time_s, velocity, VELOCITY_COV, control)
    return pf


def whitened(pf, mean, cov):
    inverse_factor = np.linalg.inv(np.linalg.cholesky(cov))
    return inverse_factor @ (pf.mean - mean), inverse_factor @ pf.cov @ inverse_factor.T - np.eye(6)


@KERNELS
def test_importance_sampling_matches_kalman(measurements, kernels):
    pf = run(measurements, seed=1, n=100_000, resample_threshold=0.0, kernels=kernels)
    assert pf.n_resamples == 0
    assert 100 < pf.ess < 100_000  # reweighting by the 0.3 m/s velocity readings too: a few hundred here
    z, w = whitened(pf, *kalman_reference(measurements))
    scale = math.sqrt(pf.ess)
    assert np.max(np.abs(scale * z)) < 5.0, scale * z
    assert np.all(np.abs(scale * w) < 5.0 * np.sqrt(1.0 + np.eye(6))), scale * w


@KERNELS
def test_resampling_filter_matches_kalman(measurements, kernels):
    pf = run(measurements, seed=2, n=20_000, resample_threshold=0.5, kernels=kernels)
    assert pf.n_resamples >= 2
    z, w = whitened(pf, *kalman_reference(measurements))
    scale = math.sqrt(pf.n_particles)
    assert np.max(np.abs(scale * z)) < 16.0, scale * z
    assert np.max(np.abs(scale * w)) < 25.0, scale * w


@KERNELS
def test_same_seed_same_cloud(measurements, kernels):
    first, second = run(measurements, 7, 500, kernels=kernels), run(measurements, 7, 500, kernels=kernels)
    np.testing.assert_array_equal(first.particles, second.particles)
    np.testing.assert_array_equal(first.weights, second.weights)


@KERNELS
def test_a_reading_no_particle_can_explain_is_skipped(kernels):
    class Nowhere:
        def elevation(self, north, east):
            return np.full(np.shape(north), np.nan)

    pf = BootstrapFilter(MODEL, AltimeterModel(Nowhere(), 2.0), 100, PRIOR_MEAN, PRIOR_STD, np.random.default_rng(0),
                         kernels=kernels)
    weights = pf.weights.copy()
    pf.update_altitude(1.0, 300.0, np.zeros(3))
    assert pf.n_degenerate_updates == 1
    np.testing.assert_array_equal(pf.weights, weights)


def test_altimeter_model_known_answers():
    model = AltimeterModel(PlaneTerrain(), 2.0)
    north, east, down = np.array([0.0, 10.0]), np.array([0.0, 0.0]), np.array([-400.0, -400.0])
    # h_m = 0.3 n - 0.2 e + 150: readings 250 and 247 m
    np.testing.assert_allclose(model.observe(north, east, down), [250.0, 247.0])
    np.testing.assert_allclose(model.log_likelihood(250.0, north, east, down), [0.0, -0.5 * (3.0 / 2.0) ** 2])
    off = AltimeterModel(PlaneTerrain(nan_east_above=5.0), 2.0)
    assert off.log_likelihood(250.0, north, np.array([0.0, 10.0]), down)[1] == -np.inf


def test_altimeter_marginal_update_is_the_scalar_kalman_update():
    model = AltimeterModel(PlaneTerrain(), 2.0)
    north, east = np.array([0.0]), np.array([0.0])
    # d ~ N(-400, 9), y = -d - 150 + eps, eps ~ N(0, 4); y = 256: residual 256 - 400 + 150 = 6
    log_likelihood, means, var = model.marginal_update(256.0, north, east, np.array([-400.0]), 9.0)
    assert log_likelihood[0] == pytest.approx(-0.5 * 36.0 / 13.0)
    assert means[0] == pytest.approx(-400.0 - 9.0 / 13.0 * 6.0)
    assert var == pytest.approx(9.0 * 4.0 / 13.0)


def test_velocity_model_log_likelihood_is_the_gaussian_quadratic_form():
    cov = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.0], [0.0, 0.0, 0.01]])
    reading, velocities = np.array([1.0, 2.0, 0.5]), np.array([[0.9, 1.0], [2.1, 2.0], [0.5, 0.5]])
    residual = reading[:, None] - velocities
    expected = -0.5 * np.einsum("in,ij,jn->n", residual, np.linalg.inv(cov), residual)
    np.testing.assert_allclose(VelocitySensorModel.log_likelihood(reading, velocities, cov), expected)
    np.testing.assert_array_equal(VelocitySensorModel.H @ np.arange(6.0), [3.0, 4.0, 5.0])


def _fly_over_map(kernels: str, seed: int, terrain, n: int = 20_000):
    """The benchmark's flight (straight and level at 10 m/s over the map's centre, noise-free readings)."""
    n0, n1, e0, e1 = terrain.extent
    centre = (0.5 * (n0 + n1), 0.5 * (e0 + e1))
    truth = np.array([*centre, -float(terrain.elevation(*centre)) - 500.0, 7.0, 7.0, 0.0])
    pf = BootstrapFilter(MODEL, AltimeterModel(terrain, 2.0), n, truth, [100.0, 100.0, 10.0, 0.5, 0.5, 0.5],
                         np.random.default_rng(seed), kernels=kernels)
    state = truth.copy()
    for k in range(1, 31):
        state = MODEL.predict_mean(state, np.zeros(3), 0.1)
        pf.update_altitude(0.1 * k, -state[2] - float(terrain.elevation(state[0], state[1])), np.zeros(3))
    return pf, state


def test_compiled_path_on_the_map_spline_agrees_with_numpy():
    """On a TerrainMap the compiled path evaluates the spline itself (fused with the prediction): both paths
    resample, and their estimates agree within the posterior spread (the random streams differ, so only
    statistically: 5 standard deviations of the difference of two independent estimates, each within
    ``sqrt(P_ii)`` of the posterior mean, plus 5 m for the filters' own bias at this N)."""
    terrain = load_map("jacksboro")
    compiled, truth = _fly_over_map("numba", 3, terrain)
    reference, _ = _fly_over_map("numpy", 3, terrain)
    assert compiled.n_resamples > 0 and reference.n_resamples > 0
    spread = np.sqrt(np.diag(reference.cov) + np.diag(compiled.cov))
    assert np.all(np.abs(compiled.mean - reference.mean) < 5 * spread + np.array([5.0, 5.0, 5.0, 0.5, 0.5, 0.5]))
    assert np.all(np.abs(compiled.mean[:2] - truth[:2]) < 5 * np.sqrt(np.diag(compiled.cov)[:2]) + 5.0)
    np.testing.assert_allclose(compiled.weights.sum(), 1.0, rtol=1e-12)


def test_unknown_kernels_are_refused():
    with pytest.raises(ValueError, match="kernels"):
        BootstrapFilter(MODEL, AltimeterModel(PlaneTerrain(), 2.0), 10, PRIOR_MEAN, PRIOR_STD,
                        np.random.default_rng(0), kernels="fortran")
