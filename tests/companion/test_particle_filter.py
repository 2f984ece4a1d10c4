"""Particle filter: against an exact Kalman filter on a linear-Gaussian case, plus the edge cases.

Linear-Gaussian case: over a plane ``h_m(n, e) = g_n n + g_e e + h0`` the altimeter
``y = -d - h_m(n, e) + eta`` is linear in the state, ``y = H x - h0 + eta`` with
``H = (-g_n, -g_e, -1, 0, 0, 0)``, and so is the velocity sensor; with the Gaussian prior and
process noise the exact posterior is the Kalman filter's (same ``A(dt)``, ``B(dt)``, ``Q(dt)``,
``R``). The filter's estimates are compared in the KF's whitened coordinates: with ``L L^T = P_kf``,
``z = L^-1 (m_pf - m_kf)`` and ``W = L^-1 P_pf L^-T - I``. For ``M`` independent draws from the
posterior, ``sqrt(M) z ~ N(0, I)`` and ``sqrt(M) W_ij`` has variance ``1 + delta_ij``.

Tolerance reasoning (calibrated over 40 seeds with this scenario, see each test):

- without resampling the filter is self-normalised importance sampling, whose Monte Carlo error is
  that of ``ESS`` independent draws (Kong's rule); measured std of ``sqrt(ESS) z`` 0.6-1.1 and of
  ``sqrt(ESS) W_ii`` 0.8-1.2 (ESS ~2400 of 50000). Tolerance: 5 on the mean (0.1 posterior
  standard deviations), ``5 sqrt(1 + delta_ij)`` on ``W``.
- with resampling the cloud's ancestry coalesces (the plane leaves the contour direction
  unobserved, so that direction is carried from the prior by fewer and fewer distinct ancestors)
  and the error exceeds the ``1/sqrt(N)`` of independent draws; measured std of ``sqrt(N) z``
  up to 4.0 and of ``sqrt(N) W_ii`` up to 4.8 (4 resamplings). Tolerance: 16 on the mean (0.11
  posterior standard deviations at N = 20000), 25 on ``W`` (0.18).

These tolerances do catch mistakes: a likelihood with ``sigma`` for ``sigma²``, a correction that
forgets the previous weights, a biased resampler (``w^1.3``) or a ``Q`` that ignores the interval
each fail at least one of the two comparisons (checked by hand).
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from dualnav.companion.particle_filter import (LOG_WEIGHT_UNDERFLOW, ParticleFilter, ParticleFilterError, Posterior,
                                                capped_kernel_covariance, psd_factor, regularisation_bandwidth,
                                                weighted_mean_and_covariance)
from dualnav.companion.plant_model import PlantModel

GRADIENT_N, GRADIENT_E, TERRAIN_H0 = 0.3, -0.2, 150.0
MODEL = PlantModel(damping_c=0.1, control_period_s=1.0, u_max=2.0, sigma_p=1.0, sigma_v=0.1)
PRIOR_MEAN = np.array([100.0, -50.0, -400.0, 2.0, -1.0, 0.0])
PRIOR_STD = np.array([20.0, 20.0, 5.0, 0.3, 0.3, 0.3])
SIGMA_ALT = 3.0
VELOCITY_COV = np.diag([0.3, 0.35, 0.25]) ** 2
# (time of the measurements, control held since the previous one): 1 s, a lost packet (2 s), 0.5 s
SCHEDULE = [
    (1.0, (0.5, 0.0, 0.1)),
    (3.0, (0.5, -0.5, 0.0)),
    (3.5, (0.0, -1.0, 0.0)),
]
H_ALTITUDE = np.array([[-GRADIENT_N, -GRADIENT_E, -1.0, 0.0, 0.0, 0.0]])
H_VELOCITY = np.hstack([np.zeros((3, 3)), np.eye(3)])


class PlaneTerrain:
    """``h_m(n, e) = g_n n + g_e e + h0``, NaN where ``east > nan_east_above`` (off the map)."""

    def __init__(self, nan_east_above: float = np.inf):
        self.nan_east_above = nan_east_above

    def elevation(self, north, east):
        north = np.asarray(north, dtype=float)
        east = np.asarray(east, dtype=float)
        height = GRADIENT_N * north + GRADIENT_E * east + TERRAIN_H0
        return np.where(east > self.nan_east_above, np.nan, height)


class NowhereTerrain:
    """A map that covers nothing."""

    def elevation(self, north, east):
        return np.full(np.shape(north), np.nan)


def simulate_measurements(seed: int, schedule=SCHEDULE) -> list[tuple[float, np.ndarray, float, np.ndarray]]:
    """A truth drawn from the prior and the model; returns ``(t, u, altimeter, velocity)`` per step."""
    rng = np.random.default_rng(seed)
    truth = PRIOR_MEAN + PRIOR_STD * rng.standard_normal(6)
    velocity_factor = np.linalg.cholesky(VELOCITY_COV)
    time_s, measurements = 0.0, []
    for next_time, control in schedule:
        dt = next_time - time_s
        transition, gain = MODEL.transition(dt)
        noise_std = np.sqrt(np.diag(MODEL.process_noise_cov(dt)))
        truth = transition @ truth + gain @ np.array(control) + noise_std * rng.standard_normal(6)
        altimeter = float((H_ALTITUDE @ truth)[0]) - TERRAIN_H0 + SIGMA_ALT * rng.standard_normal()
        velocity = truth[3:] + velocity_factor @ rng.standard_normal(3)
        measurements.append((next_time, np.array(control), altimeter, velocity))
        time_s = next_time
    return measurements


def kalman_reference(measurements) -> tuple[np.ndarray, np.ndarray]:
    """The exact posterior mean (6,) and covariance (6, 6) after all measurements."""
    mean, cov, time_s = PRIOR_MEAN.copy(), np.diag(PRIOR_STD**2), 0.0
    for next_time, control, altimeter, velocity in measurements:
        dt = next_time - time_s
        transition, gain = MODEL.transition(dt)
        mean = transition @ mean + gain @ control
        cov = transition @ cov @ transition.T + MODEL.process_noise_cov(dt)
        for h, y, r, offset in (
            (H_ALTITUDE, np.array([altimeter]), np.array([[SIGMA_ALT**2]]), -TERRAIN_H0),
            (H_VELOCITY, velocity, VELOCITY_COV, 0.0),
        ):
            innovation_cov = h @ cov @ h.T + r
            kalman_gain = cov @ h.T @ np.linalg.inv(innovation_cov)
            mean = mean + kalman_gain @ (y - (h @ mean + offset))
            joseph = np.eye(6) - kalman_gain @ h
            cov = joseph @ cov @ joseph.T + kalman_gain @ r @ kalman_gain.T
        time_s = next_time
    return mean, cov


def run_filter(measurements, seed: int, n_particles: int, **settings) -> tuple[Posterior, ParticleFilter]:
    pf = ParticleFilter(
        MODEL,
        PlaneTerrain(),
        n_particles,
        PRIOR_MEAN,
        PRIOR_STD,
        np.random.default_rng(seed),
        sigma_alt_m=SIGMA_ALT,
        **{"marginalise_down": False, **settings}
    )
    for time_s, control, altimeter, velocity in measurements:
        pf.update_altitude(time_s, altimeter, control)
        posterior = pf.update_velocity(time_s, velocity, VELOCITY_COV, control)
    return posterior, pf


def whitened_errors(posterior: Posterior, mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``z = L^-1 (m_pf - m)`` (6,) and ``W = L^-1 P_pf L^-T - I`` (6, 6) with ``L L^T = cov``."""
    inverse_factor = np.linalg.inv(np.linalg.cholesky(cov))
    z = inverse_factor @ (posterior.mean - mean)
    w = inverse_factor @ posterior.cov @ inverse_factor.T - np.eye(6)
    return z, w


