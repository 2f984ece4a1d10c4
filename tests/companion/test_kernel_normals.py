"""The kernels' standard normals (companion/kernel_normals.py): PCG64 stepped in-kernel against numpy's own words,
the lent stream given back so that the generator goes on as numpy would, the ziggurat's moments (of 10⁶ draws,
within 5 standard errors, so a false failure has probability below 1e-6 per moment), the block-major order shared
by a whole-array fill and the kernels' own draws, and numpy's normals for other bit generators."""

import math

import numpy as np
import pytest

from dualnav.companion import filter_kernels as fk
from dualnav.companion import kernel_normals as kn
from dualnav.companion.plant_model import PlantModel
from dualnav.terrain import load_map
from dualnav.terrain.spline_kernels import grid_parameters


def _assert_standard_moments(x: np.ndarray) -> None:
    """Mean 0, variance 1, skewness 0, kurtosis 3, each within 5 standard errors (``sqrt(m_2k - m_k²)/sqrt(n)``:
    1, sqrt(2), sqrt(15), sqrt(96) over sqrt(n)), and the tail beyond 4 (6.33e-5) within 5 Poisson sds."""
    n = x.size
    se = 1.0 / math.sqrt(n)
    assert abs(x.mean()) < 5 * se
    assert abs(np.mean(x**2) - 1.0) < 5 * math.sqrt(2.0) * se
    assert abs(np.mean(x**3)) < 5 * math.sqrt(15.0) * se
    assert abs(np.mean(x**4) - 3.0) < 5 * math.sqrt(96.0) * se
    tail = np.mean(np.abs(x) > 4.0)
    assert abs(tail - 6.334e-5) < 5 * math.sqrt(6.334e-5 / n)


@pytest.mark.parametrize("seed", [0, 12345, 2**63 + 7])
def test_the_in_kernel_pcg64_gives_numpys_words_and_hands_the_generator_back_where_numpy_would_be(seed):
    ours, numpys = np.random.default_rng(seed), np.random.default_rng(seed)
    words = np.empty(10_001, dtype=np.uint64)
    with kn.BorrowedStream(ours) as stream:
        kn.pcg64_words(stream, words)
    np.testing.assert_array_equal(words, numpys.bit_generator.random_raw(10_001))
    assert ours.bit_generator.state == numpys.bit_generator.state
    np.testing.assert_array_equal(ours.random(5), numpys.random(5))


def test_numpys_buffered_half_word_survives_a_loan():
    """A 32-bit draw leaves half a word in numpy's buffer; the loan neither uses nor drops it."""
    ours, numpys = np.random.default_rng(4), np.random.default_rng(4)
    assert ours.integers(0, 2**32, dtype=np.uint32) == numpys.integers(0, 2**32, dtype=np.uint32)
    with kn.BorrowedStream(ours) as stream:
        kn.pcg64_words(stream, np.empty(3, dtype=np.uint64))
    numpys.bit_generator.random_raw(3)
    assert ours.integers(0, 2**32, dtype=np.uint32) == numpys.integers(0, 2**32, dtype=np.uint32)
    assert ours.bit_generator.state == numpys.bit_generator.state


def test_a_lent_generator_cannot_be_lent_twice_and_others_are_not_lent():
    rng = np.random.default_rng(0)
    with kn.BorrowedStream(rng):
        with pytest.raises(RuntimeError, match="lent already"):
            with kn.BorrowedStream(rng):
                pass
    with kn.BorrowedStream(rng) as stream:  # given back: lendable again
        assert stream is not None and stream.shape == (kn.STREAM_SIZE,)
    philox = np.random.Generator(np.random.Philox(1))
    assert not kn.lendable(philox)
    with kn.BorrowedStream(philox) as stream:
        assert stream is None


@pytest.mark.parametrize("make", [np.random.default_rng, lambda seed: np.random.Generator(np.random.Philox(seed))],
                         ids=["pcg64-in-kernel", "philox-numpy"])
def test_ziggurat_normals_have_standard_moments(make):
    _assert_standard_moments(kn.standard_normals(make(1), np.empty(1_000_000)))
    _assert_standard_moments(kn.standard_normals(make(2), np.empty((5, 200_001))))  # a short last block


def test_same_seed_gives_the_same_normals_and_the_generator_moves_on():
    a = kn.standard_normals(np.random.default_rng(7), np.empty((5, 1000)))
    b = kn.standard_normals(np.random.default_rng(7), np.empty((5, 1000)))
    np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(7)
    first = kn.standard_normals(rng, np.empty(1000)).copy()
    assert not np.array_equal(first, kn.standard_normals(rng, np.empty(1000)))


