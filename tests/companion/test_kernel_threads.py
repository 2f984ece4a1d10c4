"""The chunked, opt-in threaded kernels (companion/kernel_threads.py): the same results bit for bit whatever the
thread count, and the single-call kernels' results when the cloud is one chunk."""

import math

import numpy as np
import pytest

from dualnav.companion import filter_kernels as fk
from dualnav.companion import kernel_normals as kn
from dualnav.companion.kernel_threads import CHUNK, KernelThreads, chunk_bounds
from dualnav.companion.particle_filter import ParticleFilter, ParticleFilterError, weighted_mean_and_covariance
from dualnav.companion.plant_model import PlantModel
from dualnav.terrain import load_map
from dualnav.terrain.spline_kernels import grid_parameters
from straight_flight import PRIOR_STD, centre_truth, fly_straight


def test_chunks_cover_the_cloud_in_order():
    assert chunk_bounds(0) == [(0, 0)]
    assert chunk_bounds(5) == [(0, 5)]
    assert chunk_bounds(2 * CHUNK + 1) == [(0, CHUNK), (CHUNK, 2 * CHUNK), (2 * CHUNK, 2 * CHUNK + 1)]
    assert CHUNK % fk.BLOCK == 0


@pytest.mark.parametrize("threads", [0, -1, 1.5, True, "2"])
def test_a_thread_count_that_is_not_a_positive_integer_is_refused(threads):
    with pytest.raises(ValueError, match="threads: expected an integer >= 1"):
        KernelThreads(threads)
    with pytest.raises(ParticleFilterError, match="threads"):
        ParticleFilter(PlantModel(), load_map("jacksboro"), 10, np.zeros(6), np.ones(6), np.random.default_rng(0),
                       threads=threads)


def _cycle_inputs(n: int, seed: int = 3):
    terrain = load_map("jacksboro")
    rng = np.random.default_rng(seed)
    n0, n1, e0, e1 = terrain.extent
    state = np.empty((6, n))
    state[0] = rng.uniform(n0 - 100.0, n1, n)  # some off the map: weight exactly 0
    state[1] = rng.uniform(e0, e1, n)
    state[2] = -600.0 + rng.normal(0.0, 5.0, n)
    state[3:] = rng.normal(0.0, 1.0, (3, n))
    log_w = rng.normal(-math.log(n), 0.3, n)
    weights = np.exp(log_w) / np.exp(log_w).sum()
    normals = kn.standard_normals(rng, np.empty((5, n)))
    g = fk.noise_map(np.diag([1.0, 1.0, 0.1, 0.1, 0.1]), np.array([0, 1, 3, 4, 5], dtype=np.int64), 0.5)
    transition = PlantModel().transition(0.1)[0]
    return (state, np.ascontiguousarray(transition), np.full(6, 0.01), g, normals,
            np.ascontiguousarray(terrain.bspline_coefficients), grid_parameters(terrain), log_w, weights)


def _fused(chunked: KernelThreads | None, inputs, n: int):
    state, transition, drift, g, normals, coefficients, grid, log_w, weights = inputs
    out, candidate, means, sums = np.empty((6, n)), np.empty(n), np.empty(n), np.empty(3)
    args = (state, transition, drift, g, normals, coefficients, grid, 640.0, 2.0, 4.0, True, log_w, weights, out,
            candidate, means, sums, fk.NO_STREAM)
    peak = (fk.predict_and_weigh_altitude(*args) if chunked is None else chunked.predict_and_weigh_altitude(*args))
    new_w, new_log_w, mean, cov = np.empty(n), np.empty(n), np.empty(6), np.empty((6, 6))
    shift = state.mean(axis=1)
    moment_args = (candidate, peak, out, shift, new_w, new_log_w, mean, cov)
    ess = fk.normalise_and_moments(*moment_args) if chunked is None else chunked.normalise_and_moments(*moment_args)
    return {"peak": peak, "out": out, "candidate": candidate, "means": means, "sums": sums, "weights": new_w,
            "log_weights": new_log_w, "mean": mean, "cov": cov, "ess": ess}


def test_one_chunk_is_the_single_call_bit_for_bit():
    n = CHUNK - 7
    inputs = _cycle_inputs(n)
    single, chunked = _fused(None, inputs, n), _fused(KernelThreads(1), inputs, n)
    for key, value in single.items():
        np.testing.assert_array_equal(chunked[key], value, err_msg=key)