@pytest.fixture(scope="module")
def measurements():
    return simulate_measurements(123)


@pytest.fixture(scope="module")
def kalman(measurements):
    return kalman_reference(measurements)


# ----------------------------------------------------------------------------------------------
# Against the Kalman filter
# ----------------------------------------------------------------------------------------------


def test_kalman_reference_is_informative(kalman):
    # The scenario must test something: the measurements shrink the prior substantially.
    _, cov = kalman
    assert np.sqrt(cov[5, 5]) < 0.5 * PRIOR_STD[5]
    assert np.linalg.det(cov[:3, :3]) < 0.5 * np.prod(PRIOR_STD[:3] ** 2)


def test_importance_sampling_matches_kalman(measurements, kalman):
    # No resampling: Monte Carlo error of ESS independent draws (module docstring).
    posterior, pf = run_filter(measurements, seed=1, n_particles=50_000, resample_threshold=0.0, regularise=False)
    assert pf.n_resamples == 0
    assert 500 < posterior.ess < 50_000  # ~2400 here
    z, w = whitened_errors(posterior, *kalman)
    scale = math.sqrt(posterior.ess)
    assert np.max(np.abs(scale * z)) < 5.0, scale * z
    assert np.all(np.abs(scale * w) < 5.0 * np.sqrt(1.0 + np.eye(6))), scale * w


def test_resampling_filter_matches_kalman(measurements, kalman):
    # Only altimeter readings reweight (velocity readings move the particles): at threshold 0.9 they resample twice.
    posterior, pf = run_filter(measurements, seed=2, n_particles=20_000, regularise=False, resample_threshold=0.9)
    assert pf.n_resamples >= 2
    z, w = whitened_errors(posterior, *kalman)
    scale = math.sqrt(pf.n_particles)
    assert np.max(np.abs(scale * z)) < 16.0, scale * z
    assert np.max(np.abs(scale * w)) < 25.0, scale * w


