"""The vectorised exponential of the kernels (companion/kernel_exponential.py) against math.exp.

The module docstring's bound: within 1 ulp wherever the result is a normal double, exactly 1 at 0, and 0 below the
floor (also for -inf and NaN). Checked on a dense grid of [log(tiny), 0], on random points and at the edges, in
blocks shorter than the scratch (the last block of a cloud is).
"""

import math

import numpy as np
from numba import njit

from dualnav.companion.kernel_exponential import SMALLEST_FLOOR, exponential_block


@njit
def _blocked(x, out, floor, block):
    scale = np.empty(block)
    for start in range(0, x.size, block):
        m = min(start + block, x.size) - start
        exponential_block(x[start:start + m], out[start:start + m], scale, m, floor)


def _ulps(got, want):
    return np.abs(got - want) / np.spacing(want)


def test_within_one_ulp_of_math_exp_down_to_the_smallest_normal():
    rng = np.random.default_rng(11)
    x = np.concatenate([np.linspace(SMALLEST_FLOOR, 0.0, 400_001), -rng.exponential(3.0, 100_000),
                        -rng.uniform(0.0, 1e-6, 1000), [-0.0, -5e-324, -0.5 * math.log(2.0), -math.log(2.0)]])
    got = np.empty(x.size)
    _blocked(x, got, SMALLEST_FLOOR, 256)
    want = np.array([math.exp(v) for v in x])
    assert _ulps(got, want).max() <= 1.0
    assert got[-4] == 1.0 and np.all(got <= 1.0)


def test_zero_below_the_floor_and_for_minus_infinity_and_nan():
    floor = SMALLEST_FLOOR + math.log(5000.0)
    x = np.array([0.0, floor, np.nextafter(floor, -np.inf), floor - 1.0, -1e300, -np.inf, np.nan, -3.0])
    got = np.empty(x.size)
    _blocked(x, got, floor, 3)  # blocks of 3: the last one short
    assert got[0] == 1.0
    assert _ulps(got[[1, 7]], np.array([math.exp(floor), math.exp(-3.0)])).max() <= 1.0
    assert np.array_equal(got[2:7], np.zeros(5))
