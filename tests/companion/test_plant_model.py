"""Plant model: exact ZOH discretisation, its c -> 0 limit, and the process-noise scaling."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from dualnav.companion.plant_model import PlantModel, PlantModelError, discretise, height_above_terrain


def zoh_by_matrix_exponential(damping_c: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Reference ZOH: ``expm([[F, G], [0, 0]] dt) = [[A, B], [0, I]]`` for ``X' = F X + G u``."""
    continuous = np.zeros((9, 9))
    continuous[:3, 3:6] = np.eye(3)  # p' = v
    continuous[3:6, 3:6] = -damping_c * np.eye(3)  # v' = -c v ...
    continuous[3:6, 6:9] = np.eye(3)  # ... + u
    augmented = expm(continuous * dt_s)
    return augmented[:6, :6], augmented[:6, 6:]


@pytest.mark.parametrize(
    ("damping_c", "dt_s"),
    [
        (0.1, 1.0),  # the mission default
        (0.1, 0.1),  # one sensor period at 10 Hz
        (0.1, 3.7),  # several lost packets
        (2.0, 0.5),
        (1e-3, 2.0),  # c dt below the series threshold
        (0.0099, 1.0),  # just below the threshold
        (0.0101, 1.0),  # just above it
        (5.0, 10.0),  # a strongly damped, long interval
    ],
)
def test_discretise_matches_matrix_exponential(damping_c, dt_s):
    transition, control = discretise(damping_c, dt_s)
    transition_ref, control_ref = zoh_by_matrix_exponential(damping_c, dt_s)
    assert transition.shape == (6, 6) and control.shape == (6, 3)
    np.testing.assert_allclose(transition, transition_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(control, control_ref, rtol=1e-12, atol=1e-14)


def test_discretise_closed_form_coefficients():
    # a = exp(-c dt), d_u = (1 - a)/c, position gain (dt - d_u)/c, at c = 0.1, dt = 1.
    transition, control = discretise(0.1, 1.0)
    a = np.exp(-0.1)
    d_u = (1.0 - a) / 0.1
    assert transition[3, 3] == pytest.approx(a, rel=1e-15)
    assert transition[0, 3] == pytest.approx(d_u, rel=1e-14)
    assert control[3, 0] == pytest.approx(d_u, rel=1e-14)
    assert control[0, 0] == pytest.approx((1.0 - d_u) / 0.1, rel=1e-12)
    # no coupling between axes
    assert transition[0, 4] == 0.0 and control[0, 1] == 0.0 and control[4, 0] == 0.0


def test_zero_damping_is_the_double_integrator():
    dt = 0.7
    transition, control = discretise(0.0, dt)
    expected_a = np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
    expected_b = np.vstack([0.5 * dt**2 * np.eye(3), dt * np.eye(3)])
    np.testing.assert_array_equal(transition, expected_a)
    np.testing.assert_allclose(control, expected_b, rtol=1e-15)


def test_small_damping_tends_to_the_double_integrator():
    dt = 2.0
    limit_a, limit_b = discretise(0.0, dt)
    for c in (1e-6, 1e-9, 1e-12):
        transition, control = discretise(c, dt)
        # first-order in c: |A - A0| ~ c dt², |B - B0| ~ c dt³/6
        np.testing.assert_allclose(transition, limit_a, atol=2 * c * dt**2)
        np.testing.assert_allclose(control, limit_b, atol=2 * c * dt**3)
        assert np.all(np.isfinite(transition)) and np.all(np.isfinite(control))


def test_transitions_compose_over_split_intervals():
    # A(t1 + t2) = A(t2) A(t1) and, for a held u, B(t1 + t2) = A(t2) B(t1) + B(t2).
    t1, t2 = 0.3, 1.1
    a1, b1 = discretise(0.1, t1)
    a2, b2 = discretise(0.1, t2)
    a12, b12 = discretise(0.1, t1 + t2)
    np.testing.assert_allclose(a12, a2 @ a1, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(b12, a2 @ b1 + b2, rtol=1e-13, atol=1e-15)


def test_zero_interval_is_identity():
    transition, control = discretise(0.1, 0.0)
    np.testing.assert_array_equal(transition, np.eye(6))
    np.testing.assert_array_equal(control, np.zeros((6, 3)))


@pytest.mark.parametrize(("damping_c", "dt_s"), [(-0.1, 1.0), (0.1, -1.0), (np.nan, 1.0), (0.1, np.inf)])
def test_discretise_rejects_bad_values(damping_c, dt_s):
    with pytest.raises(PlantModelError):
        discretise(damping_c, dt_s)


def test_process_noise_scales_linearly_with_the_interval():
    model = PlantModel(control_period_s=1.0, sigma_p=1.0, sigma_v=0.1)
    q1 = model.process_noise_cov(1.0)
    np.testing.assert_allclose(q1, np.diag([1.0, 1.0, 1.0, 0.01, 0.01, 0.01]), rtol=1e-15)
    np.testing.assert_allclose(model.process_noise_cov(0.1), 0.1 * q1, rtol=1e-15)
    # a lost packet: predicting over 2 Δ adds the noise of 2 periods
    np.testing.assert_allclose(model.process_noise_cov(2.0), 2.0 * q1, rtol=1e-15)
    np.testing.assert_array_equal(model.process_noise_cov(0.0), np.zeros((6, 6)))


def test_process_noise_is_per_control_period():
    model = PlantModel(control_period_s=0.5, sigma_p=2.0, sigma_v=0.3)
    np.testing.assert_allclose(
        np.diag(model.process_noise_cov(0.5)), [4.0, 4.0, 4.0, 0.09, 0.09, 0.09], rtol=1e-15
    )
    np.testing.assert_allclose(np.diag(model.process_noise_cov(1.0)), [8.0] * 3 + [0.18] * 3, rtol=1e-15)


def test_predict_mean_single_and_batch():
    model = PlantModel()
    transition, control = model.transition(0.4)
    x = np.array([10.0, -20.0, -300.0, 1.0, 2.0, -0.5])
    u = np.array([0.5, -1.0, 0.2])
    np.testing.assert_allclose(model.predict_mean(x, u, 0.4), transition @ x + control @ u, rtol=1e-15)
    batch = np.stack([x, 2 * x, -x])
    out = model.predict_mean(batch, u, 0.4)
    assert out.shape == (3, 6)
    np.testing.assert_allclose(out[1], transition @ (2 * x) + control @ u, rtol=1e-15)


def test_predict_mean_hover_with_zero_velocity_stays_put():
    x = np.array([1.0, 2.0, -3.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(PlantModel().predict_mean(x, np.zeros(3), 5.0), x)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"damping_c": -0.1},
        {"control_period_s": 0.0},
        {"u_max": -2.0},
        {"sigma_p": -1.0},
        {"sigma_v": float("nan")},
        {"damping_c": "0.1"},
    ],
)
def test_plant_model_rejects_bad_parameters(kwargs):
    with pytest.raises(PlantModelError, match=next(iter(kwargs))):
        PlantModel(**kwargs)


def test_predict_mean_rejects_bad_shapes():
    with pytest.raises(PlantModelError, match="x"):
        PlantModel().predict_mean(np.zeros(5), np.zeros(3), 1.0)
    with pytest.raises(PlantModelError, match="u"):
        PlantModel().predict_mean(np.zeros(6), np.zeros(2), 1.0)


class _Plane:
    def elevation(self, north, east):
        north = np.asarray(north)
        east = np.asarray(east)
        return np.where(east < 100.0, 200.0 + 0.1 * north, np.nan)


def test_height_above_terrain():
    states = np.array([[10.0, 0.0, -500.0, 0, 0, 0], [0.0, 200.0, -500.0, 0, 0, 0]])
    height = height_above_terrain(states, _Plane())
    assert height[0] == pytest.approx(500.0 - 201.0)
    assert np.isnan(height[1])