def test_ensemble_velocity_update_matches_kalman(measurements, kalman):
    """Velocity readings move the particles' velocities (EnKF), altimeter readings reweight them; together
    they stay within the Kalman tolerances here."""
    posterior, pf = run_filter(measurements, seed=5, n_particles=20_000, regularise=True)
    z, w = whitened_errors(posterior, *kalman)
    scale = math.sqrt(pf.n_particles)
    assert np.max(np.abs(scale * z)) < 16.0, scale * z
    assert np.max(np.abs(scale * w)) < 25.0, scale * w


def test_ensemble_velocity_update_keeps_weights_and_ess():
    pf = ParticleFilter(MODEL, PlaneTerrain(), 3000, PRIOR_MEAN, PRIOR_STD, np.random.default_rng(6),
                        marginalise_down=False)
    pf.predict(0.5, np.zeros(3))
    weights = pf.weights.copy()
    prior = pf.posterior()
    before, spread = prior.mean[3:].copy(), prior.cov[3:, 3:].copy()
    reading, noise = PRIOR_MEAN[3:] + 0.5, np.eye(3) * 0.01
    posterior = pf.update_velocity(0.5, reading, noise, np.zeros(3))
    np.testing.assert_array_equal(pf.weights, weights)
    assert pf.n_resamples == 0 and posterior.ess == pytest.approx(3000)
    # The mean moves by K (y - m), K = P (P + R)^-1 (about 0.9 here), plus K times the mean of the N perturbations
    # (each component's sd at most 0.1/sqrt(N)): within 5 of those sds.
    gain = spread @ np.linalg.inv(spread + noise)
    np.testing.assert_allclose(posterior.mean[3:] - before, gain @ (reading - before), rtol=0.0,
                               atol=5 * 0.1 / math.sqrt(3000))


def test_regularised_filter_mean_matches_kalman(measurements, kalman):
    # The jitter inflates the position covariance by about (1 + h²) per resampling, but it has zero
    # mean: the estimate still agrees (measured std of sqrt(N) z up to 3.8 over 40 seeds; the
    # whitened position variances come out about 12-24 % above the KF's after 4 resamplings).
    posterior, pf = run_filter(measurements, seed=3, n_particles=20_000, regularise=True, resample_threshold=0.9)
    assert pf.n_resamples >= 2
    z, w = whitened_errors(posterior, *kalman)
    assert np.max(np.abs(math.sqrt(pf.n_particles) * z)) < 16.0, z
    # inflated, not deflated: the position block of the whitened covariance does not shrink
    assert np.all(np.diag(w)[:3] > -25.0 / math.sqrt(pf.n_particles))


def test_first_readings_at_the_prior_time_match_kalman():
    """Readings at t = 0 take the exact closed-form path (fresh velocities, marginalised d); the
    result must still be the Kalman posterior, and the first velocity reading must not cost ESS."""
    schedule = [(0.0, (0.0, 0.0, 0.0))] + SCHEDULE
    measurements = simulate_measurements(321, schedule)
    mean, cov = kalman_reference(measurements)
    pf = ParticleFilter(MODEL, PlaneTerrain(), 20_000, PRIOR_MEAN, PRIOR_STD, np.random.default_rng(4),
                        sigma_alt_m=SIGMA_ALT, regularise=False, marginalise_down=False)
    t0, u0, alt0, vel0 = measurements[0]
    before = pf.particles[:, :2].copy()
    first_velocity = pf.update_velocity(t0, vel0, VELOCITY_COV, u0)
    # Reweighting by a 0.3 m/s sensor against a 0.3 m/s prior would halve the ESS per axis; the
    # closed form leaves weights and horizontal positions untouched.
    assert first_velocity.ess == pytest.approx(20_000)
    np.testing.assert_array_equal(pf.particles[:, :2], before)
    prior_precision = np.diag(1 / PRIOR_STD[3:] ** 2)
    expected_cov = np.linalg.inv(prior_precision + np.linalg.inv(VELOCITY_COV))
    expected_mean = expected_cov @ (prior_precision @ PRIOR_MEAN[3:] + np.linalg.solve(VELOCITY_COV, vel0))
    tolerance = 4 * np.sqrt(np.diag(expected_cov) / 20_000)
    assert np.all(np.abs(first_velocity.mean[3:] - expected_mean) < tolerance)
    # 4 sigma of a sample covariance
    np.testing.assert_allclose(first_velocity.cov[3:, 3:], expected_cov, rtol=0.05, atol=1.5e-3)
    first_altitude = pf.update_altitude(t0, alt0, u0)
    assert first_altitude.ess > 0.3 * 20_000  # only the horizontal spread (7 m of terrain) costs weight
    for time_s, control, altimeter, velocity in measurements[1:]:
        pf.update_altitude(time_s, altimeter, control)
        posterior = pf.update_velocity(time_s, velocity, VELOCITY_COV, control)
    z, w = whitened_errors(posterior, mean, cov)
    scale = math.sqrt(pf.n_particles)
    assert np.max(np.abs(scale * z)) < 16.0, scale * z
    assert np.max(np.abs(scale * w)) < 25.0, scale * w


