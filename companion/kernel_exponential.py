"""The exponential of a block of numbers for the compiled kernels, in a form LLVM vectorises.

``math.exp`` in a numba loop is a call to the C library's ``exp`` per element (6-10 ns here, and no vector
register survives a call), and the filter's normalisation takes one per particle: ``e_l = exp(c_l - max c)``.
:func:`exponential_block` computes the same values within 1 ulp (measured: at most 1 ulp, mean 0.1 ulp, against
``math.exp`` on 3·10⁵ points of ``[log(tiny) + log 10⁵, 0]``; tests/companion/test_kernel_exponential.py) in
three loops without calls or branches:

1. range reduction ``x = k ln 2 + r``, ``k = round(x / ln 2)``, ``|r| <= ln 2 / 2``: ``k`` by the rounding of
   ``x / ln 2 + 1.5 · 2⁵²`` (the sum's low mantissa bits are ``k``), ``r = (x - k L_hi) - k L_lo`` with Cody and
   Waite's split ``ln 2 = L_hi + L_lo`` (``L_hi`` has 32 significant bits, so ``k L_hi`` is exact for ``|k| < 2²⁰``);
2. ``2^k`` built from its bits, ``(k + 1023) << 52``, on the same 64-bit words (integer shifts and adds);
3. ``exp(r) = Σ_{j <= 13} r^j / j!`` by Horner (the truncation ``|r|¹⁴/14! <= 4·10⁻¹⁸`` is below an ulp), times
   ``2^k``.

``exp(0) = 1`` exactly. For ``x`` in ``[floor, 0]`` with ``floor >= log(tiny) = -708.4`` (:data:`SMALLEST_FLOOR`;
the normalisation's flush threshold ``log(tiny) + log N`` is above it), so that ``k`` is in ``[-1022, 0]`` and
``2^k`` a normal double; below ``floor`` (and for ``-inf`` or NaN) the result is 0, as the normalisation wants.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["exponential_block", "SMALLEST_FLOOR"]

#: Cody and Waite's ``ln 2 = L_hi + L_lo`` (fdlibm's ``ln2HI``, ``ln2LO``) and ``1/ln 2``.
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e00
#: ``1.5 · 2⁵²``: ``y + 1.5 · 2⁵²`` rounds ``y`` to an integer held in the low mantissa bits (for ``|y| < 2⁵¹``).
_SHIFTER = 6755399441055744.0
#: The exponent bias in place: ``1023 << 52``.
_BIAS = np.int64(1023 << 52)
#: ``1/13!`` and the rest of Horner's coefficients, ``1/j!`` for ``j = 12 .. 0``.
_C13 = 1.0 / math.factorial(13)
_HORNER = tuple(1.0 / math.factorial(j) for j in range(12, -1, -1))
#: The lowest ``floor`` :func:`exponential_block` takes (``log`` of the smallest normal double).
SMALLEST_FLOOR = math.log(np.finfo(float).tiny)


@njit(cache=True, inline="always")
def exponential_block(x: np.ndarray, out: np.ndarray, scale: np.ndarray, m: int, floor: float) -> None:
    """``out[k] = exp(x[k])`` for ``k < m`` where ``x[k] >= floor``, else 0 (module docstring: within 1 ulp of
    ``math.exp``; ``x <= 0`` and ``floor >= SMALLEST_FLOOR``). ``scale`` is float64 scratch of at least ``m``
    entries (it holds ``2^k``)."""
    bits = scale.view(np.int64)
    for k in range(m):
        scale[k] = x[k] * _INV_LN2 + _SHIFTER
    for k in range(m):
        bits[k] = (bits[k] << 52) + _BIAS  # the low bits of the rounded sum are round(x/ln 2): 2^k from its bits
    for k in range(m):
        value = x[k]
        whole = (value * _INV_LN2 + _SHIFTER) - _SHIFTER
        r = (value - whole * _LN2_HI) - whole * _LN2_LO
        p = _C13
        for coefficient in _HORNER:  # 1/12!, ..., 1/0!: unrolled (a tuple of constants)
            p = p * r + coefficient
        result = p * scale[k]
        out[k] = result if value >= floor else 0.0
