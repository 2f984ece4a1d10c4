"""The particle filter's compiled kernels over fixed chunks of the cloud, on an opt-in pool of threads.

The N particles are cut into chunks of :data:`CHUNK` particles (the last one shorter) whatever the thread
count. A kernel that sums over the particles returns one partial sum per chunk, and the partials are added
in chunk order: ``Σ_l f_l = Σ_c (Σ_{l ∈ c} f_l)``, ``max_l c_l = max_c (max_{l ∈ c} c_l)``. So the filter's
results are the same bit for bit with one thread or eight (tested), and for ``N ≤ CHUNK`` they are those of
one kernel call over the whole cloud (which is what runs then: the chunks' bookkeeping cost ~30 µs a cycle). The
range kernels of :mod:`companion.filter_kernels` release the GIL and write only their own columns of the shared
arrays; with ``threads > 1`` each call gives each thread one contiguous run of chunks, of about ``N / threads``
particles (a task per chunk cost more in dispatch than it saved).

What stays on the calling thread: the normals (one stream, drawn in order: by the fused kernel itself on one
thread, beforehand with more, in the same block-major order so the cloud is the same), the systematic
ancestors (one running sum) and the small algebra between the kernels.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import numpy as np

from dualnav.companion import filter_kernels

__all__ = ["CHUNK", "KernelThreads", "chunk_bounds"]

#: Particles per chunk: 64 of the kernels' blocks of 256 (a chunk's six rows, 768 KiB, fit in a core's L2).
CHUNK = 64 * filter_kernels.BLOCK

T = TypeVar("T")


def chunk_bounds(n: int, chunk: int = CHUNK) -> list[tuple[int, int]]:
    """``[(0, c), (c, 2c), ..., (kc, n)]``: the chunks of ``n`` particles (one empty chunk for ``n = 0``)."""
    return [(start, min(start + chunk, n)) for start in range(0, max(n, 1), chunk)]


class KernelThreads:
    """The cycle's chunked kernels on ``threads`` threads (1: all on the calling thread, no pool).

    Args:
        threads: threads to run the chunks on, at least 1. The pool (``threads - 1`` workers beside the
            calling thread's share) lives as long as this object; :meth:`close` ends it.
    """

    def __init__(self, threads: int = 1) -> None:
        if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
            raise ValueError(f"threads: expected an integer >= 1 (got {threads!r})")
        self.threads = int(threads)
        self._pool = (ThreadPoolExecutor(self.threads - 1, thread_name_prefix="particle-kernels")
                      if self.threads > 1 else None)

    def close(self) -> None:
        """End the pool's threads (idempotent)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _map(self, n: int, run: Callable[[int, int], T]) -> list[T]:
        """``[run(start, stop) for each chunk]`` in chunk order, the chunks split into ``threads`` contiguous runs
        (the first run on the calling thread)."""
        chunks = chunk_bounds(n)
        if self._pool is None or len(chunks) == 1:
            return [run(start, stop) for start, stop in chunks]
        # Split at the chunk boundaries nearest to r n / threads: runs of about the same number of particles
        # (the last chunk may be short; runs of equal chunk counts left one thread a third more work).
        cuts = sorted({0, len(chunks), *(min(len(chunks), round(r * n / (self.threads * CHUNK)))
                                          for r in range(1, self.threads))})
        runs = [chunks[a:b] for a, b in zip(cuts[:-1], cuts[1:]) if b > a]

        def run_all(part: list[tuple[int, int]]) -> list[T]:
            return [run(start, stop) for start, stop in part]

        futures = [self._pool.submit(run_all, part) for part in runs[1:]]
        results = run_all(runs[0])
        for future in futures:
            results.extend(future.result())
        return results

    def predict_and_weigh_altitude(self, state, transition, drift, noise_map, normals, coefficients, grid,
                                   reading: float, sigma: float, down_var: float, marginal: bool, log_weights,
                                   weights, out, candidate, means, residual_sums, stream: np.ndarray) -> float:
        """:func:`companion.filter_kernels.predict_and_weigh_altitude` by chunks: the maximum of the chunks'
        maxima, the residual sums added in chunk order. Returns ``max_l c_l``. A lent ``stream`` (the kernel draws
        the normals, chunk after chunk) only on one thread: with more, draw ``normals`` beforehand and pass
        :data:`companion.filter_kernels.NO_STREAM`."""
        n = out.shape[1]
        if stream.size and self._pool is not None:
            raise ValueError("a lent stream is drawn from in order: on one thread only (draw the normals first)")
        if n <= CHUNK:  # one chunk: the range kernel on the whole cloud, without the chunks' bookkeeping
            return filter_kernels.predict_and_weigh_altitude_range(
                state, transition, drift, noise_map, normals, coefficients, grid, reading, sigma, down_var, marginal,
                log_weights, weights, out, candidate, means, residual_sums, 0, n, stream)
        partial = np.empty((len(chunk_bounds(n)), 3))

        def run(start: int, stop: int) -> float:
            return filter_kernels.predict_and_weigh_altitude_range(
                state, transition, drift, noise_map, normals, coefficients, grid, reading, sigma, down_var, marginal,
                log_weights, weights, out, candidate, means, partial[start // CHUNK], start, stop, stream)

        peaks = self._map(n, run)
        residual_sums[:] = _in_order(partial)
        return max(peaks)

    def normalise_and_moments(self, candidate, peak: float, state, shift, weights, log_weights, mean, cov) -> float:
        """:func:`companion.filter_kernels.normalise_and_moments` by chunks: the exponentials' sums, then the
        normalisation and the 27 moment sums, each added in chunk order. Returns the ESS."""
        n = candidate.size
        if n <= CHUNK:  # one chunk: the same passes in one compiled call
            return filter_kernels.normalise_and_moments(candidate, peak, state, shift, weights, log_weights, mean, cov)
        exponential = self._map(n, lambda start, stop: filter_kernels.exponential_sums_range(
            candidate, peak, weights, start, stop))
        total = squares = 0.0
        for chunk_total, chunk_squares in exponential:
            total += chunk_total
            squares += chunk_squares
        partial = np.empty((len(exponential), 27))
        self._map(n, lambda start, stop: filter_kernels.normalise_and_sum_moments_range(
            candidate, peak, state, shift, weights, log_weights, total, start, stop, partial[start // CHUNK]))
        filter_kernels.moments_from_sums(_in_order(partial), total, shift, mean, cov)
        return total * total / squares

    def velocity_update(self, state, gain, reading, factor, normals, out, stream, weights, shift) -> np.ndarray:
        """:func:`companion.filter_kernels.velocity_update` by chunks; returns the 28 moment sums of ``out`` added in
        chunk order. A lent ``stream`` on one thread only, as :meth:`predict_and_weigh_altitude`."""
        n = state.shape[1]
        if stream.size and self._pool is not None:
            raise ValueError("a lent stream is drawn from in order: on one thread only (draw the normals first)")
        if n <= CHUNK:
            sums = np.empty(28)
            filter_kernels.velocity_update_range(state, gain, reading, factor, normals, out, 0, n, stream, weights,
                                                 shift, sums)
            return sums
        partial = np.empty((len(chunk_bounds(n)), 28))
        self._map(n, lambda start, stop: filter_kernels.velocity_update_range(
            state, gain, reading, factor, normals, out, start, stop, stream, weights, shift, partial[start // CHUNK]))
        return _in_order(partial)

    def gather_and_jitter(self, state, ancestors, factor, normals, out) -> None:
        """:func:`companion.filter_kernels.gather_and_jitter` by chunks of the new cloud's columns."""
        if ancestors.size <= CHUNK:
            filter_kernels.gather_and_jitter_range(state, ancestors, factor, normals, out, 0, ancestors.size)
            return
        self._map(ancestors.size, lambda start, stop: filter_kernels.gather_and_jitter_range(
            state, ancestors, factor, normals, out, start, stop))


def _in_order(partial: np.ndarray) -> np.ndarray:
    """``Σ_c partial[c]`` added row after row from 0 (not numpy's pairwise sum: the order is the definition)."""
    total = np.zeros(partial.shape[1])
    for row in partial:
        total += row
    return total