def test_capped_kernel_covariance():
    cov = np.diag([900.0, 400.0, 100.0])
    np.testing.assert_allclose(capped_kernel_covariance(cov, 0.5, 1e9), 0.25 * cov)
    capped = capped_kernel_covariance(cov, 0.5, 9.0)
    assert np.max(np.linalg.eigvalsh(capped)) == pytest.approx(9.0)
    np.testing.assert_allclose(capped / capped[0, 0], cov / cov[0, 0])  # same shape


class FlatTerrain:
    def elevation(self, north, east):
        return np.zeros(np.shape(north))


def test_jitter_never_outruns_the_process_noise():
    """Resampling every 0.1 s of a 300 m cloud: with the cap the spread grows like the dynamics allow; a cap so
    large it never binds (the plain kernel, once ``jitter_cap = 0``) inflates it by tens of metres."""
    terrain = FlatTerrain()  # the altimeter reweights by the down position only: the horizontal spread stays
    for cap, bound in ((4.0, 1.0), (1e12, None)):
        pf = ParticleFilter(MODEL, terrain, 4000, PRIOR_MEAN, np.array([300.0, 300.0, 5.0, 0.3, 0.3, 0.3]),
                            np.random.default_rng(9), sigma_alt_m=SIGMA_ALT, resample_threshold=1.0,
                            jitter_cap=cap, marginalise_down=False)
        spread0 = np.sqrt(pf.posterior().cov[0, 0])
        for k in range(1, 51):
            pf.update_altitude(0.1 * k, -PRIOR_MEAN[2], np.zeros(3))
        assert pf.n_resamples == 50
        growth = np.sqrt(pf.posterior().cov[0, 0]) - spread0
        if bound is None:
            assert growth > 50.0  # the plain kernel inflates a 300 m cloud by tens of metres in 5 s
        else:
            assert growth < 5.0 + bound


def test_prediction_matches_the_linear_gaussian_moments():
    # Pure prediction over 2.5 s: the cloud is N independent draws from N(A m + B u, A P A^T + Q).
    n = 40_000
    pf = ParticleFilter(MODEL, PlaneTerrain(), n, PRIOR_MEAN, PRIOR_STD, np.random.default_rng(4),
                        marginalise_down=False)
    control = np.array([1.0, -0.5, 0.2])
    pf.predict(2.5, control)
    transition, gain = MODEL.transition(2.5)
    mean = transition @ PRIOR_MEAN + gain @ control
    cov = transition @ np.diag(PRIOR_STD**2) @ transition.T + MODEL.process_noise_cov(2.5)
    z, w = whitened_errors(pf.posterior(), mean, cov)
    assert pf.time_s == 2.5
    assert np.max(np.abs(math.sqrt(n) * z)) < 5.0
    assert np.all(np.abs(math.sqrt(n) * w) < 5.0 * np.sqrt(1.0 + np.eye(6)))


# ----------------------------------------------------------------------------------------------
# Off the map, degenerate updates
# ----------------------------------------------------------------------------------------------


def make_filter(terrain, n=4000, seed=0, **settings) -> ParticleFilter:
    prior_mean = np.array([0.0, 0.0, -400.0, 0.0, 0.0, 0.0])
    rng = np.random.default_rng(seed)
    return ParticleFilter(MODEL, terrain, n, prior_mean, PRIOR_STD, rng, sigma_alt_m=SIGMA_ALT,
                          **{"marginalise_down": False, **settings})


def test_off_map_particles_get_zero_weight():
    # The map ends at east = 0; the prior straddles it.
    pf = make_filter(PlaneTerrain(nan_east_above=0.0), resample_threshold=0.0)
    posterior = pf.update_altitude(1.0, 250.0, np.zeros(3))
    east = pf.particles[:, 1]
    off_map = east > 0.0
    assert 0.3 < off_map.mean() < 0.7
    assert np.all(pf.weights[off_map] == 0.0)
    assert np.all(np.isneginf(pf.log_weights[off_map]))
    assert pf.weights[~off_map].sum() == pytest.approx(1.0)
    assert np.all(np.isfinite(posterior.mean)) and np.all(np.isfinite(posterior.cov))
    assert posterior.mean[1] < 0.0
    # a velocity update does not resurrect them
    pf.update_velocity(1.0, np.zeros(3), VELOCITY_COV, np.zeros(3))
    assert np.all(pf.weights[off_map] == 0.0)
    assert pf.n_degenerate_updates == 0


