"""``fisher-drift`` MPC: solves, keeps ``u0`` admissible and inside the drift constraint, prefers information."""

import numpy as np
import pytest

from dualnav.companion.drift import DriftConstraint
from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.mpc_fisher import FisherDriftMpc
from dualnav.companion.mpc_fisher_distance import FisherDistanceMpc
from dualnav.companion.particle_filter import Posterior
from dualnav.companion.plant_model import PlantModel
from dualnav.terrain import load_map

TARGET = np.array([11000.0, 9000.0, -1150.0])


@pytest.fixture(scope="module")
def policy(fisher_drift_factory):
    return fisher_drift_factory()


def cloud_posterior(mean, std, n=2000, seed=3):
    rng = np.random.default_rng(seed)
    return Posterior.from_particles(0.0, mean + std * rng.standard_normal((n, 6)))


def test_solution_is_admissible_and_meets_the_drift_constraint(policy):
    mean = np.array([6000.0, 5000.0, -1150.0, 3.0, 2.0, 0.0])
    posterior = cloud_posterior(mean, np.array([300.0, 300.0, 20.0, 1.0, 1.0, 1.0]))
    result = policy.step(posterior)
    assert result.success and result.mode == "mpc", result.status
    assert np.linalg.norm(result.u_ned) <= 2.0 + 1e-6
    assert policy.drift.satisfied(posterior.mean, result.u_ned)
    assert result.iterations > 0


def test_inside_the_target_set_it_applies_alpha(policy):
    mean = np.concatenate([TARGET + [5.0, 5.0, 0.0], np.zeros(3)])
    posterior = cloud_posterior(mean, np.array([5.0, 5.0, 1.0, 0.1, 0.1, 0.1]))
    result = policy.step(posterior)
    assert result.mode == "inside_target"
    np.testing.assert_allclose(result.u_ned, policy.feedback.control(posterior.mean))


def test_a_failed_solve_falls_back_to_alpha(policy, monkeypatch):
    mean = np.array([6000.0, 5000.0, -1150.0, 0.0, 0.0, 0.0])
    posterior = cloud_posterior(mean, np.array([300.0, 300.0, 20.0, 1.0, 1.0, 1.0]))

    def broken(*args, **kwargs):
        raise RuntimeError("simulated solver crash")

    monkeypatch.setattr(policy, "_solver", broken)
    result = policy.step(posterior)
    assert not result.success and result.mode == "fallback"
    np.testing.assert_allclose(result.u_ned, policy.feedback.control(posterior.mean))


def test_fisher_distance_solves_without_a_drift_constraint():
    terrain = load_map("jacksboro")
    feedback = StabilisingFeedback.from_parameters(TARGET, 0.1, 1.0, 2.0, 20.0)
    policy = FisherDistanceMpc(feedback, terrain, PlantModel(), 2.0, 0.1, np.random.default_rng(4),
                               solve_budget="wall", horizon=6, n_scenarios=8, fisher_weight=2.0, fisher_decay_s=100.0)
    assert policy.name == "fisher-distance"
    assert policy.fisher_weight_at(0.0) == pytest.approx(2.0)
    assert policy.fisher_weight_at(100.0) == pytest.approx(2.0 / np.e)
    mean = np.array([6000.0, 5000.0, -1150.0, 0.0, 0.0, 0.0])
    result = policy.step(cloud_posterior(mean, np.array([300.0, 300.0, 20.0, 1.0, 1.0, 1.0])))
    assert result.success and result.mode == "mpc", result.status
    assert np.linalg.norm(result.u_ned) <= 2.0 + 1e-6
    # Far from the target the distance term dominates: it accelerates towards it.
    direction = (TARGET - mean[:3]) / np.linalg.norm(TARGET - mean[:3])
    assert result.u_ned @ direction > 0.5


def test_scenario_horizontal_criterion_matches_the_matrix_recursion():
    from dualnav.companion.scenario_mpc import scenario_horizontal_criterion

    j = np.array([[2e-4, 3e-5], [3e-5, 1e-4]])
    m = np.array([[0.02, -0.004], [-0.004, 0.01]])
    q, k = 5.0, 1.25
    a, b, c, trace = scenario_horizontal_criterion(j[0, 0], j[0, 1], j[1, 1], q, k, m[0, 0], m[0, 1], m[1, 1])
    expected = np.linalg.inv(np.linalg.inv(j) + q * np.eye(2)) + k * m
    assert np.allclose([a, b, c], [expected[0, 0], expected[0, 1], expected[1, 1]], rtol=1e-12)
    assert trace == pytest.approx(np.trace(np.linalg.inv(expected)), rel=1e-12)