def test_the_results_do_not_depend_on_the_thread_count():
    """Five chunks (the last one short) on 1, 2 and 3 threads: every output equal bit for bit; and against the
    single call, the per-particle outputs equal and the sums within a few roundings (only their order differs)."""
    n = 4 * CHUNK + 1234
    inputs = _cycle_inputs(n)
    runs = {threads: _fused(KernelThreads(threads), inputs, n) for threads in (1, 2, 3)}
    for threads in (2, 3):
        for key, value in runs[1].items():
            np.testing.assert_array_equal(runs[threads][key], value, err_msg=f"{key}, {threads} threads")
    single = _fused(None, inputs, n)
    for key in ("peak", "out", "candidate", "means"):
        np.testing.assert_array_equal(runs[1][key], single[key], err_msg=key)
    np.testing.assert_allclose(runs[1]["sums"], single["sums"], rtol=1e-12)
    np.testing.assert_allclose(runs[1]["weights"], single["weights"], rtol=1e-12, atol=0)
    np.testing.assert_allclose(runs[1]["mean"], single["mean"], rtol=1e-12)
    np.testing.assert_allclose(runs[1]["cov"], single["cov"], rtol=1e-9, atol=1e-9)
    assert runs[1]["ess"] == pytest.approx(single["ess"], rel=1e-12)
    assert np.count_nonzero(runs[1]["weights"] == 0.0) > 0  # the off-map particles


def test_velocity_update_and_gather_by_chunks_are_the_single_calls():
    n = 2 * CHUNK + 99
    rng = np.random.default_rng(5)
    state = rng.normal(size=(6, n))
    gain = np.ascontiguousarray(rng.normal(size=(3, 3)) * 0.1)
    factor = np.tril(rng.uniform(0.1, 1.0, (3, 3)))
    normals = rng.normal(size=(3, n))
    weights = rng.uniform(0.0, 1.0, n)
    weights /= weights.sum()
    shift = state[:, 7].copy()
    expected, got, one_thread = np.empty((6, n)), np.empty((6, n)), np.empty((6, n))
    fk.velocity_update(state, gain, np.ones(3), factor, normals, expected, fk.NO_STREAM, weights, shift)
    threads = KernelThreads(2)
    sums = threads.velocity_update(state, gain, np.ones(3), factor, normals, got, fk.NO_STREAM, weights, shift)
    np.testing.assert_array_equal(got, expected)
    alone = KernelThreads(1)
    np.testing.assert_array_equal(
        alone.velocity_update(state, gain, np.ones(3), factor, normals, one_thread, fk.NO_STREAM, weights, shift), sums)
    with pytest.raises(ValueError, match="one thread only"):
        threads.velocity_update(state, gain, np.ones(3), factor, normals, got, np.zeros(4, dtype=np.uint64), weights,
                                shift)
    # The sums give the updated cloud's weighted moments (to rounding: 10⁴ terms of size ~1).
    mean, cov = np.empty(6), np.empty((6, 6))
    fk.moments_from_sums(sums, sums[27], shift, mean, cov)
    want_mean, want_cov = weighted_mean_and_covariance(expected.T, weights)
    np.testing.assert_allclose(mean, want_mean, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(cov, want_cov, rtol=0.0, atol=1e-12)
    ancestors = np.sort(rng.integers(0, n, n))
    jitter = np.tril(rng.uniform(0.1, 1.0, (2, 2)))
    normals = rng.normal(size=(2, n))
    fk.gather_and_jitter(state, ancestors, jitter, normals, expected)
    threads.gather_and_jitter(state, ancestors, jitter, normals, got)
    np.testing.assert_array_equal(got, expected)
    threads.close()
    threads.close()


def _flight(threads: int, seed: int = 21, n: int = 3 * CHUNK):
    terrain = load_map("jacksboro")
    truth = centre_truth(terrain)
    pf = ParticleFilter(PlantModel(), terrain, 2000, truth, PRIOR_STD, np.random.default_rng(seed), n_acquisition=n,
                        threads=threads)
    posterior, _ = fly_straight(pf, terrain, truth, 15)
    return pf, posterior


def test_a_filter_on_two_threads_flies_the_one_threads_cloud():
    """The whole cycle (prediction, altimeter, velocity update, resampling with jitter) at 3 chunks of particles:
    the same cloud, weights and posterior bit for bit on one thread and on two."""
    one, p1 = _flight(1)
    two, p2 = _flight(2)
    assert one.n_resamples > 0 and two.threads == 2
    np.testing.assert_array_equal(two.particles, one.particles)
    np.testing.assert_array_equal(two.weights, one.weights)
    np.testing.assert_array_equal(p2.mean, p1.mean)
    np.testing.assert_array_equal(p2.cov, p1.cov)