def test_off_map_particles_are_never_resampled():
    pf = make_filter(PlaneTerrain(nan_east_above=0.0), resample_threshold=1.0, regularise=False)
    posterior = pf.update_altitude(1.0, 250.0, np.zeros(3))
    assert posterior.resampled and pf.n_resamples == 1
    assert np.all(pf.particles[:, 1] <= 0.0)
    np.testing.assert_array_equal(pf.weights, np.full(pf.n_particles, 1.0 / pf.n_particles))


def test_update_with_the_whole_cloud_off_the_map_is_skipped(caplog):
    pf = make_filter(NowhereTerrain())
    pf.update_velocity(1.0, np.array([0.1, 0.0, 0.0]), VELOCITY_COV, np.zeros(3))
    weights_before = pf.weights.copy()
    with caplog.at_level(logging.WARNING, logger="dualnav.companion.particle_filter"):
        posterior = pf.update_altitude(2.0, 250.0, np.zeros(3))
    assert pf.n_degenerate_updates == 1 and pf.n_updates == 2
    assert "off the map" in caplog.text
    np.testing.assert_array_equal(pf.weights, weights_before)
    assert pf.time_s == 2.0  # the prediction stands
    assert not posterior.resampled
    assert np.all(np.isfinite(posterior.mean)) and np.all(np.isfinite(pf.weights))


def test_update_whose_likelihood_underflows_everywhere_is_skipped(caplog):
    pf = make_filter(PlaneTerrain())
    reading = 1e4  # the cloud predicts ~250 m: hundreds of sigmas away from every particle
    with caplog.at_level(logging.WARNING, logger="dualnav.companion.particle_filter"):
        posterior = pf.update_altitude(1.0, reading, np.zeros(3))
    assert pf.n_degenerate_updates == 1
    assert "far from every particle" in caplog.text
    np.testing.assert_array_equal(pf.weights, np.full(pf.n_particles, 1.0 / pf.n_particles))
    assert np.all(np.isfinite(posterior.mean))
    # the next, sensible reading is used
    posterior = pf.update_altitude(1.5, 250.0, np.zeros(3))
    assert pf.n_degenerate_updates == 1 and posterior.ess < pf.n_particles


def test_underflow_threshold_is_the_smallest_normal_double():
    assert LOG_WEIGHT_UNDERFLOW == pytest.approx(math.log(2.2250738585072014e-308))


# ----------------------------------------------------------------------------------------------
# Resampling trigger and regularisation
# ----------------------------------------------------------------------------------------------


def test_resampling_is_triggered_by_the_ess_threshold():
    pf = make_filter(PlaneTerrain(), n=5000)
    # a vague reading barely changes the weights: no resampling
    vague = pf.update_altitude(1.0, 250.0, np.zeros(3), sigma_m=500.0)
    assert vague.ess > 0.5 * pf.n_particles and not vague.resampled and pf.n_resamples == 0
    assert not np.all(pf.weights == pf.weights[0])
    # a sharp one collapses them: resampling, uniform weights afterwards
    sharp = pf.update_altitude(2.0, 250.0, np.zeros(3), sigma_m=0.5)
    assert sharp.ess < 0.5 * pf.n_particles and sharp.resampled and pf.n_resamples == 1
    np.testing.assert_array_equal(sharp.weights, np.full(5000, 1.0 / 5000))
    assert pf.posterior() is sharp


def test_threshold_zero_never_resamples():
    pf = make_filter(PlaneTerrain(), resample_threshold=0.0)
    posterior = pf.update_altitude(1.0, 250.0, np.zeros(3), sigma_m=0.5)
    assert posterior.ess < 0.1 * pf.n_particles
    assert not posterior.resampled and pf.n_resamples == 0


def test_regularisation_jitters_position_only():
    pf = make_filter(PlaneTerrain(), n=3000, resample_threshold=1.0, regularise=True)
    pf.predict(1.0, np.zeros(3))
    predicted = pf.particles  # a snapshot: the filter never writes into it
    predicted_copy = predicted.copy()
    pf.update_altitude(1.0, 250.0, np.zeros(3))  # dt = 0: no prediction, straight to the correction
    assert pf.n_resamples == 1
    np.testing.assert_array_equal(predicted, predicted_copy)
    old_rows = {tuple(row) for row in predicted[:, 3:]}
    assert all(tuple(row) in old_rows for row in pf.particles[:, 3:])  # velocities are copies
    old_positions = {tuple(row) for row in predicted[:, :3]}
    assert not any(tuple(row) in old_positions for row in pf.particles[:, :3])  # positions moved