def test_scenario_position_criterion_matches_the_matrix_recursion():
    from dualnav.companion.scenario_mpc import scenario_position_criterion

    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 3))
    j = a @ a.T + 1e-3 * np.eye(3)
    m = np.array([[0.02, -0.004], [-0.004, 0.01]])
    slope = np.array([0.03, -0.02])
    q, k = 5.0, 1.25
    *entries, trace = scenario_position_criterion(j[0, 0], j[0, 1], j[0, 2], j[1, 1], j[1, 2], j[2, 2], q, k,
                                                  slope[0], slope[1], m[0, 0], m[0, 1], m[1, 1])
    h_bar = np.block([[m, slope[:, None]], [slope[None, :], np.ones((1, 1))]])
    expected = np.linalg.inv(np.linalg.inv(j) + q * np.eye(3)) + k * h_bar
    assert np.allclose(entries, expected[np.triu_indices(3)], rtol=1e-12)
    assert trace == pytest.approx(np.trace(np.linalg.inv(expected)[:2, :2]), rel=1e-12)


def test_scenario_position_criterion_gives_a_constant_slope_no_horizontal_information():
    """With the height unknown, a constant slope (``M = m mᵀ``) tells only ``d + ∇h·p``: the horizontal bound
    is the prior's grown by ``q``, while the horizontal-only recursion credits the slope."""
    from dualnav.companion.scenario_mpc import scenario_horizontal_criterion, scenario_position_criterion

    slope = np.array([0.05, 0.02])
    m = np.outer(slope, slope) + 1e-12 * np.eye(2)
    j_h = 1.0 / 300.0**2
    q, k = 1.0, 1e4
    *_, with_height = scenario_position_criterion(j_h, 0.0, 0.0, j_h, 0.0, 1e-9, q, k, slope[0], slope[1],
                                                  m[0, 0], m[0, 1], m[1, 1])
    *_, horizontal = scenario_horizontal_criterion(j_h, 0.0, j_h, q, k, m[0, 0], m[0, 1], m[1, 1])
    assert with_height == pytest.approx(2 * (300.0**2 + q), rel=1e-3)
    assert horizontal < 0.6 * with_height


def test_criterion_average_solves_and_respects_the_drift_constraint():
    terrain = load_map("jacksboro")
    feedback = StabilisingFeedback.from_parameters(TARGET, 0.1, 1.0, 2.0, 20.0)
    drift = DriftConstraint.from_parameters(TARGET, 0.1, 1.0, 2.0, 20.0, None, 0.2, 0.3, 1.0, 0.1, 50,
                                            np.random.default_rng(1))
    policy = FisherDriftMpc(feedback, drift, terrain, PlantModel(), 2.0, 0.1, np.random.default_rng(2),
                            solve_budget="wall", horizon=6, n_scenarios=8, information_average="criterion")
    mean = np.array([6000.0, 5000.0, -1150.0, 0.0, 0.0, 0.0])
    posterior = cloud_posterior(mean, np.array([200.0, 200.0, 5.0, 0.5, 0.5, 0.5]))
    result = policy.step(posterior)
    assert result.success, result.status
    assert np.linalg.norm(result.u_ned) <= 2.0 + 1e-6
    assert drift.satisfied(posterior.mean, result.u_ned)
    with pytest.raises(ValueError, match="information_average"):
        FisherDriftMpc(feedback, drift, terrain, PlantModel(), 2.0, 0.1, np.random.default_rng(2),
                       solve_budget="wall", horizon=3, n_scenarios=2, information_average="median")


def wavy_surface(north, east):
    """A smooth surface of 8-10 km wavelengths (relief ±90 m, slopes up to ~0.05)."""
    return (300.0 + 60.0 * np.sin(2 * np.pi * north / 10000.0) * np.cos(2 * np.pi * east / 8000.0)
            + 30.0 * np.sin(2 * np.pi * (north + east) / 9000.0))


