"""The compiled field window (``companion/field_window_kernels.py``) against the numpy window and finite differences."""

import numpy as np
import pytest

from dualnav.companion.field_window import InformationWindow
from dualnav.companion.field_window_kernels import window_moments, window_moments_and_gradient
from dualnav.companion.information_field import field_levels
from dualnav.terrain import load_map

N_CELLS = 40


@pytest.fixture(scope="module")
def field():
    window = InformationWindow(load_map("jacksboro"), field_levels(100.0), N_CELLS, 1000.0)
    window.update((3000.0, 4700.0), 250.0, 250.0)  # between two levels: both slots weigh in
    assert 0.0 < window.weights[1] < 1.0
    return window


def points(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.0, 6000.0, n), rng.uniform(2500.0, 7000.0, n)  # inside and beyond the windows


def test_values_equal_the_numpy_window(field):
    north, east = points(200)
    values = np.empty((200, 5))
    window_moments(field.kernel_coefficients, field.kernel_slots, field.n_cells, north, east, values)
    expected = field.values(north, east).T
    assert np.allclose(values, expected, rtol=0, atol=1e-12 * np.abs(expected).max())


def test_gradients_equal_central_differences_inside_and_zero_where_clamped(field):
    north, east = points(100, seed=1)
    out = [np.empty((100, 5)) for _ in range(3)]
    window_moments_and_gradient(field.kernel_coefficients, field.kernel_slots, field.n_cells, north, east, *out)
    values, d_north, d_east = out
    step = 1e-3  # m; the field's nodes are tens of metres apart, so the spline is smooth on this scale
    for derivative, shift in ((d_north, (step, 0.0)), (d_east, (0.0, step))):
        plus, minus = np.empty((100, 5)), np.empty((100, 5))
        window_moments(field.kernel_coefficients, field.kernel_slots, field.n_cells, north + shift[0], east + shift[1],
                       plus)
        window_moments(field.kernel_coefficients, field.kernel_slots, field.n_cells, north - shift[0], east - shift[1],
                       minus)
        central = (plus - minus) / (2 * step)
        # central differences err by O(step² f''') plus rounding ~ε|f|/step; a clamp edge within a step of a point
        # would break them, and none is at these random points
        assert np.allclose(derivative, central, rtol=1e-6, atol=1e-9 * np.abs(values).max())
    beyond = np.array([-1e5, 1e5]), np.array([4700.0, 4700.0])  # far outside both windows: clamped
    out = [np.empty((2, 5)) for _ in range(3)]
    window_moments_and_gradient(field.kernel_coefficients, field.kernel_slots, field.n_cells, *beyond, *out)
    assert np.all(out[1] == 0.0) and np.any(out[2] != 0.0)


def test_a_slot_of_weight_zero_adds_exactly_nothing(field):
    """The one-slot field (blur at a level) needs no other NLP: the slot of weight 0 is skipped, whatever it holds."""
    north, east = points(50, seed=2)
    slots = field.kernel_slots.copy()
    slots[3], slots[7] = 1.0, 0.0
    alone, with_garbage = np.empty((50, 5)), np.empty((50, 5))
    window_moments(field.kernel_coefficients, slots, field.n_cells, north, east, alone)
    coefficients = field.kernel_coefficients.copy()
    coefficients[1] = np.nan
    window_moments(coefficients, slots, field.n_cells, north, east, with_garbage)
    assert np.array_equal(alone, with_garbage) and np.all(np.isfinite(alone))
    level = field.slots[0]
    assert np.allclose(alone, level.values(north, east).T, rtol=0, atol=1e-12 * np.abs(alone).max())