def test_no_regularisation_keeps_resampled_positions():
    pf = make_filter(PlaneTerrain(), n=3000, resample_threshold=1.0, regularise=False)
    pf.predict(1.0, np.zeros(3))
    old_rows = {tuple(row) for row in pf.particles}
    pf.update_altitude(1.0, 250.0, np.zeros(3))
    assert all(tuple(row) in old_rows for row in pf.particles)


def test_regularisation_bandwidth():
    # h = (4/(n+2))^(1/(n+4)) N^(-1/(n+4)), n = 3
    assert regularisation_bandwidth(5000) == pytest.approx((4 / 5) ** (1 / 7) * 5000 ** (-1 / 7))
    assert regularisation_bandwidth(5000) == pytest.approx(0.28690, abs=1e-5)
    assert regularisation_bandwidth(1, dim=1) == pytest.approx((4 / 3) ** 0.2)


@pytest.mark.parametrize("scheme", ["systematic", "multinomial", "stratified"])
def test_every_scheme_runs(scheme):
    pf = make_filter(PlaneTerrain(), resampling=scheme, resample_threshold=1.0)
    posterior = pf.update_altitude(1.0, 250.0, np.zeros(3))
    assert posterior.resampled and np.all(np.isfinite(posterior.mean))


# ----------------------------------------------------------------------------------------------
# Determinism, prediction rules, snapshots
# ----------------------------------------------------------------------------------------------


def run_sequence(seed: int) -> ParticleFilter:
    pf = make_filter(PlaneTerrain(), n=2000, seed=seed)
    for k, time_s in enumerate((0.1, 0.2, 0.5, 1.5)):
        u = np.array([0.5, -0.2, 0.1 * k])
        pf.update_altitude(time_s, 250.0 + k, u)
        pf.update_velocity(time_s, np.array([0.1, 0.0, -0.1]), VELOCITY_COV, u)
    return pf


def test_same_seed_gives_bit_identical_particles():
    a, b = run_sequence(7), run_sequence(7)
    assert a.n_resamples > 0  # resampling and jitter are part of what must be reproducible
    np.testing.assert_array_equal(a.particles, b.particles)
    np.testing.assert_array_equal(a.weights, b.weights)
    np.testing.assert_array_equal(a.posterior().mean, b.posterior().mean)
    assert not np.array_equal(a.particles, run_sequence(8).particles)


def test_zero_interval_prediction_is_a_no_op():
    pf = make_filter(PlaneTerrain())
    pf.predict(1.0, np.zeros(3))
    particles = pf.particles
    state = pf.rng.bit_generator.state
    pf.predict(1.0, np.array([1.0, 1.0, 1.0]))
    assert pf.particles is particles or np.shares_memory(pf.particles, particles)
    assert pf.rng.bit_generator.state == state


def test_negative_interval_raises():
    pf = make_filter(PlaneTerrain())
    pf.predict(1.0, np.zeros(3))
    with pytest.raises(ValueError, match="before"):
        pf.predict(0.5, np.zeros(3))
    with pytest.raises(ParticleFilterError):
        pf.update_altitude(0.9, 250.0, np.zeros(3))


def test_posteriors_are_snapshots():
    pf = make_filter(PlaneTerrain())
    first = pf.update_altitude(1.0, 250.0, np.zeros(3))
    kept = first.particles.copy(), first.weights.copy(), first.mean.copy()
    pf.update_altitude(2.0, 251.0, np.array([1.0, 0.0, 0.0]))
    np.testing.assert_array_equal(first.particles, kept[0])
    np.testing.assert_array_equal(first.weights, kept[1])
    np.testing.assert_array_equal(first.mean, kept[2])
    with pytest.raises(ValueError):
        first.particles[0, 0] = 0.0
    with pytest.raises(ValueError):
        pf.weights[0] = 0.0


def test_posterior_fields():
    pf = make_filter(PlaneTerrain(), n=1000)
    posterior = pf.posterior()
    assert posterior.time_s == 0.0 and posterior.n_particles == 1000 and not posterior.resampled
    assert posterior.mean.shape == (6,) and posterior.cov.shape == (6, 6)
    assert posterior.particles.shape == (1000, 6) and posterior.weights.shape == (1000,)
    assert posterior.ess == pytest.approx(1000.0)
    np.testing.assert_allclose(posterior.mean, pf.weights @ pf.particles, rtol=1e-12)
    assert pf.posterior() is posterior
    pf.predict(0.1, np.zeros(3))
    assert pf.posterior() is not posterior and pf.posterior().time_s == 0.1


def test_posterior_from_particles_known_answer():
    particles = np.zeros((2, 6))
    particles[1, 0] = 4.0
    posterior = Posterior.from_particles(3.0, particles, np.array([1.0, 3.0]))
    assert posterior.mean[0] == pytest.approx(3.0)
    # variance of {0 w.p. 1/4, 4 w.p. 3/4} = 16 * 3/16
    assert posterior.cov[0, 0] == pytest.approx(3.0)
    assert posterior.ess == pytest.approx(1.0 / (0.25**2 + 0.75**2))
    uniform = Posterior.from_particles(0.0, particles)
    assert uniform.mean[0] == pytest.approx(2.0) and uniform.ess == pytest.approx(2.0)