def test_a_block_is_drawn_from_whole_words_candidates_first_then_the_rejections():
    """The fill by hand: a block's candidates row by row, two per word (low half first; an odd row's last from a word
    of its own), each accepted one ``(b >> 9) w_s[b & 511]``; the rejected ones in the same places, refilled after."""
    rows, m = 3, 255
    rng = np.random.default_rng(11)
    out = np.empty((rows, m))
    with kn.BorrowedStream(rng) as stream:
        kn.fill_normals(stream, out, kn.BLOCK, *kn.ZIGGURAT, *kn.ZIGGURAT_SIGNED)
    words = np.random.default_rng(11).bit_generator.random_raw(rows * 128)
    signed_k, signed_w = kn.ZIGGURAT_SIGNED
    rejected = 0
    for r in range(rows):
        row_words = words[r * 128:(r + 1) * 128]
        halves = np.empty(256, dtype=np.int64)
        halves[0::2] = (row_words & np.uint64(0xFFFFFFFF)).astype(np.int64)
        halves[1::2] = (row_words >> np.uint64(32)).astype(np.int64)
        bits = halves[:m]  # the odd row's last: the low half of its 128th word; the high half dropped
        accepted = (bits >> 9) < signed_k[bits & 0x1FF]
        np.testing.assert_array_equal(out[r, accepted], (bits >> 9)[accepted] * signed_w[bits[accepted] & 0x1FF])
        rejected += int(np.count_nonzero(~accepted))
    assert rejected > 0  # ~1.2 % of 765: the slow path was taken
    assert np.all(np.isfinite(out))


def test_a_whole_array_fill_and_the_fused_kernel_draw_the_same_normals():
    """The fused kernel drawing its own normals from the lent stream gives the cloud it gives with the array
    ``standard_normals`` draws beforehand from the same state (block-major: a short last block included), and both
    leave the generator in the same place."""
    terrain = load_map("jacksboro")
    n = 3 * fk.BLOCK + 77
    rng = np.random.default_rng(5)
    n0, n1, e0, e1 = terrain.extent
    state = np.empty((6, n))
    state[0], state[1] = rng.uniform(n0, n1, n), rng.uniform(e0, e1, n)
    state[2], state[3:] = -600.0, rng.normal(0.0, 1.0, (3, n))
    rows = np.array([0, 1, 3, 4, 5], dtype=np.int64)
    g = fk.noise_map(np.diag([3.0, 3.0, 0.1, 0.1, 0.1]), rows, 0.5)
    transition = np.ascontiguousarray(PlantModel().transition(0.1)[0])
    log_w, weights = np.full(n, -math.log(n)), np.full(n, 1.0 / n)
    coefficients, grid = np.ascontiguousarray(terrain.bspline_coefficients), grid_parameters(terrain)

    def run(normals, stream):
        out, candidate, means, sums = np.empty((6, n)), np.empty(n), np.empty(n), np.empty(3)
        peak = fk.predict_and_weigh_altitude(state, transition, np.zeros(6), g, normals, coefficients, grid, 640.0,
                                             2.0, 4.0, True, log_w, weights, out, candidate, means, sums, stream)
        return peak, out, candidate, means, sums

    drawn_first = np.random.default_rng(9)
    normals = kn.standard_normals(drawn_first, np.empty((rows.size, n)))
    want = run(normals, fk.NO_STREAM)
    in_kernel = np.random.default_rng(9)
    with kn.BorrowedStream(in_kernel) as stream:
        got = run(np.empty((rows.size, 0)), stream)
    assert got[0] == want[0]
    for a, b in zip(got[1:], want[1:]):
        np.testing.assert_array_equal(a, b)
    assert in_kernel.bit_generator.state == drawn_first.bit_generator.state


def test_the_velocity_update_drawing_its_own_normals_gives_the_cloud_and_sums_of_pre_drawn_ones():
    n = 2 * fk.BLOCK + 5
    rng = np.random.default_rng(8)
    state = rng.normal(size=(6, n))
    gain = np.ascontiguousarray(rng.normal(size=(3, 3)) * 0.1)
    factor = np.tril(rng.uniform(0.1, 1.0, (3, 3)))
    weights = np.full(n, 1.0 / n)
    shift = state[:, 0].copy()
    drawn_first, in_kernel = np.random.default_rng(3), np.random.default_rng(3)
    want_out, got_out = np.empty((6, n)), np.empty((6, n))
    want = fk.velocity_update(state, gain, np.ones(3), factor, kn.standard_normals(drawn_first, np.empty((3, n))),
                              want_out, fk.NO_STREAM, weights, shift)
    with kn.BorrowedStream(in_kernel) as stream:
        got = fk.velocity_update(state, gain, np.ones(3), factor, np.empty((3, 0)), got_out, stream, weights, shift)
    np.testing.assert_array_equal(got_out, want_out)
    np.testing.assert_array_equal(got, want)
    assert in_kernel.bit_generator.state == drawn_first.bit_generator.state
