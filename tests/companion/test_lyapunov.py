"""Stabilising feedback α, Lyapunov function s and target set C (docs/design.md, 'Lyapunov function')."""

import numpy as np
import pytest

from dualnav.companion.lyapunov import StabilisingFeedback, alpha_control, lyapunov_s, saturate, stopping_point_error
from dualnav.companion.plant_model import discretise

C, DT, UMAX, R = 0.1, 1.0, 2.0, 20.0
TARGET = np.array([7000.0, 4000.0, -600.0])


@pytest.fixture
def feedback():
    return StabilisingFeedback.from_parameters(TARGET, C, DT, UMAX, R)


def random_states(rng, n, spread=5000.0):
    x = np.zeros((n, 6))
    x[:, :3] = TARGET + rng.uniform(-spread, spread, size=(n, 3))
    x[:, 3:] = rng.uniform(-20, 20, size=(n, 3))
    return x


def test_known_constants(feedback):
    a = np.exp(-0.1)
    d_u = (1 - a) / 0.1
    assert feedback.b_z == pytest.approx(10.0)
    assert feedback.kappa_s == pytest.approx(5.0)
    assert feedback.rho == pytest.approx(1 - 5.0 * d_u / 10.0)
    assert feedback.target_radius_m == pytest.approx(max(R, feedback.rho * R / (1 - a)))


def test_saturate():
    y = np.array([[3.0, 4.0, 0.0], [0.3, 0.4, 0.0], [0.0, 0.0, 0.0]])
    out = saturate(y, 1.0)
    np.testing.assert_allclose(out[0], [0.6, 0.8, 0.0])
    np.testing.assert_allclose(out[1], y[1])
    np.testing.assert_allclose(out[2], 0.0)


def test_alpha_is_admissible(feedback):
    rng = np.random.default_rng(0)
    u = alpha_control(random_states(rng, 2000), TARGET, C, DT, R)
    assert np.all(np.linalg.norm(u, axis=1) <= UMAX + 1e-12)


def test_stopping_point_is_an_integrator(feedback):
    """z+ = z + b_z u exactly under the ZOH plant without noise."""
    A, B = discretise(C, DT)
    rng = np.random.default_rng(1)
    x = random_states(rng, 100)
    u = rng.uniform(-2, 2, size=(100, 3))
    x_next = x @ A.T + u @ B.T
    np.testing.assert_allclose(stopping_point_error(x_next, TARGET, C),
                               stopping_point_error(x, TARGET, C) + feedback.b_z * u, atol=1e-9)


def test_alpha_decreases_s_outside_target_set(feedback):
    """Noise-free: s(f(x, α(x))) <= s(x) - ρ r whenever ||z|| >= r; trajectories enter C."""
    A, B = discretise(C, DT)
    rng = np.random.default_rng(2)
    x = random_states(rng, 3000)
    z_norm = np.linalg.norm(stopping_point_error(x, TARGET, C), axis=1)
    x_next = x @ A.T + feedback.control(x) @ B.T
    s, s_next = lyapunov_s(x, TARGET, C, feedback.kappa_s), lyapunov_s(x_next, TARGET, C, feedback.kappa_s)
    far = z_norm >= R
    assert np.all(s_next[far] <= s[far] - feedback.rho * R + 1e-9)
    outside = s > feedback.target_radius_m
    assert np.all(s_next[outside] < s[outside])
    for _ in range(2000):
        x = x @ A.T + feedback.control(x) @ B.T
    assert np.all(feedback.in_target_set(x))


def test_invalid_parameters_are_refused():
    with pytest.raises(ValueError, match="r_m"):
        StabilisingFeedback.from_parameters(TARGET, C, DT, UMAX, 25.0)
    with pytest.raises(ValueError, match="kappa_s"):
        StabilisingFeedback.from_parameters(TARGET, C, DT, UMAX, R, kappa_s=20.0)
