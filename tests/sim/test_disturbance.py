"""The truth simulator's process noise: discrete draws and their two-piece acceleration."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from sim.disturbance import DisturbanceError, draw_process_noise, two_piece_disturbance, zoh_gains


def hold_exactly(p0, v0, w, c: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``(p, v)`` after holding ``w`` for ``h`` in ``p' = v, v' = -c v + w``, by the matrix exponential."""
    generator = np.array([[0.0, 1.0, 0.0], [0.0, -c, 1.0], [0.0, 0.0, 0.0]]) * h
    flow = expm(generator)
    stacked = np.stack([p0, v0, w])  # (3, axes)
    out = flow @ stacked
    return out[0], out[1]


def hold_numerically(p0, v0, w, c: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """The same by an adaptive 8th-order Runge-Kutta integration with tight tolerances."""

    def rhs(_t, y):
        return np.concatenate((y[3:], w - c * y[3:]))

    sol = solve_ivp(rhs, (0.0, h), np.concatenate((p0, v0)), method="DOP853", rtol=1e-12, atol=1e-13)
    return sol.y[:3, -1], sol.y[3:, -1]


@pytest.mark.parametrize("c", [0.0, 1e-7, 0.1, 2.0])
@pytest.mark.parametrize("h", [0.01, 0.5, 3.0])
def test_zoh_gains_equal_the_matrix_exponential(c, h):
    a, d, e = zoh_gains(c, h)
    p, v = hold_exactly(np.array([0.0]), np.array([1.0]), np.array([0.0]), c, h)
    assert v[0] == pytest.approx(a, rel=1e-13)
    assert p[0] == pytest.approx(d, rel=1e-13)
    p, v = hold_exactly(np.array([0.0]), np.array([0.0]), np.array([1.0]), c, h)
    assert v[0] == pytest.approx(d, rel=1e-13)
    assert p[0] == pytest.approx(e, rel=1e-12)


def test_zoh_gains_at_zero_damping_are_the_double_integrator():
    assert zoh_gains(0.0, 0.4) == (1.0, 0.4, pytest.approx(0.08, rel=1e-15))


@pytest.mark.parametrize("c", [0.0, 1e-9, 0.1, 0.7])
@pytest.mark.parametrize("period", [0.2, 1.0, 2.5])
def test_two_piece_realises_xi_exactly(c, period):
    rng = np.random.default_rng(7)
    xi_p, xi_v = rng.normal(size=3), 0.1 * rng.normal(size=3)
    w1, w2 = two_piece_disturbance(xi_p, xi_v, c, period)
    p, v = hold_exactly(np.zeros(3), np.zeros(3), w1, c, period / 2)
    p, v = hold_exactly(p, v, w2, c, period / 2)
    np.testing.assert_allclose(p, xi_p, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(v, xi_v, rtol=1e-10, atol=1e-12)


def test_two_piece_realises_xi_by_fine_numerical_integration():
    c, period = 0.1, 1.0
    xi_p, xi_v = np.array([1.0, -0.5, 0.3]), np.array([0.1, 0.05, -0.2])
    w1, w2 = two_piece_disturbance(xi_p, xi_v, c, period)
    p, v = hold_numerically(np.zeros(3), np.zeros(3), w1, c, period / 2)
    p, v = hold_numerically(p, v, w2, c, period / 2)
    np.testing.assert_allclose(p, xi_p, atol=1e-9)
    np.testing.assert_allclose(v, xi_v, atol=1e-9)


def test_two_piece_known_answers_without_damping():
    # Δ = 1 s, h = 0.5 s: a metre of displacement and no velocity needs +4 then -4 m/s².
    w1, w2 = two_piece_disturbance(np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), 0.0, 1.0)
    np.testing.assert_allclose(w1, [4.0, -1.0, 0.0], atol=1e-14)
    np.testing.assert_allclose(w2, [-4.0, 3.0, 0.0], atol=1e-14)


def test_two_piece_is_continuous_in_the_damping():
    xi_p, xi_v = np.array([0.4, -1.2, 2.0]), np.array([0.3, 0.0, -0.1])
    w1_0, w2_0 = two_piece_disturbance(xi_p, xi_v, 0.0, 1.0)
    w1_s, w2_s = two_piece_disturbance(xi_p, xi_v, 1e-8, 1.0)
    np.testing.assert_allclose(w1_s, w1_0, rtol=1e-7)
    np.testing.assert_allclose(w2_s, w2_0, rtol=1e-7)


def test_two_piece_is_elementwise_over_batches():
    rng = np.random.default_rng(3)
    xi_p, xi_v = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    w1, w2 = two_piece_disturbance(xi_p, xi_v, 0.1, 1.0)
    for row in range(5):
        r1, r2 = two_piece_disturbance(xi_p[row], xi_v[row], 0.1, 1.0)
        np.testing.assert_array_equal(w1[row], r1)
        np.testing.assert_array_equal(w2[row], r2)


@pytest.mark.parametrize(
    ("xi_p", "xi_v", "c", "period", "message"),
    [
        (np.zeros(3), np.zeros(2), 0.1, 1.0, "shapes differ"),
        (np.zeros(3), np.zeros(3), 0.1, 0.0, "period_s"),
        (np.zeros(3), np.zeros(3), -0.1, 1.0, "damping_c"),
        (np.array([np.nan, 0, 0]), np.zeros(3), 0.1, 1.0, "finite"),
    ],
)
def test_two_piece_rejects_bad_values(xi_p, xi_v, c, period, message):
    with pytest.raises(DisturbanceError, match=message):
        two_piece_disturbance(xi_p, xi_v, c, period)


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