def test_weighted_moments_match_numpy():
    rng = np.random.default_rng(9)
    particles = rng.normal(size=(500, 6)) * [1, 2, 3, 0.1, 0.2, 0.3] + [1e4, -5e3, -300, 5, 0, 0]
    weights = rng.random(500)
    weights /= weights.sum()
    mean, cov = weighted_mean_and_covariance(particles, weights)
    np.testing.assert_allclose(mean, np.average(particles, axis=0, weights=weights), rtol=1e-12)
    np.testing.assert_allclose(cov, np.cov(particles.T, aweights=weights, bias=True), rtol=1e-9, atol=1e-12)
    workspace = (np.empty((6, 500)), np.empty((6, 500)))
    mean_ws, cov_ws = weighted_mean_and_covariance(np.asfortranarray(particles), weights, workspace)
    np.testing.assert_allclose(cov_ws, cov, rtol=1e-12, atol=1e-14)


def test_psd_factor():
    diagonal = np.diag([4.0, 0.0, 9.0])
    np.testing.assert_array_equal(psd_factor(diagonal), np.diag([2.0, 0.0, 3.0]))
    direction = np.array([1.0, 2.0, -1.0])
    rank_one = np.outer(direction, direction)  # singular: plain Cholesky fails
    factor = psd_factor(rank_one)
    np.testing.assert_allclose(factor @ factor.T, rank_one, atol=1e-5 * np.trace(rank_one))
    with pytest.raises(ParticleFilterError):
        psd_factor(np.array([[1.0, 0.0], [0.0, -1.0]]))
    with pytest.raises(ParticleFilterError):
        psd_factor(np.array([[1.0, 2.0], [2.0, 1.0]]))  # indefinite


def test_single_particle_filter_runs():
    pf = make_filter(PlaneTerrain(), n=1)
    posterior = pf.update_altitude(1.0, 250.0, np.zeros(3))
    assert posterior.ess == 1.0 and np.all(np.isfinite(posterior.mean))


# ----------------------------------------------------------------------------------------------
# Bad settings and readings
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"n_particles": 0}, "n_particles"),
        ({"n_particles": 10.5}, "n_particles"),
        ({"prior_mean": np.zeros(5)}, "prior_mean"),
        ({"prior_std": -np.ones(6)}, "prior_std"),
        ({"sigma_alt_m": 0.0}, "sigma_alt_m"),
        ({"resample_threshold": 1.5}, "resample_threshold"),
        ({"resampling": "residual"}, "resampling"),
        ({"terrain": object()}, "terrain"),
    ],
)
def test_bad_settings_raise(settings, message):
    arguments = {
        "model": MODEL,
        "terrain": PlaneTerrain(),
        "n_particles": 100,
        "prior_mean": PRIOR_MEAN,
        "prior_std": PRIOR_STD,
        "rng": np.random.default_rng(0),
    }
    arguments.update(settings)
    with pytest.raises(ParticleFilterError, match=message):
        ParticleFilter(**arguments)


def test_bad_readings_raise():
    pf = make_filter(PlaneTerrain(), n=100)
    with pytest.raises(ParticleFilterError, match="cov"):
        pf.update_velocity(1.0, np.zeros(3), -np.eye(3), np.zeros(3))
    with pytest.raises(ParticleFilterError, match="cov"):
        pf.update_velocity(1.0, np.zeros(3), np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]), np.zeros(3))
    with pytest.raises(ParticleFilterError, match="v_ned"):
        pf.update_velocity(1.0, np.zeros(2), np.eye(3), np.zeros(3))
    with pytest.raises(ParticleFilterError, match="height_above_terrain_m"):
        pf.update_altitude(1.0, float("nan"), np.zeros(3))
    with pytest.raises(ParticleFilterError, match="sigma_m"):
        pf.update_altitude(1.0, 250.0, np.zeros(3), sigma_m=-1.0)
    with pytest.raises(ParticleFilterError, match="u_ned"):
        pf.predict(1.0, np.zeros(2))
    assert pf.time_s == 0.0 and pf.n_updates == 0  # nothing happened


