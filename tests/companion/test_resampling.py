"""Resampling schemes (unbiasedness, variance, edge cases) and the weight utilities."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dualnav.companion.resampling import (RESAMPLING_SCHEMES, DegenerateWeightsError, ResamplingError,
                                           effective_sample_size, multinomial_resample, normalise_log_weights,
                                           stratified_resample, systematic_resample)

SCHEMES = sorted(RESAMPLING_SCHEMES)
N_REPLICATES = 4000


@pytest.fixture(scope="module")
def weights() -> np.ndarray:
    """Eight uneven weights, none with an integer N w (so no count is deterministic)."""
    w = np.random.default_rng(7).dirichlet(np.full(8, 0.8))
    assert np.all(np.abs(8 * w - np.round(8 * w)) > 1e-3)
    return w


@pytest.fixture(scope="module")
def offspring_counts(weights) -> dict[str, np.ndarray]:
    """Offspring counts (N_REPLICATES, N) of each scheme, from independent draws."""
    counts = {}
    for name in SCHEMES:
        rng = np.random.default_rng(2024)
        scheme = RESAMPLING_SCHEMES[name]
        counts[name] = np.stack(
            [np.bincount(scheme(weights, rng), minlength=weights.size) for _ in range(N_REPLICATES)]
        )
    return counts


def test_registry_names():
    assert RESAMPLING_SCHEMES["systematic"] is systematic_resample
    assert RESAMPLING_SCHEMES["multinomial"] is multinomial_resample
    assert RESAMPLING_SCHEMES["stratified"] is stratified_resample


@pytest.mark.parametrize("name", SCHEMES)
def test_offspring_counts_are_unbiased(name, weights, offspring_counts):
    # E[N_i] = N w_i. z-score of the Monte Carlo mean with the sample standard deviation; with
    # 4000 replicates z is close to N(0, 1), so |z| < 4.5 for all 8 components fails with
    # probability ~1e-4 for a correct scheme, while a bias of 0.1 offspring gives |z| > 10.
    counts = offspring_counts[name]
    n = weights.size
    assert np.all(counts.sum(axis=1) == n)
    mean = counts.mean(axis=0)
    standard_error = counts.std(axis=0, ddof=1) / math.sqrt(N_REPLICATES)
    z = (mean - n * weights) / standard_error
    assert np.max(np.abs(z)) < 4.5, z


def test_systematic_gives_floor_or_ceil_offspring(weights, offspring_counts):
    # The defining low-variance property: N_i in {floor(N w_i), ceil(N w_i)}, so that
    # Var N_i = f (1 - f) with f the fractional part of N w_i.
    counts = offspring_counts["systematic"]
    expected = 8 * weights
    assert np.all(counts >= np.floor(expected)) and np.all(counts <= np.ceil(expected))
    fraction = expected - np.floor(expected)
    np.testing.assert_allclose(counts.var(axis=0), fraction * (1 - fraction), atol=0.03)


def test_multinomial_has_the_multinomial_variance(weights, offspring_counts):
    # N_i ~ Binomial(N, w_i): variance s2 = N w (1 - w), fourth central moment
    # m4 = s2 (1 + 3 (N - 2) w (1 - w)); the sample variance over M draws has standard error
    # sqrt((m4 - s2²)/M). Check |z| < 4.5 (rare weights have large relative errors).
    counts = offspring_counts["multinomial"]
    n = weights.size
    variance = n * weights * (1 - weights)
    fourth_moment = variance * (1 + 3 * (n - 2) * weights * (1 - weights))
    standard_error = np.sqrt((fourth_moment - variance**2) / N_REPLICATES)
    z = (counts.var(axis=0, ddof=1) - variance) / standard_error
    assert np.max(np.abs(z)) < 4.5, z


def test_variance_ordering(offspring_counts):
    # systematic <= stratified <= multinomial in total offspring variance for these weights
    total = {name: offspring_counts[name].var(axis=0).sum() for name in SCHEMES}
    assert total["systematic"] < total["stratified"] < total["multinomial"]


@pytest.mark.parametrize("name", SCHEMES)
@pytest.mark.parametrize("heavy", [0, 3, 9])
def test_one_weight_holds_everything(name, heavy):
    w = np.zeros(10)
    w[heavy] = 1.0
    indices = RESAMPLING_SCHEMES[name](w, np.random.default_rng(0))
    np.testing.assert_array_equal(indices, np.full(10, heavy))


@pytest.mark.parametrize("name", ["systematic", "stratified"])
def test_uniform_weights_keep_every_particle_once(name):
    n = 1000
    indices = RESAMPLING_SCHEMES[name](np.full(n, 1.0 / n), np.random.default_rng(3))
    np.testing.assert_array_equal(indices, np.arange(n))


@pytest.mark.parametrize("name", SCHEMES)
def test_single_particle(name):
    np.testing.assert_array_equal(RESAMPLING_SCHEMES[name](np.array([1.0]), np.random.default_rng(0)), [0])


@pytest.mark.parametrize("name", SCHEMES)
def test_zero_weights_are_never_chosen(name):
    w = np.array([0.0, 0.3, 0.0, 0.0, 0.2, 0.5, 0.0, 0.0])
    rng = np.random.default_rng(11)
    chosen = np.concatenate([RESAMPLING_SCHEMES[name](w, rng) for _ in range(500)])
    assert set(np.unique(chosen)) <= {1, 4, 5}


@pytest.mark.parametrize("name", SCHEMES)
def test_indices_are_valid_integers(name, weights):
    indices = RESAMPLING_SCHEMES[name](weights, np.random.default_rng(5))
    assert indices.shape == weights.shape
    assert np.issubdtype(indices.dtype, np.integer)
    assert indices.min() >= 0 and indices.max() < weights.size


class _AlmostOne:
    """A fake generator whose uniforms are the largest double below 1."""

    def random(self, size=None):
        value = 1.0 - 2.0**-53
        return value if size is None else np.full(size, value)


@pytest.mark.parametrize("name", SCHEMES)
def test_cumulative_rounding_is_guarded(name):
    # sum of ten 0.1 is 0.9999999999999999: without the guard the last point could fall past
    # the end (index N) or on the trailing zero-weight particle.
    w = np.array([0.1] * 10 + [0.0])
    assert np.cumsum(w)[-1] < 1.0
    indices = RESAMPLING_SCHEMES[name](w, _AlmostOne())
    assert indices.max() == 9


def test_systematic_is_sorted_and_deterministic(weights):
    a = systematic_resample(weights, np.random.default_rng(42))
    b = systematic_resample(weights, np.random.default_rng(42))
    np.testing.assert_array_equal(a, b)
    assert np.all(np.diff(a) >= 0)


def test_unnormalised_weights_are_accepted():
    w = np.array([1.0, 3.0])
    a = systematic_resample(w, np.random.default_rng(1))
    b = systematic_resample(w / 4.0, np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", SCHEMES)
@pytest.mark.parametrize(
    "bad",
    [
        np.array([]),
        np.array([0.5, -0.1, 0.6]),
        np.array([0.5, np.nan]),
        np.array([np.inf, 1.0]),
        np.zeros(4),
        np.ones((2, 2)),
    ],
)
def test_bad_weights_raise(name, bad):
    with pytest.raises(ResamplingError):
        RESAMPLING_SCHEMES[name](bad, np.random.default_rng(0))


def test_effective_sample_size():
    assert effective_sample_size(np.full(50, 0.02)) == pytest.approx(50.0)
    assert effective_sample_size(np.array([0.0, 1.0, 0.0])) == pytest.approx(1.0)
    assert effective_sample_size(np.array([0.5, 0.5, 0.0, 0.0])) == pytest.approx(2.0)
    # scale-free: (sum w)² / sum w²
    assert effective_sample_size(np.array([2.0, 6.0])) == pytest.approx(effective_sample_size(np.array([0.25, 0.75])))
    assert effective_sample_size(np.array([0.25, 0.75])) == pytest.approx(1.0 / (0.25**2 + 0.75**2))
    with pytest.raises(ResamplingError):
        effective_sample_size(np.zeros(3))


def test_normalise_log_weights_without_overflow():
    w, log_w = normalise_log_weights(np.array([1000.0, 1000.0 + math.log(3.0)]))
    # 1000 + log 3 carries an absolute rounding of ~1e-13, hence rtol 1e-12
    np.testing.assert_allclose(w, [0.25, 0.75], rtol=1e-12)
    np.testing.assert_allclose(log_w, np.log([0.25, 0.75]), rtol=1e-12)
    w, _ = normalise_log_weights(np.array([-1e5, -1e5 - math.log(3.0)]))
    np.testing.assert_allclose(w, [0.75, 0.25], rtol=1e-12)


def test_normalise_log_weights_minus_infinity_and_flush():
    w, log_w = normalise_log_weights(np.array([-np.inf, 0.0, -800.0, math.log(2.0)]))
    np.testing.assert_allclose(w, [0.0, 1 / 3, 0.0, 2 / 3], rtol=1e-14)
    assert w[0] == 0.0 and w[2] == 0.0  # exactly zero, no subnormal
    assert log_w[0] == -np.inf
    assert log_w[2] == pytest.approx(-800.0 - math.log(3.0))  # the exact log weight is kept
    assert math.fsum(w) == pytest.approx(1.0, abs=1e-15)


def test_normalise_log_weights_errors():
    with pytest.raises(DegenerateWeightsError):
        normalise_log_weights(np.full(3, -np.inf))
    with pytest.raises(ResamplingError):
        normalise_log_weights(np.array([0.0, np.nan]))
    with pytest.raises(ResamplingError):
        normalise_log_weights(np.array([0.0, np.inf]))
    with pytest.raises(ResamplingError):
        normalise_log_weights(np.array([]))