def sampled_map(spacing):
    from dualnav.terrain import TerrainMap

    axis = np.arange(0.0, 20000.0 + spacing / 2, spacing)
    return TerrainMap(axis, axis, wavy_surface(axis[:, None], axis[None, :]), name=f"wavy {spacing:g} m")


@pytest.mark.parametrize("average, tolerance", [("criterion-horizontal", 1e-3), ("criterion", 5e-3)])
def test_the_same_surface_on_a_50_m_and_a_1_km_grid_gives_the_same_plan(average, tolerance):
    """The field is built on its own lattices from the map's spline, so the DEM's spacing only enters through
    the spline's own error: on 1 km cells the slope errs by up to (kh)³/24 ≈ 2 % (k = 2π/8 km) pointwise, and
    the Gaussian (b ≥ 300 m here) averages that oscillating error down to ~0.1 % (measured); the plans from
    the same scenarios must then agree to ~0.1 % of U_max, and both solve well inside the iteration limit.
    (The field on the DEM's own grid, before: |Δu0| = 6.8e-3 m/s², 15 and 21 iterations.) The default
    criterion, with the height, sees the slopes' covariance ``M - m mᵀ``, a difference that amplifies the
    spline's error: its plans agree to 0.34 % of U_max (measured), within 0.5 %."""
    fine, coarse = sampled_map(50.0), sampled_map(1000.0)
    target = np.array([16000.0, 12000.0, -700.0])
    feedback = StabilisingFeedback.from_parameters(target, 0.1, 1.0, 2.0, 20.0)
    mean = np.array([6000.0, 5000.0, -700.0, 2.0, 1.0, 0.0])
    posterior = cloud_posterior(mean, np.array([300.0, 300.0, 10.0, 0.5, 0.5, 0.2]), seed=5)
    results = []
    for terrain in (fine, coarse):
        drift = DriftConstraint.from_parameters(target, 0.1, 1.0, 2.0, 20.0, None, 0.2, 0.3, 1.0, 0.1, 50,
                                                np.random.default_rng(1))
        policy = FisherDriftMpc(feedback, drift, terrain, PlantModel(), 2.0, 0.1, np.random.default_rng(2),
                                solve_budget="wall", horizon=8, n_scenarios=10, information_average=average,
                                w_eco=0.1)  # measured with w_eco = 0.1 (the constructor's default then)
        result = policy.step(posterior)
        assert result.success and result.mode == "mpc", (terrain.name, result.status)
        assert 0 < result.iterations <= 50, (terrain.name, result.iterations)
        assert np.linalg.norm(result.u_ned) <= 2.0 + 1e-6 and drift.satisfied(posterior.mean, result.u_ned)
        results.append((result, policy._field.values(np.array([6000.0]), np.array([5000.0]))))
    (a, field_a), (b, field_b) = results
    assert np.abs(field_a - field_b).max() <= 0.01 * np.abs(field_a).max()  # the two fields: the spline's error
    assert np.linalg.norm(a.u_ned - b.u_ned) <= tolerance * 2.0, (a.u_ned, b.u_ned)


def rough_to_the_east(north, east):
    """Flat ground at 300 m west of ``east = 4500`` and hills of ±40 m (700 m wavelength) east of it, joined by
    a logistic step 60 m wide (the map stays smooth)."""
    weight = 1.0 / (1.0 + np.exp(-(east - 4500.0) / 60.0))
    return 300.0 + weight * 40.0 * np.sin(2 * np.pi * north / 700.0) * np.sin(2 * np.pi * east / 700.0)


