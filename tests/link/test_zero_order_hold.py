"""The zero-order-hold gains both sides build their plant on, against the matrix exponential."""

import numpy as np
import pytest
from scipy.linalg import expm

from dualnav.companion.plant_model import PlantModelError, discretise
from dualnav.link.zero_order_hold import phi1, phi2, zoh_gains


def hold_exactly(p0, v0, w, c: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``(p, v)`` after holding ``w`` for ``h`` in ``p' = v, v' = -c v + w``, by the matrix exponential."""
    generator = np.array([[0.0, 1.0, 0.0], [0.0, -c, 1.0], [0.0, 0.0, 0.0]]) * h
    flow = expm(generator)
    stacked = np.stack([p0, v0, w])  # (3, axes)
    out = flow @ stacked
    return out[0], out[1]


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


@pytest.mark.parametrize("x", [0.0, 1e-9, 0.009999, 0.010001, 0.5, 30.0])
def test_phi_functions_are_continuous_across_the_series_threshold(x):
    exact1 = -np.expm1(-x) / x if x else 1.0
    exact2 = (x + np.expm1(-x)) / (x * x) if x > 1e-4 else 0.5 - x / 6.0 + x * x / 24.0
    assert phi1(x) == pytest.approx(exact1, rel=1e-13)
    assert phi2(x) == pytest.approx(exact2, rel=1e-12)


@pytest.mark.parametrize("c, h", [(-0.1, 1.0), (0.1, -1.0), (float("nan"), 1.0), (0.1, float("inf"))])
def test_bad_damping_or_interval_is_refused(c, h):
    with pytest.raises(ValueError):
        zoh_gains(c, h)
    with pytest.raises(PlantModelError):
        discretise(c, h)


def test_the_companions_matrices_are_built_on_the_same_gains():
    a, d, e = zoh_gains(0.1, 0.7)
    transition, control = discretise(0.1, 0.7)
    assert transition[3, 3] == a and transition[0, 3] == d and control[0, 0] == e and control[3, 0] == d
