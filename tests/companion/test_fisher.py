"""Tests of companion.fisher: the information recursion against a Kalman filter, scenario averaging,
flat and rough terrain against the rough floor (docs/design.md, 'Fisher information'), g_fish kinds, CasADi
twins, PCRB."""

import casadi
import numpy as np
import pytest

from dualnav.companion.fisher import (G_FISH_KINDS, FisherError, casadi_expected_measurement_information,
                                       casadi_g_fish, casadi_information_step, expected_measurement_information, g_fish,
                                       information_recursion, information_step, initial_information,
                                       measurement_jacobian, pcrb_along_trajectory)
from dualnav.companion.plant_model import PlantModel, discretise

SIGMA_ALT = 2.0
SIGMA_VEL = 0.1
SIGMA_P = PlantModel().sigma_p


@pytest.fixture(scope="module")
def model():
    transition, _ = discretise(0.1, 1.0)
    process_cov = PlantModel().process_noise_cov(1.0)
    measurement_cov = np.diag([SIGMA_ALT**2, SIGMA_VEL**2, SIGMA_VEL**2, SIGMA_VEL**2])
    prior_cov = np.diag([300.0**2, 300.0**2, 20.0**2, 1.0, 1.0, 1.0])
    return transition, process_cov, measurement_cov, prior_cov