def test_fisher_drift_steers_towards_the_informative_side_and_mirrors_with_the_map():
    """The dual effect as a known answer: the target is due north over flat ground, the cloud (σ = 300 m)
    straddles the edge of a rough patch 500 m to one side. α(x̂) flies straight north; fisher-drift, which
    maximises the Fisher information subject to the drift constraint, must add a sideways component towards
    the rough side, of the opposite sign on the mirrored map (the cloud mirrored too, so the same scenarios),
    and none on a flat map. Measured: +0.212, -0.215 and -0.008 m/s² east, with about 1.2 m/s² north."""
    from dualnav.terrain import TerrainMap

    axis = np.arange(0.0, 20000.0 + 25.0, 50.0)
    north, east = np.meshgrid(axis, axis, indexing="ij")
    maps = {"east": rough_to_the_east(north, east), "west": rough_to_the_east(north, 8000.0 - east),
            "flat": np.full_like(north, 300.0)}
    target = np.array([16000.0, 4000.0, -700.0])
    mean = np.array([3000.0, 4000.0, -700.0, 0.0, 0.0, 0.0])
    cloud = mean + np.array([300.0, 300.0, 10.0, 0.3, 0.3, 0.1]) * np.random.default_rng(5).standard_normal((2000, 6))
    mirrored = cloud.copy()
    mirrored[:, 1] = 8000.0 - mirrored[:, 1]
    mirrored[:, 4] *= -1.0
    u = {}
    for side, elevation in maps.items():
        feedback = StabilisingFeedback.from_parameters(target, 0.1, 1.0, 2.0, 20.0)
        drift = DriftConstraint.from_parameters(target, 0.1, 1.0, 2.0, 20.0, None, 0.2, 0.3, 1.0, 0.1, 50,
                                                np.random.default_rng(1))
        policy = FisherDriftMpc(feedback, drift, TerrainMap(axis, axis, elevation, name=side), PlantModel(), 2.0,
                                0.1, np.random.default_rng(2), solve_budget="wall", horizon=8, n_scenarios=10)
        posterior = Posterior.from_particles(0.0, mirrored if side == "west" else cloud)
        result = policy.step(posterior)
        assert result.success and result.mode == "mpc", (side, result.status)
        assert drift.satisfied(posterior.mean, result.u_ned)
        assert abs(feedback.control(posterior.mean)[1]) < 0.01  # α: straight north (the cloud mean is 2 m off)
        u[side] = result.u_ned
    assert u["east"][1] > 0.1 and u["west"][1] < -0.1  # towards the hills: over 5 % of U_max sideways
    assert abs(u["east"][1] + u["west"][1]) < 0.02  # the mirror image
    assert abs(u["flat"][1]) < 0.03  # nothing to seek on flat ground
    assert all(v[0] > 0.5 for v in u.values())  # and still on the way north


def test_the_covariance_form_of_the_scenario_recursions_matches_the_information_form():
    from dualnav.companion.scenario_mpc import (scenario_horizontal_covariance_step, scenario_horizontal_criterion,
                                                scenario_position_covariance_step, scenario_position_criterion)

    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 3))
    p = a @ a.T * 1e4 + np.eye(3)
    j = np.linalg.inv(p)
    q, k = 5.0, 1.25
    moments = (0.03, -0.02, 0.02, -0.004, 0.01)
    *p_next, trace = scenario_position_covariance_step(*p[np.triu_indices(3)], q, k, *moments)
    *j_next, trace_j = scenario_position_criterion(*j[np.triu_indices(3)], q, k, *moments)
    j_matrix = np.zeros((3, 3))
    j_matrix[np.triu_indices(3)] = j_next
    j_matrix = j_matrix + np.triu(j_matrix, 1).T
    assert np.allclose(p_next, np.linalg.inv(j_matrix)[np.triu_indices(3)], rtol=1e-9)
    assert trace == pytest.approx(trace_j, rel=1e-9)
    *_, trace_h = scenario_horizontal_covariance_step(p[0, 0], p[0, 1], p[1, 1], q, k, *moments[2:])
    jh = np.linalg.inv(p[:2, :2])
    *_, trace_hj = scenario_horizontal_criterion(jh[0, 0], jh[0, 1], jh[1, 1], q, k, *moments[2:])
    assert trace_h == pytest.approx(trace_hj, rel=1e-9)


def test_free_states_and_the_control_response_give_the_scenarios_recursion(policy):
    rng = np.random.default_rng(2)
    T, S = policy.horizon, policy.n_scenarios
    x0, noise, u = rng.normal(size=(6, S)), rng.normal(size=(6, S * T)), rng.normal(size=(3, T))
    free = policy.free_states(x0, noise).reshape(6, S, T)
    common = (policy.control_response() @ u.ravel(order="F")).reshape(T, 6).T
    x = x0
    for i in range(T):
        x = policy.A @ x + (policy.B @ u[:, i])[:, None] + noise[:, i * S:(i + 1) * S]
        np.testing.assert_allclose(free[:, :, i] + common[:, i:i + 1], x, rtol=1e-12, atol=1e-9)

