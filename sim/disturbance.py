"""Process noise of the truth simulator: a discrete draw realised as a piecewise-constant acceleration.

The plant (DESIGN section 3) is, per axis,

.. math::

    \\dot p = v, \\qquad \\dot v = u - c\\,v + w(t),

and the companion's model of it is the exact zero-order-hold discretisation over a control period
``Δ`` plus an additive discrete noise,

.. math::

    x^+ = A(Δ)\\,x + B(Δ)\\,u + \\xi, \\qquad
    \\xi = (\\xi_p, \\xi_v) \\sim N\\big(0, \\operatorname{diag}(\\sigma_p^2 I_3, \\sigma_v^2 I_3)\\big).

The truth simulator integrates continuous dynamics, so it cannot add ``xi`` to the state directly.
Instead, once per control period it draws ``(xi_p, xi_v)`` (:func:`draw_process_noise`) and turns
them into an acceleration ``w`` held at ``w1`` over ``[0, Δ/2)`` and at ``w2`` over ``[Δ/2, Δ)``
(:func:`two_piece_disturbance`). The dynamics are linear, so the response to ``w`` adds to the
noise-free response; started from rest at zero, the response to the two pieces after ``Δ`` is
exactly ``(xi_p, xi_v)``, hence the truth obeys the discrete model above exactly.

The two-piece equations. Over an interval ``h`` with a constant acceleration ``w`` (zero-order
hold, ``a(h) = exp(-c h)``):

.. math::

    v(h) = a(h)\\,v_0 + d(h)\\,w, \\qquad p(h) = p_0 + d(h)\\,v_0 + e(h)\\,w,

    d(h) = \\frac{1 - e^{-ch}}{c}, \\qquad e(h) = \\frac{h - d(h)}{c}
    \\qquad (d \\to h,\\ e \\to h^2/2 \\text{ as } c \\to 0).

With ``h = Δ/2``, from rest, ``w1`` then ``w2``:

.. math::

    \\xi_v = a\\,d\\,w_1 + d\\,w_2, \\qquad \\xi_p = (e + d^2)\\,w_1 + e\\,w_2 .

The determinant of this 2×2 system is ``d (e + d²) - a d e = d² (c e + d) = d² h`` (since
``c e + d = h``), never zero for ``h > 0``, so

.. math::

    w_1 = \\frac{d\\,\\xi_p - e\\,\\xi_v}{d^2 h}, \\qquad
    w_2 = \\frac{(e + d^2)\\,\\xi_v - a\\,d\\,\\xi_p}{d^2 h},

axis by axis (the three axes are independent). With ``c = 0`` and ``Δ = 1 s``, ``xi = (1 m, 0)``
gives ``w1 = +4``, ``w2 = -4`` m/s².

Shapes: ``xi_p``, ``xi_v``, ``w1``, ``w2`` are ``(3,)`` arrays (any equal shapes broadcast: the
formulas are elementwise).

Usage::

    from sim.disturbance import draw_process_noise, two_piece_disturbance
    xi_p, xi_v = draw_process_noise(rng, sigma_p=1.0, sigma_v=0.1)
    w1, w2 = two_piece_disturbance(xi_p, xi_v, damping_c=0.1, period_s=1.0)
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "DisturbanceError",
    "zoh_gains",
    "draw_process_noise",
    "two_piece_disturbance",
]

# Below this |c h| the ZOH gains use their Taylor series: the truncation error (x^6/7!, x^6/8!)
# is below 1e-16 there, and the direct formulas lose at most ~2 eps/x of relative accuracy above.
_SERIES_THRESHOLD = 1e-2


class DisturbanceError(ValueError):
    """A noise level, damping or period that the disturbance cannot use; the message names it."""


def _phi1(x: float) -> float:
    """``phi_1(x) = (1 - exp(-x))/x`` with ``phi_1(0) = 1`` (so ``d(h) = h phi_1(c h)``)."""
    if abs(x) < _SERIES_THRESHOLD:
        return 1.0 - x / 2.0 + x**2 / 6.0 - x**3 / 24.0 + x**4 / 120.0 - x**5 / 720.0
    return -math.expm1(-x) / x


def _phi2(x: float) -> float:
    """``phi_2(x) = (x - 1 + exp(-x))/x²`` with ``phi_2(0) = 1/2`` (so ``e(h) = h² phi_2(c h)``)."""
    if abs(x) < _SERIES_THRESHOLD:
        return 0.5 - x / 6.0 + x**2 / 24.0 - x**3 / 120.0 + x**4 / 720.0 - x**5 / 5040.0
    return (x + math.expm1(-x)) / (x * x)


def zoh_gains(damping_c: float, interval_s: float) -> tuple[float, float, float]:
    """Exact zero-order-hold gains of ``p' = v, v' = -c v + w`` over ``h = interval_s``.

    Returns ``(a, d, e)`` with ``a = exp(-c h)``, ``d = (1 - a)/c``, ``e = (h - d)/c`` so that a
    constant ``w`` held over ``h`` maps ``(p, v)`` to ``(p + d v + e w, a v + d w)``. Evaluated
    through ``phi_1``, ``phi_2`` (no division by ``c``): exact at ``c = 0`` (``d = h``,
    ``e = h²/2``). The plant matrices of DESIGN section 3 are ``A = [[I, d I], [0, a I]]``,
    ``B = [[e I], [d I]]``.
    """
    c = float(damping_c)
    h = float(interval_s)
    if not math.isfinite(c) or c < 0.0:
        raise DisturbanceError(f"damping_c: must be finite and >= 0, got {damping_c!r}")
    if not math.isfinite(h) or h < 0.0:
        raise DisturbanceError(f"interval_s: must be finite and >= 0, got {interval_s!r}")
    x = c * h
    return math.exp(-x), h * _phi1(x), h * h * _phi2(x)


def draw_process_noise(
    rng: np.random.Generator, sigma_p: float, sigma_v: float
) -> tuple[np.ndarray, np.ndarray]:
    """One control period's process noise: ``xi_p ~ N(0, sigma_p² I3)``, ``xi_v ~ N(0, sigma_v² I3)``.

    Draws ``xi_p`` first, then ``xi_v`` (three standard normals each, scaled), so a seeded
    ``rng`` always gives the same sequence. Returns two ``(3,)`` arrays (m, m/s).
    """
    if not isinstance(rng, np.random.Generator):
        raise DisturbanceError(f"rng: must be a numpy.random.Generator, got {type(rng).__name__}")
    for name, value in (("sigma_p", sigma_p), ("sigma_v", sigma_v)):
        if not math.isfinite(float(value)) or float(value) < 0.0:
            raise DisturbanceError(f"{name}: must be finite and >= 0, got {value!r}")
    xi_p = float(sigma_p) * rng.standard_normal(3)
    xi_v = float(sigma_v) * rng.standard_normal(3)
    return xi_p, xi_v


def two_piece_disturbance(xi_p, xi_v, damping_c: float, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Accelerations ``w1`` over ``[0, Δ/2)`` and ``w2`` over ``[Δ/2, Δ)`` that move the plant by ``xi``.

    Solves, per axis, with ``h = Δ/2`` and ``(a, d, e) = zoh_gains(c, h)``:
    ``xi_v = a d w1 + d w2`` and ``xi_p = (e + d²) w1 + e w2``, i.e.
    ``w1 = (d xi_p - e xi_v)/(d² h)``, ``w2 = ((e + d²) xi_v - a d xi_p)/(d² h)``.
    ``xi_p`` (m) and ``xi_v`` (m/s) are ``(3,)`` (or any equal shapes); returns two arrays of that
    shape in m/s². ``period_s`` must be > 0.
    """
    p = np.asarray(xi_p, dtype=float)
    v = np.asarray(xi_v, dtype=float)
    if p.shape != v.shape:
        raise DisturbanceError(f"xi_p, xi_v: shapes differ, {p.shape} and {v.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        raise DisturbanceError("xi_p, xi_v: must be finite")
    if not math.isfinite(float(period_s)) or float(period_s) <= 0.0:
        raise DisturbanceError(f"period_s: must be finite and > 0, got {period_s!r}")
    h = 0.5 * float(period_s)
    a, d, e = zoh_gains(damping_c, h)
    det = d * d * h
    w1 = (d * p - e * v) / det
    w2 = ((e + d * d) * v - a * d * p) / det
    return w1, w2
