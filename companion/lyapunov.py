r"""Lyapunov function, stabilising feedback and target set (derived; docs/design.md, 'Lyapunov function').

The paper's literal ``V(X) = exp(||X||)`` cannot satisfy its own drift condition on the damped
double integrator, so we work in stopping-point coordinates. With the zero-order-hold plant
(``a = exp(-c Δ)``, ``d_u = (1 - a)/c``)

.. math::

    z = p + v/c - p^*, \qquad z^+ = z + b_z u + w_z, \quad b_z = Δ / c,

so ``z`` is a pure integrator driven by ``u`` while ``v`` is a stable part (``v+ = a v + d_u u``).

- stabilising policy: :math:`\alpha(x) = -\frac{1}{b_z}\,\mathrm{sat}_r(z)`,
  :math:`\mathrm{sat}_r(y) = \min(1, r/\|y\|)\,y`, admissible (``||α|| <= U_max``) when ``r <= b_z U_max``;
- Lyapunov-like function: :math:`V(x) = \exp(\theta\, s(x))`, :math:`s(x) = \|z\| + \kappa \|v\|`,
  ``0 < κ < b_z/d_u`` (default ``κ = 0.5/c``);
- target set: :math:`C = \{x : s(x) \le R\}`, :math:`R = \max(r, \rho r / (1 - a))`,
  :math:`\rho = 1 - \kappa d_u / b_z`.

All functions take a state ``x`` of shape ``(6,)`` or ``(N, 6)`` ordered ``(n, e, d, vn, ve, vd)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["StabilisingFeedback", "stopping_point_error", "lyapunov_s", "saturate", "alpha_control"]


def stopping_point_error(x: np.ndarray, target: np.ndarray, damping_c: float) -> np.ndarray:
    """``z = p + v/c - p*``: where the vehicle would stop if ``u = 0``, relative to the target.

    x: (..., 6); target: (3,); returns (..., 3).
    """
    x = np.asarray(x, dtype=float)
    return x[..., :3] + x[..., 3:6] / damping_c - np.asarray(target, dtype=float)


def lyapunov_s(x: np.ndarray, target: np.ndarray, damping_c: float, kappa_s: float) -> np.ndarray:
    """``s(x) = ||z|| + κ ||v||`` (metres); ``V = exp(θ s)``. x: (..., 6); returns (...)."""
    z = stopping_point_error(x, target, damping_c)
    v = np.asarray(x, dtype=float)[..., 3:6]
    return np.linalg.norm(z, axis=-1) + kappa_s * np.linalg.norm(v, axis=-1)


def saturate(y: np.ndarray, radius: float) -> np.ndarray:
    """``sat_r(y) = min(1, r/||y||) y`` on the last axis (``sat_r(0) = 0``)."""
    y = np.asarray(y, dtype=float)
    norm = np.linalg.norm(y, axis=-1, keepdims=True)
    scale = np.minimum(1.0, radius / np.maximum(norm, 1e-300))
    return y * scale


def alpha_control(x: np.ndarray, target: np.ndarray, damping_c: float, period_s: float, radius: float) -> np.ndarray:
    """``α(x) = -(1/b_z) sat_r(z)``, ``b_z = Δ/c``: moves the stopping point by at most ``r`` towards ``p*``.

    x: (..., 6); returns (..., 3) accelerations in m/s².
    """
    b_z = period_s / damping_c
    return -saturate(stopping_point_error(x, target, damping_c), radius) / b_z


@dataclass(frozen=True)
class StabilisingFeedback:
    """The stabilising feedback, Lyapunov function and target set for one mission.

    Build it with :meth:`from_parameters`; every quantity of the module docstring that does not need
    the noise distribution is a property here (``λ_min`` needs ``M(θ)`` and lives with the drift
    constraint).
    """

    target: np.ndarray  # (3,)
    damping_c: float
    period_s: float
    u_max: float
    radius_m: float  # r
    kappa_s: float  # κ

    @classmethod
    def from_parameters(cls, target, damping_c: float, period_s: float, u_max: float, radius_m: float,
                        kappa_s: float | None = None) -> StabilisingFeedback:
        """Check admissibility (``r <= b_z U_max``, ``0 < κ < b_z/d_u``) and build."""
        b_z = period_s / damping_c
        if not 0 < radius_m <= b_z * u_max * (1 + 1e-12):
            raise ValueError(f"policy.r_m = {radius_m:g} must be in (0, b_z U_max = {b_z * u_max:g}]")
        a = math.exp(-damping_c * period_s)
        d_u = (1 - a) / damping_c
        kappa = 0.5 / damping_c if kappa_s is None else float(kappa_s)
        if not 0 < kappa < b_z / d_u:
            raise ValueError(f"policy.kappa_s = {kappa:g} must be in (0, b_z/d_u = {b_z / d_u:.4g})")
        return cls(np.asarray(target, dtype=float).copy(), float(damping_c), float(period_s), float(u_max),
                   float(radius_m), kappa)

    @property
    def a(self) -> float:
        """Velocity decay per period, ``exp(-c Δ)``."""
        return math.exp(-self.damping_c * self.period_s)

    @property
    def d_u(self) -> float:
        """``(1 - a)/c``: velocity gain of a held acceleration over one period."""
        return (1.0 - self.a) / self.damping_c

    @property
    def b_z(self) -> float:
        """``Δ/c``: stopping-point gain of a held acceleration over one period."""
        return self.period_s / self.damping_c

    @property
    def rho(self) -> float:
        """``ρ = 1 - κ d_u / b_z``: the share of ``r`` that ``s`` is guaranteed to lose per step."""
        return 1.0 - self.kappa_s * self.d_u / self.b_z

    @property
    def target_radius_m(self) -> float:
        """``R = max(r, ρ r / (1 - a))``: radius of the target set ``C = {s <= R}``."""
        return max(self.radius_m, self.rho * self.radius_m / (1.0 - self.a))

    def control(self, x: np.ndarray) -> np.ndarray:
        """``α(x)``, shape (3,) for x (6,)."""
        return alpha_control(x, self.target, self.damping_c, self.period_s, self.radius_m)

    def s(self, x: np.ndarray) -> np.ndarray:
        """``s(x) = ||z|| + κ||v||``."""
        return lyapunov_s(x, self.target, self.damping_c, self.kappa_s)

    def in_target_set(self, x: np.ndarray) -> bool | np.ndarray:
        """``x ∈ C``, i.e. ``s(x) <= R``."""
        return self.s(x) <= self.target_radius_m