def test_measurement_jacobian_layout():
    jacobian = measurement_jacobian(np.array([0.3, -0.1]), np.array([0.2, 0.5]))
    assert jacobian.shape == (2, 4, 6)
    np.testing.assert_array_equal(jacobian[0, 0], [-0.3, -0.2, -1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(jacobian[1, 0], [0.1, -0.5, -1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(jacobian[1, 1:], np.hstack([np.zeros((3, 3)), np.eye(3)]))


def test_recursion_equals_kalman_filter_on_a_plane(model):
    """Constant H (plane terrain): J_k^-1 is the Kalman filter's posterior covariance P_k."""
    transition, process_cov, measurement_cov, prior_cov = model
    grad_n, grad_e = 0.12, -0.07
    jacobian = measurement_jacobian(grad_n, grad_e)
    info = expected_measurement_information([grad_n], [grad_e], measurement_cov)
    informations = information_recursion(initial_information(prior_cov), transition, process_cov, [info] * 25)
    covariance = prior_cov.copy()
    for information in informations:
        predicted = transition @ covariance @ transition.T + process_cov
        innovation_cov = jacobian @ predicted @ jacobian.T + measurement_cov
        gain = np.linalg.solve(innovation_cov, jacobian @ predicted).T
        covariance = (np.eye(6) - gain @ jacobian) @ predicted
        covariance = 0.5 * (covariance + covariance.T)
        bound = np.linalg.inv(information)
        assert np.max(np.abs(bound - covariance)) <= 1e-8 * np.max(np.abs(covariance))


def test_scenario_average_is_mean_of_outer_products_not_of_gradients(model):
    measurement_cov = model[2]
    r_inv = np.linalg.inv(measurement_cov)
    grads_n, grads_e = np.array([0.3, -0.3]), np.array([0.1, 0.2])
    jacobians = measurement_jacobian(grads_n, grads_e)
    expected = 0.5 * (jacobians[0].T @ r_inv @ jacobians[0] + jacobians[1].T @ r_inv @ jacobians[1])
    averaged = expected_measurement_information(grads_n, grads_e, measurement_cov)
    np.testing.assert_allclose(averaged, expected, rtol=1e-13, atol=1e-14)
    mean_jacobian = measurement_jacobian(grads_n.mean(), grads_e.mean())
    of_mean_gradient = mean_jacobian.T @ r_inv @ mean_jacobian
    # the north-north entry: mean of g² (0.09) / σ² against (mean g)² = 0 / σ²
    assert averaged[0, 0] == pytest.approx(0.09 / SIGMA_ALT**2, rel=1e-12)
    assert of_mean_gradient[0, 0] == 0.0
    assert np.max(np.abs(averaged - of_mean_gradient)) > 1e-3


def test_expected_information_rejects_off_map_gradients(model):
    with pytest.raises(FisherError, match="grad_n"):
        expected_measurement_information([np.nan], [0.0], model[2])


def test_flat_terrain_gives_no_horizontal_information(model):
    """Zero gradient: tr([J^-1]_ne) grows each step by the horizontal process noise 2σ_p² (plus a
    little from the velocity uncertainty, measured 2.018 at steady state)."""
    transition, process_cov, measurement_cov, prior_cov = model
    flat = expected_measurement_information([0.0], [0.0], measurement_cov)
    assert np.all(flat[:2, :] == 0.0)
    informations = information_recursion(initial_information(prior_cov), transition, process_cov, [flat] * 40)
    costs = np.array([g_fish(information) for information in informations])
    increments = np.diff(np.concatenate([[2 * 300.0**2], costs]))
    assert np.all(increments >= 2 * SIGMA_P**2)
    assert np.all(increments <= 1.03 * 2 * SIGMA_P**2)


@pytest.mark.parametrize("slope", [0.05, 0.1, 0.3])
def test_rough_terrain_reaches_the_design_floor(model, slope):
    """Slopes of magnitude g in the four directions (scenario average): the A-optimal cost falls
    from the prior to the floor; the per-axis std settles at (2 σp² σalt² / g²)^(1/4) (measured
    ratio 0.976-0.998 for g = 0.3-0.05)."""
    transition, process_cov, measurement_cov, prior_cov = model
    rough = expected_measurement_information([slope, -slope, 0.0, 0.0], [0.0, 0.0, slope, -slope], measurement_cov)
    informations = information_recursion(initial_information(prior_cov), transition, process_cov, [rough] * 300)
    costs = np.array([g_fish(information) for information in informations])
    assert np.all(np.diff(costs[:50]) < 0.0)
    floor_std = (2 * SIGMA_P**2 * SIGMA_ALT**2 / slope**2) ** 0.25
    steady = np.linalg.inv(informations[-1])
    for axis in (0, 1):
        assert 0.5 <= np.sqrt(steady[axis, axis]) / floor_std <= 2.0
        assert np.sqrt(steady[axis, axis]) / floor_std == pytest.approx(1.0, abs=0.05)


def test_constant_gradient_along_one_axis_matches_the_floor_only_with_sign_changes(model):
    """A constant plane gradient g along north: the altimeter sees only d + g n, so north is
    confounded with height and stays near σ_d/g (measured 167 m for g = 0.1) instead of the floor;
    with the sign of the gradient varying (scenarios ±g) north settles at (σp² σalt² / g²)^(1/4)
    (measured ratio 0.99), i.e. within a factor 2^(1/4) of the rough-floor formula (2 σp² σalt² / g²)^(1/4)."""
    transition, process_cov, measurement_cov, prior_cov = model
    slope = 0.1
    design_floor = (2 * SIGMA_P**2 * SIGMA_ALT**2 / slope**2) ** 0.25
    plane = expected_measurement_information([slope], [0.0], measurement_cov)
    signed = expected_measurement_information([slope, -slope], [0.0, 0.0], measurement_cov)
    j0 = initial_information(prior_cov)
    plane_std = np.sqrt(np.linalg.inv(information_recursion(j0, transition, process_cov, [plane] * 200)[-1])[0, 0])
    signed_std = np.sqrt(np.linalg.inv(information_recursion(j0, transition, process_cov, [signed] * 200)[-1])[0, 0])
    assert plane_std > 10 * design_floor
    assert 0.5 <= signed_std / design_floor <= 2.0
    assert signed_std == pytest.approx((SIGMA_P**2 * SIGMA_ALT**2 / slope**2) ** 0.25, rel=0.03)


def test_g_fish_kinds_on_a_known_matrix():
    information = np.diag([4.0, 0.25, 1.0, 2.0, 5.0, 10.0])
    information[0, 1] = information[1, 0] = 0.5  # [[4, .5], [.5, .25]]: det 0.75, inverse trace 4.25/0.75
    assert G_FISH_KINDS == ("A", "D", "T")
    assert g_fish(information) == pytest.approx(4.25 / 0.75, rel=1e-12)
    assert g_fish(information, "A") == pytest.approx(4.25 / 0.75, rel=1e-12)
    assert g_fish(information, "D") == pytest.approx(-np.log(0.75 * 1.0 * 2.0 * 5.0 * 10.0), rel=1e-12)
    assert g_fish(information, "T") == pytest.approx(-(4.0 + 0.25 + 1.0 + 2.0 + 5.0 + 10.0), rel=1e-12)
    with pytest.raises(FisherError, match="kind"):
        g_fish(information, "E")


def test_information_step_handles_singular_process_noise(model):
    transition, _, measurement_cov, prior_cov = model
    singular_q = np.diag([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    info = expected_measurement_information([0.2], [0.1], measurement_cov)
    j1 = information_step(initial_information(prior_cov), transition, singular_q, info)
    predicted = transition @ prior_cov @ transition.T + singular_q
    np.testing.assert_allclose(j1, np.linalg.inv(predicted) + info, rtol=1e-10, atol=1e-12)


def test_initial_information_regularises_a_degenerate_cloud():
    covariance = np.diag([100.0, 50.0, 4.0, 0.0, 0.0, 0.0])
    information = initial_information(covariance, floor=1e-6)
    np.testing.assert_allclose(np.diag(information), [0.01, 0.02, 0.25, 1e4, 1e4, 1e4], rtol=1e-12)
    with pytest.raises(FisherError, match="covariance"):
        initial_information(np.diag([1.0, 1.0, 1.0, 1.0, 1.0, -1.0]))


@pytest.mark.parametrize("symbol", [casadi.SX, casadi.MX])
def test_casadi_twins_agree_with_numpy(model, symbol):
    transition, process_cov, measurement_cov, prior_cov = model
    rng = np.random.default_rng(7)
    grads = rng.normal(scale=0.2, size=(3, 2))
    factor = rng.normal(size=(6, 6))
    j_value = initial_information(prior_cov) + 0.1 * factor @ factor.T
    j_sym = symbol.sym("J", 6, 6)
    g_sym = symbol.sym("g", 3, 2)
    info_sym = casadi_expected_measurement_information([(g_sym[s, 0], g_sym[s, 1]) for s in range(3)], measurement_cov)
    step_sym = casadi_information_step(j_sym, transition, process_cov, info_sym)
    outputs = [info_sym, step_sym] + [casadi_g_fish(step_sym, kind) for kind in G_FISH_KINDS]
    function = casadi.Function("fisher", [j_sym, g_sym], outputs)
    values = [np.array(value) for value in function(j_value, grads)]
    info = expected_measurement_information(grads[:, 0], grads[:, 1], measurement_cov)
    step = information_step(j_value, transition, process_cov, info)
    np.testing.assert_allclose(values[0], info, rtol=0, atol=1e-9)
    np.testing.assert_allclose(values[1], step, rtol=1e-9, atol=1e-9)
    for value, kind in zip(values[2:], G_FISH_KINDS):
        assert value.item() == pytest.approx(g_fish(step, kind), rel=1e-9, abs=1e-9)


def test_casadi_twin_with_terrain_gradients():
    """Gradients taken symbolically from the terrain's CasADi function feed the twin."""
    from dualnav.terrain import load_map

    terrain = load_map("jacksboro")
    n0, n1, e0, e1 = terrain.extent
    point = np.array([(n0 + n1) / 2, (e0 + e1) / 2])
    north, east = casadi.MX.sym("n"), casadi.MX.sym("e")
    height = terrain.casadi_function()(north, east)
    gradient = casadi.gradient(height, casadi.vertcat(north, east))
    measurement_cov = np.diag([SIGMA_ALT**2, SIGMA_VEL**2, SIGMA_VEL**2, SIGMA_VEL**2])
    info_sym = casadi_expected_measurement_information([(gradient[0], gradient[1])], measurement_cov)
    value = np.array(casadi.Function("info", [north, east], [info_sym])(*point))
    _, grad_n, grad_e = terrain.elevation_and_gradient(point[0], point[1])
    np.testing.assert_allclose(value, expected_measurement_information([grad_n], [grad_e], measurement_cov), atol=1e-9)


def test_pcrb_on_a_real_map_is_finite_positive_and_falls(model):
    from dualnav.terrain import load_map

    transition, process_cov, measurement_cov, prior_cov = model
    terrain = load_map("jacksboro")
    n0, n1, e0, e1 = terrain.extent
    steps = 30
    velocity = np.array([10.0, 8.0, 0.0])
    start = np.array([n0 + 0.3 * (n1 - n0), e0 + 0.3 * (e1 - e0), -1500.0])
    positions = start + np.outer(np.arange(steps), velocity)
    states = np.hstack([positions, np.tile(velocity, (steps, 1))])
    bound = pcrb_along_trajectory(states, terrain, transition, process_cov, measurement_cov,
                                  initial_information(prior_cov))
    assert bound.shape == (steps,)
    assert np.all(np.isfinite(bound)) and np.all(bound > 0.0)
    assert bound[0] == pytest.approx(300.0 * np.sqrt(2.0), rel=1e-9)
    assert bound[-1] < 0.5 * bound[0]


def test_pcrb_rejects_a_trajectory_off_the_map(model):
    from dualnav.terrain import load_map

    transition, process_cov, measurement_cov, prior_cov = model
    terrain = load_map("jacksboro")
    n0, n1, e0, e1 = terrain.extent
    states = np.zeros((2, 6))
    states[:, 0] = [n0 + 10.0, n1 + 1000.0]
    states[:, 1] = e0 + 10.0
    with pytest.raises(FisherError, match="row 1"):
        pcrb_along_trajectory(states, terrain, transition, process_cov, measurement_cov, initial_information(prior_cov))