@pytest.mark.parametrize("prior_std_m,max_s,shrinks", [(5.0, 1e9, True), (300.0, 1e9, False), (300.0, 0.0, True)])
def test_acquisition_cloud_is_cut_down_once_compact_or_late(prior_std_m, max_s, shrinks):
    std = np.array([prior_std_m, prior_std_m, 5.0, 0.3, 0.3, 0.3])
    pf = ParticleFilter(MODEL, PlaneTerrain(), 500, PRIOR_MEAN, std, np.random.default_rng(2), sigma_alt_m=0.5,
                        n_acquisition=4000, acquisition_radius_m=30.0, acquisition_max_s=max_s, marginalise_down=False)
    assert pf.n_particles == 4000 and pf.particles.shape == (4000, 6)
    truth_reading = float(-PRIOR_MEAN[2] - (GRADIENT_N * PRIOR_MEAN[0] + GRADIENT_E * PRIOR_MEAN[1] + TERRAIN_H0))
    for k in range(1, 40):
        posterior = pf.update_altitude(0.1 * k, truth_reading, np.zeros(3))
        pf.update_velocity(0.1 * k, PRIOR_MEAN[3:], VELOCITY_COV, np.zeros(3))
    assert pf.n_resamples >= 1
    expected = 500 if shrinks else 4000
    assert pf.n_particles == expected and pf.particles.shape == (expected, 6) and pf.weights.shape == (expected,)
    assert posterior.n_particles in (500, 4000) and np.all(np.isfinite(pf.posterior().mean))


def test_acquisition_count_below_the_target_is_refused():
    with pytest.raises(ParticleFilterError, match="n_acquisition"):
        ParticleFilter(MODEL, PlaneTerrain(), 500, PRIOR_MEAN, PRIOR_STD, np.random.default_rng(0), n_acquisition=100,
                       marginalise_down=False)


def _drift_over_flat_ground() -> float:
    """Horizontal distance (m) between the cloud's mean and the mean dead-reckoned from the prior after
    60 s of 10 Hz velocity readings over flat ground (nothing observes horizontal position)."""
    rng = np.random.default_rng(11)
    prior_mean = np.array([0.0, 0.0, -500.0, 5.0, 0.0, 0.0])
    prior_std = np.array([300.0, 300.0, 5.0, 1.0, 1.0, 1.0])
    pf = ParticleFilter(MODEL, FlatTerrain(), 2000, prior_mean, prior_std, np.random.default_rng(3),
                        resample_threshold=0.0, marginalise_down=False)
    cov = np.eye(3) * 0.01
    start = None
    for k in range(1, 601):
        posterior = pf.update_velocity(0.1 * k, prior_mean[3:] + 0.1 * rng.standard_normal(3), cov, np.zeros(3))
        if start is None:
            start = posterior.mean[:2] - posterior.mean[3:5] * 0.1
    expected = start + prior_mean[3:5] * 60.0
    return float(np.linalg.norm(posterior.mean[:2] - expected))


def test_local_velocity_update_does_not_move_the_cloud_over_flat_ground():
    # Dead reckoning with the estimated velocity (measured 9.4 m); the removed full update through the
    # sample cross-covariance (velocity_update = "ensemble") moved the whole cloud at random, 771 m.
    assert _drift_over_flat_ground() < 20.0


@pytest.mark.parametrize("regularise", [False, True])
def test_marginalised_down_matches_kalman(measurements, kalman, regularise):
    """Rao-Blackwellised down position: the same Kalman tolerances as the sampled filter."""
    posterior, pf = run_filter(measurements, seed=7, n_particles=20_000, regularise=regularise, marginalise_down=True)
    z, w = whitened_errors(posterior, *kalman)
    scale = math.sqrt(pf.n_particles)
    assert np.max(np.abs(scale * z)) < 16.0, scale * z
    assert np.max(np.abs(scale * w)) < 25.0, scale * w


def test_marginalised_down_keeps_a_cloud_over_flat_ground_unresampled():
    """Over flat ground every particle explains the altimeter equally: no resampling, no clumping;
    with sampled down positions the same readings resample the cloud again and again."""
    rng = np.random.default_rng(2)
    prior_mean = np.array([0.0, 0.0, -500.0, 5.0, 0.0, 0.0])
    prior_std = np.array([300.0, 300.0, 20.0, 1.0, 1.0, 1.0])
    counts = {}
    for marginalise in (True, False):
        pf = ParticleFilter(MODEL, FlatTerrain(), 2000, prior_mean, prior_std, np.random.default_rng(3),
                            marginalise_down=marginalise)
        for k in range(1, 301):
            t = 0.1 * k
            pf.update_altitude(t, 500.0 + 2.0 * rng.standard_normal(), np.zeros(3))
            pf.update_velocity(t, prior_mean[3:] + 0.1 * rng.standard_normal(3), np.eye(3) * 0.01, np.zeros(3))
        counts[marginalise] = pf.n_resamples
        if marginalise:
            posterior = pf.posterior()
            assert posterior.ess > 0.95 * 2000  # only the particles' down-velocity spread tells them apart
            assert 0.5 < math.sqrt(posterior.cov[2, 2]) < 2.0  # the down position is known to about a metre
    assert counts[True] == 0 and counts[False] > 3, counts
