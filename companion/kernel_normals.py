"""Standard normals for the compiled kernels: the ziggurat, fed by numpy's PCG64 stepped inside the kernels.

Every draw comes from the filter's seeded ``numpy.random.Generator``. When its bit generator is a
``numpy.random.PCG64`` (numpy's default, and what the missions make), the bit generator's state is lent to the
kernels (:class:`BorrowedStream`) and given back advanced, so the generator goes on exactly as if the same words
had been drawn by ``bit_generator.random_raw`` (tested word for word). A blocked kernel draws a block's normals
into a scratch block in the level-1 cache (:func:`fill_block`) instead of reading a (q, N) array drawn before it:
that array is 8 q N bytes written and read again (4.8 MB per prediction at N = 10⁵), and ``random_raw`` would
write the raw words to memory once more. :func:`standard_normals` fills a whole array the same way
(:func:`fill_normals`), in the order a blocked kernel consumes them, so both give the same normals from the same
state. Any other bit generator gets numpy's own ``standard_normal`` (slower, 12 ns a normal here, but nothing
flies with one).

**PCG64** (O'Neill 2014; numpy's: the 128-bit LCG ``s ← s M + c mod 2¹²⁸``,
``M = 2549297995355413924 · 2⁶⁴ + 4865540595714422341``, ``c`` odd, output XSL-RR ``rotr₆₄(s_hi ⊕ s_lo, s_hi >> 58)``
of the new state, :func:`pcg64_step`). The 128-bit product needs the high half of a 64 × 64-bit product: one LLVM
``i128`` multiply (:func:`mul_high`).

**The ziggurat.** Each 64-bit word gives two 32-bit half-words, its low half first, and each half-word one
candidate of the 256-layer ziggurat of Marsaglia and Tsang (2000) (:func:`ziggurat_tables`; 8 bits choose the
layer, 1 the sign, 23 the abscissa, as numpy's float32 ziggurat): ``x = j w_i``, accepted at once when ``j < k_i``
(98.8 %), else the wedge test ``f_i + U (f_{i-1} - f_i) < exp(-x²/2)`` or, in the base layer, the tail
``x = r + ξ`` with ``ξ = -log(1-U_1)/r`` accepted when ``-2 log(1-U_2) > ξ²``, each ``U`` the top 24 bits of a
further half-word; a rejected half-word is replaced by a further one. The abscissa has 23 bits: normals are
multiples of ``w_i ≈ 4e-7`` (the float32 precision the filter allows where it does not matter; that it does not is
tested against the exact moments and the Kalman reference). A block of ``rows × m`` normals (:func:`fill_block`)
takes every candidate first, row by row, one word per two (with an odd ``m`` the last of a row takes the low half
of a word of its own); then the rejected ones in order, each on the half-words of the words that follow. A (q, N)
array is filled *block-major*: the columns in blocks of :data:`BLOCK`, each row by row (:func:`fill_normals`).
Nothing can run out, and every block uses whole words (a half-word left over at its end is dropped).

The same seed and the same calls give the same normals; the stream differs from numpy's ``standard_normal``
(not required to match bit for bit).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from llvmlite import ir  # type: ignore[import-untyped]
from numba import njit, types
from numba.extending import intrinsic

__all__ = ["ziggurat_tables", "ZIGGURAT", "signed_tables", "ZIGGURAT_SIGNED", "BLOCK", "standard_normals",
           "MULTIPLIER_HIGH", "MULTIPLIER_LOW", "mul_high",
           "pcg64_step", "next_half_word", "fill_block", "fill_normals", "pcg64_words", "BorrowedStream",
           "STREAM_SIZE", "lendable"]

#: Particles per block of the blocked kernels (:mod:`companion.filter_kernels`: a block's rows, the cloud's six,
#: the prediction's six and the normals', stay in the 32 KiB level-1 cache between the steps that read them); the
#: columns of a block-major normal array (:func:`fill_normals`).
BLOCK = 256
#: numpy's PCG64 multiplier ``M``, high and low 64 bits.
MULTIPLIER_HIGH = np.uint64(2549297995355413924)
MULTIPLIER_LOW = np.uint64(4865540595714422341)
#: Entries of a lent state (:class:`BorrowedStream`): ``s_hi, s_lo, c_hi, c_lo``.
STREAM_SIZE = 4
_MASK64 = (1 << 64) - 1
_LOW32 = np.uint64(0xFFFFFFFF)


#: Ziggurat layers and the base layer's right edge ``r`` and area ``v`` (Marsaglia and Tsang 2000, 256 layers).
_LAYERS = 256
_ZIGGURAT_R = 3.6541528853610088
_ZIGGURAT_V = 0.00492867323399
_ABSCISSA_BITS = 23


def ziggurat_tables(bits: int = _ABSCISSA_BITS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ziggurat's tables for ``bits``-bit abscissae: ``k`` (int64), ``w``, ``f`` (float64), each (256,).

    With the layer edges ``x_255 = r > x_254 > ... > x_1``, ``x_{i-1} = sqrt(-2 log(v/x_i + exp(-x_i²/2)))``
    (every layer and the base with its tail has area ``v``), ``f_i = exp(-x_i²/2)``, ``w_i = x_i / 2^bits``,
    ``k_i = floor(2^bits x_{i-1}/x_i)`` (the fraction of layer i under the curve's rectangle), and for the base
    ``q = v/f(r)``, ``w_0 = q/2^bits``, ``k_0 = floor(2^bits r/q)``, ``f_0 = 1``.
    """
    scale = float(2**bits)
    k = np.zeros(_LAYERS, dtype=np.int64)
    w = np.zeros(_LAYERS)
    f = np.zeros(_LAYERS)
    edge = previous = _ZIGGURAT_R
    q = _ZIGGURAT_V / math.exp(-0.5 * edge * edge)
    k[0] = int(edge / q * scale)
    w[0] = q / scale
    w[_LAYERS - 1] = edge / scale
    f[0] = 1.0
    f[_LAYERS - 1] = math.exp(-0.5 * edge * edge)
    for i in range(_LAYERS - 2, 0, -1):
        edge = math.sqrt(-2.0 * math.log(_ZIGGURAT_V / edge + math.exp(-0.5 * edge * edge)))
        k[i + 1] = int(edge / previous * scale)
        previous = edge
        f[i] = math.exp(-0.5 * edge * edge)
        w[i] = edge / scale
    return k, w, f


