"""The zero-order-hold gains of the plant, shared by the vehicle and the companion.

Per axis the plant is ``p' = v``, ``v' = u - c v`` (plus noise). Holding ``u`` constant over an interval
``h`` and writing ``a = exp(-c h)``:

.. math::

    v^+ = a\\,v + d\\,u, \\qquad p^+ = p + d\\,v + e\\,u, \\qquad
    d = \\frac{1 - a}{c} = h\\,\\varphi_1(c h), \\qquad e = \\frac{h - d}{c} = h^2\\,\\varphi_2(c h),

with ``φ₁(x) = (1 - e⁻ˣ)/x`` and ``φ₂(x) = (x - 1 + e⁻ˣ)/x²``, evaluated by their Taylor series near
``x = 0``: no division by ``c``, exact for the double integrator (``c = 0``: ``d = h``, ``e = h²/2``).
The vehicle's JSBSim plant (:mod:`dualnav.sim.jsbsim_plant`) and the companion's model
(:mod:`dualnav.companion.plant_model`) are built on the same three numbers, so that the two sides can never
disagree on the discretisation. Pure mathematics: it lives in ``link`` because both sides may import it.
"""

from __future__ import annotations

import math

__all__ = ["phi1", "phi2", "zoh_gains"]

# Below this |x| the phi functions use their Taylor series: the truncation error (x^6/7! for phi_1,
# x^6/8! for phi_2) is below 1e-16 there, and the direct formulas lose at most ~2 eps/x of relative
# accuracy above it.
_SERIES_THRESHOLD = 1e-2


def phi1(x: float) -> float:
    """``φ₁(x) = (1 - exp(-x))/x``, with ``φ₁(0) = 1``."""
    if abs(x) < _SERIES_THRESHOLD:
        # sum_k (-x)^k / (k+1)!
        return 1.0 - x / 2.0 + x**2 / 6.0 - x**3 / 24.0 + x**4 / 120.0 - x**5 / 720.0
    return -math.expm1(-x) / x


def phi2(x: float) -> float:
    """``φ₂(x) = (x - 1 + exp(-x))/x²``, with ``φ₂(0) = 1/2``."""
    if abs(x) < _SERIES_THRESHOLD:
        # sum_k (-x)^k / (k+2)!
        return 0.5 - x / 6.0 + x**2 / 24.0 - x**3 / 120.0 + x**4 / 720.0 - x**5 / 5040.0
    return (x + math.expm1(-x)) / (x * x)


def zoh_gains(damping_c: float, interval_s: float) -> tuple[float, float, float]:
    """``(a, d, e) = (exp(-c h), h φ₁(c h), h² φ₂(c h))`` for ``c = damping_c >= 0`` and ``h = interval_s >= 0``
    (module docstring); ValueError if either is negative or not finite."""
    c = float(damping_c)
    h = float(interval_s)
    if not math.isfinite(c) or c < 0.0:
        raise ValueError(f"damping_c: must be a finite number >= 0 (got {damping_c!r})")
    if not math.isfinite(h) or h < 0.0:
        raise ValueError(f"dt_s: must be a finite number >= 0 (got {interval_s!r})")
    x = c * h
    return math.exp(-x), h * phi1(x), h * h * phi2(x)
