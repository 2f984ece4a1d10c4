"""Process noise of the truth simulator: discrete draws added to the state.

The plant (docs/design.md, 'Plant') is, per axis,

.. math::

    \\dot p = v, \\qquad \\dot v = u - c\\,v + w(t),

and the companion's model of it is the exact zero-order-hold discretisation over a control period
``Δ`` plus an additive discrete noise,

.. math::

    x^+ = A(Δ)\\,x + B(Δ)\\,u + \\xi, \\qquad
    \\xi = (\\xi_p, \\xi_v) \\sim N\\big(0, \\operatorname{diag}(\\sigma_p^2 I_3, \\sigma_v^2 I_3)\\big).

The truth simulator adds the discrete noise to JSBSim's state directly, as a state increment
(:meth:`sim.jsbsim_plant.JSBSimPlant.perturb`) at the end of every frame of ``δ`` seconds (100 ms by
default), drawn with the per-frame covariance ``(δ/Δ) diag(σp² I₃, σv² I₃)``, the same ``Q(δ)`` the
companion's filter assumes between two readings. Over a control period the increments add up to
``ξ ~ N(0, diag(σp², σv²))``.

(An earlier version realised ``ξ`` once per period as a piecewise-constant acceleration. That is
exact at the period's ends, but a 1 m position increment with only 0.1 m/s of velocity increment
needs about 4 m/s² for half a period and -4 m/s² for the other half, so the velocity swings by
about 2 m/s inside the period: the 10 Hz velocity sensor saw those swings, which no filter using
the discrete model could explain, and closed-loop flights lost their position by hundreds of
metres.)

Usage::

    from dualnav.sim.disturbance import draw_process_noise
    xi_p, xi_v = draw_process_noise(rng, sigma_p=1.0 * (0.1 / 1.0) ** 0.5, sigma_v=0.1 * (0.1 / 1.0) ** 0.5)
    plant.perturb(np.concatenate([xi_p, xi_v]))
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "DisturbanceError",
    "draw_process_noise",
]

class DisturbanceError(ValueError):
    """A noise level, damping or period that the disturbance cannot use; the message names it."""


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