#: The tables for 23-bit abscissae (``k``, ``w``, ``f``).
ZIGGURAT = ziggurat_tables()


def signed_tables(k: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The fast path's tables indexed by the low 9 bits of a half-word (layer ``b & 255``, sign bit 8):
    ``k_s[b & 511] = k_{b & 255}`` and ``w_s[b & 511] = ±w_{b & 255}`` (minus with the sign bit set), so that
    ``x = (b >> 9) w_s[b & 511]`` is the signed normal in one look-up and one product."""
    return np.concatenate([k, k]), np.concatenate([w, -w])


#: :func:`signed_tables` of :data:`ZIGGURAT` (``k_s``, ``w_s``).
ZIGGURAT_SIGNED = signed_tables(ZIGGURAT[0], ZIGGURAT[1])


def standard_normals(rng: np.random.Generator, out: np.ndarray) -> np.ndarray:
    """Fill ``out`` (C-contiguous float64, (q, N), or (N,) taken as (1, N)) with standard normals from ``rng``
    (module docstring): with a PCG64 bit generator block-major from its stream (:func:`fill_normals`), else by
    ``rng.standard_normal``. Returns ``out``."""
    with BorrowedStream(rng) as stream:
        if stream is not None:
            k, w, f = ZIGGURAT
            fill_normals(stream, out.reshape(1, -1) if out.ndim == 1 else out, BLOCK, k, w, f, ZIGGURAT_SIGNED[0],
                         ZIGGURAT_SIGNED[1])
            return out
    rng.standard_normal(out=out.reshape(-1))
    return out


@njit(cache=True, inline="always")
def _fast_normal(bits: np.int64, signed_k: np.ndarray, signed_w: np.ndarray) -> tuple[float, bool]:
    """The ziggurat's fast path for one half-word: ``(± (b >> 9) w_layer, accepted)``, accepted when the
    abscissa ``b >> 9`` is below ``k_layer`` (:func:`signed_tables`)."""
    abscissa = bits >> 9
    return abscissa * signed_w[bits & 0x1FF], abscissa < signed_k[bits & 0x1FF]


def _mul_high_typing(typingctx, a, b):
    """``⌊a b / 2⁶⁴⌋`` for two uint64: the high half of the 128-bit product (one ``mul`` on x86-64 and AArch64)."""
    signature = types.uint64(types.uint64, types.uint64)

    def codegen(context, builder, sig, args):
        wide = ir.IntType(128)
        product = builder.mul(builder.zext(args[0], wide), builder.zext(args[1], wide))
        return builder.trunc(builder.lshr(product, ir.Constant(wide, 64)), ir.IntType(64))

    return signature, codegen


#: :func:`_mul_high_typing` as a numba intrinsic, callable from compiled code only (typed ``Any`` for mypy, which
#: cannot see the numba signature).
mul_high: Any = intrinsic(_mul_high_typing)


@njit(cache=True, inline="always")
def pcg64_step(high: np.uint64, low: np.uint64, inc_high: np.uint64,
               inc_low: np.uint64) -> tuple[np.uint64, np.uint64, np.uint64]:
    """One PCG64 step: ``s ← s M + c mod 2¹²⁸`` on ``s = (high, low)``, ``c = (inc_high, inc_low)``; returns the new
    ``(high, low)`` and the output ``rotr₆₄(high ⊕ low, high >> 58)``."""
    product_high = mul_high(low, MULTIPLIER_LOW) + low * MULTIPLIER_HIGH + high * MULTIPLIER_LOW
    product_low = low * MULTIPLIER_LOW
    new_low = product_low + inc_low
    carry = np.uint64(1) if new_low < product_low else np.uint64(0)
    new_high = product_high + inc_high + carry
    mixed = new_high ^ new_low
    rotation = new_high >> np.uint64(58)
    word = (mixed >> rotation) | (mixed << ((np.uint64(64) - rotation) & np.uint64(63)))
    return new_high, new_low, word


@njit(cache=True, inline="always")
def next_half_word(high: np.uint64, low: np.uint64, inc_high: np.uint64, inc_low: np.uint64, pending: np.int64,
                   has_pending: bool) -> tuple[np.int64, np.uint64, np.uint64, np.int64, bool]:
    """The next 32-bit half-word of the stream: the pending high half if there is one, else the low half of a new
    word (its high half then pending). Returns ``(bits, high, low, pending, has_pending)``."""
    if has_pending:
        return pending, high, low, pending, False
    high, low, word = pcg64_step(high, low, inc_high, inc_low)
    return np.int64(word & _LOW32), high, low, np.int64(word >> np.uint64(32)), True


@njit(cache=True)
def _normal_slow_stream(bits: np.int64, high: np.uint64, low: np.uint64, inc_high: np.uint64, inc_low: np.uint64,
                 pending: np.int64, has_pending: bool, k: np.ndarray, w: np.ndarray,
                 f: np.ndarray) -> tuple[float, np.uint64, np.uint64, np.int64, bool]:
    """The ziggurat's rare path for a candidate not accepted at once (module docstring), its uniforms
    ``(b >> 8) 2⁻²⁴`` and replacement candidates the next half-words of the stream. Returns the normal
    and the advanced stream."""
    while True:
        layer = bits & 0xFF
        negative = (bits >> 8) & 1
        abscissa = bits >> 9
        x = abscissa * w[layer]
        if abscissa < k[layer]:
            return (-x if negative else x), high, low, pending, has_pending
        if layer == 0:  # the tail beyond r
            while True:
                b1, high, low, pending, has_pending = next_half_word(high, low, inc_high, inc_low, pending, has_pending)
                b2, high, low, pending, has_pending = next_half_word(high, low, inc_high, inc_low, pending, has_pending)
                xi = -math.log1p(-(b1 >> 8) * (1.0 / 16777216.0)) / _ZIGGURAT_R
                if -2.0 * math.log1p(-(b2 >> 8) * (1.0 / 16777216.0)) > xi * xi:
                    x = _ZIGGURAT_R + xi
                    return (-x if negative else x), high, low, pending, has_pending
        b, high, low, pending, has_pending = next_half_word(high, low, inc_high, inc_low, pending, has_pending)
        if f[layer] + ((b >> 8) * (1.0 / 16777216.0)) * (f[layer - 1] - f[layer]) < math.exp(-0.5 * x * x):
            return (-x if negative else x), high, low, pending, has_pending
        bits, high, low, pending, has_pending = next_half_word(high, low, inc_high, inc_low, pending, has_pending)


@njit(cache=True)
def fill_block(stream: np.ndarray, out: np.ndarray, rows: int, column: int, m: int, k: np.ndarray, w: np.ndarray,
               f: np.ndarray, signed_k: np.ndarray, signed_w: np.ndarray, rejected: np.ndarray) -> None:
    """``out[r, column + j]`` for ``r < rows``, ``j < m``: the next ``rows · m`` normals of the lent ``stream``
    (advanced in place). Row by row, one word per two entries (its low half first; with an odd ``m`` the last
    entry of a row takes the low half of a word of its own), every candidate through the fast path, the rejected
    ones' positions and bits noted in ``rejected`` (int64 (2, >= rows · m), scratch); then, in that order, each
    rejected one through the slow path (:func:`_normal_slow_stream`) on the half-words of the words that follow.
    ``signed_k``, ``signed_w`` are the fast path's tables (:func:`signed_tables`), ``k``, ``w``, ``f`` the
    ziggurat's. (The slow path taken in place, where a candidate failed, made the whole fill 1.6 times as long,
    and the rejections noted without a branch, by a store at every candidate, 1.5 times, measured.)"""
    high, low, inc_high, inc_low = stream[0], stream[1], stream[2], stream[3]
    count = 0
    positions, candidates = rejected[0], rejected[1]
    for r in range(rows):
        base = r * m
        row = out[r, column:column + m]
        for pair in range(m >> 1):
            high, low, word = pcg64_step(high, low, inc_high, inc_low)
            first, second = np.int64(word & _LOW32), np.int64(word >> np.uint64(32))
            j = 2 * pair
            x, accepted = _fast_normal(first, signed_k, signed_w)
            row[j] = x
            if not accepted:
                positions[count], candidates[count] = base + j, first
                count += 1
            x, accepted = _fast_normal(second, signed_k, signed_w)
            row[j + 1] = x
            if not accepted:
                positions[count], candidates[count] = base + j + 1, second
                count += 1
        if m & 1:
            high, low, word = pcg64_step(high, low, inc_high, inc_low)
            first = np.int64(word & _LOW32)
            x, accepted = _fast_normal(first, signed_k, signed_w)
            row[m - 1] = x
            if not accepted:
                positions[count], candidates[count] = base + m - 1, first
                count += 1
    pending, has_pending = np.int64(0), False
    for i in range(count):
        x, high, low, pending, has_pending = _normal_slow_stream(candidates[i], high, low, inc_high, inc_low,
                                                                 pending, has_pending, k, w, f)
        position = positions[i]
        out[position // m, column + position % m] = x
    stream[0], stream[1] = high, low


@njit(cache=True)
def fill_normals(stream: np.ndarray, out: np.ndarray, block: int, k: np.ndarray, w: np.ndarray, f: np.ndarray,
                 signed_k: np.ndarray, signed_w: np.ndarray) -> None:
    """Fill the (q, N) ``out`` with normals of the lent ``stream``, block-major: columns ``[b, b + block)`` in turn
    (:func:`fill_block`), the order a blocked kernel drawing in-kernel uses."""
    n, rows = out.shape[1], out.shape[0]
    rejected = np.empty((2, rows * block + 1), dtype=np.int64)
    for start in range(0, n, block):
        fill_block(stream, out, rows, start, min(block, n - start), k, w, f, signed_k, signed_w, rejected)


@njit(cache=True)
def pcg64_words(stream: np.ndarray, out: np.ndarray) -> None:
    """``out[i]`` = the next raw 64-bit words of the lent ``stream`` (what ``bit_generator.random_raw`` gives:
    the test of the step)."""
    high, low, inc_high, inc_low = stream[0], stream[1], stream[2], stream[3]
    for i in range(out.size):
        high, low, out[i] = pcg64_step(high, low, inc_high, inc_low)
    stream[0], stream[1] = high, low


#: ``id`` of the bit generators whose state is lent now (:class:`BorrowedStream`).
_LENT: set[int] = set()


def lendable(rng: np.random.Generator) -> bool:
    """Whether ``rng``'s stream can be lent to the kernels (:class:`BorrowedStream`): its bit generator is a
    ``numpy.random.PCG64``."""
    return type(rng.bit_generator) is np.random.PCG64


class BorrowedStream:
    """The state of ``rng``'s PCG64 bit generator lent to compiled kernels for the span of a ``with`` block.

    ``with BorrowedStream(rng) as stream:`` gives the uint64 (4,) state the kernels advance (``None`` if the bit
    generator is not a ``numpy.random.PCG64`` (:func:`lendable`), or with ``lend`` False, the caller's choice: then
    draw the normals beforehand); on leaving,
    the generator is set to the advanced state (numpy's own buffered 32-bit value kept as it was), so its next
    draws follow the words the kernels used. Reading and setting the state cost about 5 µs, measured. While it is
    lent, no other draw may be made from ``rng`` (it would be overwritten on leaving): a second loan of the same
    generator raises ``RuntimeError``.
    """

    __slots__ = ("_rng", "_lend", "_saved", "stream")

    def __init__(self, rng: np.random.Generator, lend: bool = True) -> None:
        self._rng = rng
        self._lend = lend
        self._saved: Mapping[str, Any] | None = None
        self.stream: np.ndarray | None = None

    def __enter__(self) -> np.ndarray | None:
        if not (self._lend and lendable(self._rng)):
            return None
        bit_generator = self._rng.bit_generator
        if id(bit_generator) in _LENT:
            raise RuntimeError("the generator's stream is lent already: draw nothing else from it meanwhile")
        _LENT.add(id(bit_generator))
        saved = bit_generator.state
        state, inc = saved["state"]["state"], saved["state"]["inc"]
        self._saved = saved
        self.stream = np.array([state >> 64, state & _MASK64, inc >> 64, inc & _MASK64], dtype=np.uint64)
        return self.stream

    def __exit__(self, *exc_info) -> None:
        if self.stream is None or self._saved is None:
            return
        saved, stream = self._saved, self.stream
        _LENT.discard(id(self._rng.bit_generator))
        self._rng.bit_generator.state = {
            "bit_generator": "PCG64",
            "state": {"state": (int(stream[0]) << 64) | int(stream[1]), "inc": saved["state"]["inc"]},
            "has_uint32": saved["has_uint32"], "uinteger": saved["uinteger"]}
        self.stream = self._saved = None
