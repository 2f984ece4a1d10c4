r"""The stochastic drift constraint on the first control (derived; docs/design.md, 'Lyapunov drift').

Stopping-point noise
--------------------
The plant (docs/design.md, 'Plant') over one control period ``Δ`` is ``x+ = A x + B u + ξ`` with
``ξ = (ξ_p, ξ_v) ~ N(0, diag(σ_p² I3, σ_v² I3))``, ``a = exp(-c Δ)``, ``d_u = (1 - a)/c``:

.. math::

    p^+ = p + d_u v + \frac{Δ - d_u}{c} u + ξ_p, \qquad v^+ = a v + d_u u + ξ_v.

In stopping-point coordinates ``z = p + v/c - p*`` (:func:`companion.lyapunov.stopping_point_error`),
using ``d_u + a/c = 1/c`` and ``(Δ - d_u)/c + d_u/c = Δ/c = b_z``:

.. math::

    z^+ = z + b_z u + w_z, \qquad w_z = ξ_p + ξ_v / c, \qquad w_v = ξ_v,

so the noise of ``s(x) = ||z|| + κ||v||`` per step is bounded by ``||w_z|| + κ||w_v||``.

Drift bound of the stabilising feedback
---------------------------------------
With ``u = α(x) = -(1/b_z) sat_r(z)`` and ``x ∉ C = {s <= R}`` the triangle inequality gives
``s(x+) <= s(x) - ρ r + ||w_z|| + κ||w_v||`` (``ρ = 1 - κ d_u/b_z``), hence for
``V = exp(θ s)``

.. math::

    \frac{E[V(x^+)]}{V(x)} \le λ_{min} = e^{-θ ρ r}\, M(θ), \qquad
    M(θ) = E\, e^{θ(\|w_z\| + κ\|w_v\|)}.

The drift constraint
--------------------
For ``λ ∈ [λ_min, 1)`` and ``N_dr`` fixed samples ``ξ̃_ℓ`` (common random numbers: the same samples
at every solver iteration and every step), the first control ``u0`` must satisfy

.. math::

    \mathrm{logsumexp}_ℓ\big(θ s(A x̂ + B u_0 + ξ̃_ℓ)\big) - \log N_{dr} - θ s(x̂) \le \log λ .

The left-hand side is convex in ``u0`` (``s`` is convex and affine maps and logsumexp preserve
convexity); ``α(x̂)`` satisfies it up to the sampling error of ``N_dr`` draws, so it is the initial
guess and the fallback of the MPC.

Usage::

    from dualnav.companion.drift import DriftConstraint
    drift = DriftConstraint.from_parameters(target, 0.1, 1.0, 2.0, 20.0, None, 0.2, 0.9, 1.0, 0.1, 100, rng)
    drift.satisfied(x_hat, u0)                 # x_hat (6,), u0 (3,)
    g = drift.casadi_expression(x_sym, u_sym)  # the same left-hand side, smoothed, for CasADi
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.plant_model import discretise

__all__ = [
    "DriftConstraintError",
    "stopping_point_noise",
    "noise_moment",
    "lambda_min",
    "DriftConstraint",
]

logger = logging.getLogger(__name__)


class DriftConstraintError(ValueError):
    """A drift-constraint setting that cannot work; the message names the parameter to change."""


def stopping_point_noise(xi: np.ndarray, damping_c: float) -> tuple[np.ndarray, np.ndarray]:
    """``w_z = ξ_p + ξ_v / c`` and ``w_v = ξ_v`` from the per-period process noise ``ξ``.

    xi: (..., 6) ordered ``(ξ_p, ξ_v)``; returns two arrays of shape (..., 3).
    """
    xi = np.asarray(xi, dtype=float)
    return xi[..., :3] + xi[..., 3:6] / damping_c, xi[..., 3:6]


def noise_moment(theta: float, sigma_p: float, sigma_v: float, kappa_s: float, damping_c: float,
                 rng: np.random.Generator, n_samples: int = 200_000) -> float:
    """Monte Carlo estimate of ``M(θ) = E exp(θ(||w_z|| + κ||w_v||))``.

    ``ξ_p ~ N(0, σ_p² I3)`` and ``ξ_v ~ N(0, σ_v² I3)`` independent, ``w_z = ξ_p + ξ_v/c``,
    ``w_v = ξ_v``; the estimate is ``(1/n) Σ_i exp(θ(||w_z,i|| + κ||w_v,i||))`` over ``n_samples``
    draws from ``rng`` (evaluated through logsumexp, so no overflow at large ``θ``).
    """
    xi = rng.standard_normal((int(n_samples), 6)) * np.array([sigma_p] * 3 + [sigma_v] * 3)
    w_z, w_v = stopping_point_noise(xi, damping_c)
    exponent = theta * (np.linalg.norm(w_z, axis=1) + kappa_s * np.linalg.norm(w_v, axis=1))
    return float(np.exp(logsumexp(exponent) - math.log(exponent.size)))


def lambda_min(theta: float, feedback: StabilisingFeedback, moment: float) -> float:
    """``λ_min = exp(-θ ρ r) M(θ)``: the drift factor that ``α`` guarantees outside ``C``."""
    return math.exp(-theta * feedback.rho * feedback.radius_m) * float(moment)


def _smooth_norm_casadi(y, eps: float):
    """``sqrt(||y||² + ε²)`` of a CasADi column (or row) vector."""
    import casadi

    return casadi.sqrt(casadi.sumsqr(y) + eps * eps)


@dataclass(frozen=True, eq=False)
class DriftConstraint:
    """The drift constraint of one mission: ``log_drift_ratio(x̂, u0) <= log λ``.

    Build it with :meth:`from_parameters`, which estimates ``M(θ)`` once, checks
    ``λ_min <= λ < 1`` and draws the ``N_dr`` fixed samples ``ξ̃`` (shape (N_dr, 6)) once.
    """

    feedback: StabilisingFeedback
    theta: float  # θ, 1/m
    lam: float  # λ
    moment: float  # M(θ)
    lam_min: float  # λ_min
    transition: np.ndarray  # A (6, 6)
    control: np.ndarray  # B (6, 3)
    noise_samples: np.ndarray  # ξ̃ (N_dr, 6)

    @classmethod
    def from_parameters(cls, target, damping_c: float, period_s: float, u_max: float, radius_m: float,
                        kappa_s: float | None, theta: float, lam: float, sigma_p: float, sigma_v: float,
                        n_drift_samples: int, rng: np.random.Generator,
                        n_moment_samples: int = 200_000) -> DriftConstraint:
        """Validate the settings, estimate ``M(θ)`` and ``λ_min``, draw ``ξ̃``; raises
        :class:`DriftConstraintError` (a ``ValueError``) naming the mission key to change."""
        if not (math.isfinite(theta) and theta > 0):
            raise DriftConstraintError(f"policy.fisher-drift.theta = {theta!r} must be a finite number > 0 (1/m)")
        if not (math.isfinite(sigma_p) and sigma_p >= 0 and math.isfinite(sigma_v) and sigma_v >= 0):
            raise DriftConstraintError(f"plant.sigma_p / plant.sigma_v = {sigma_p!r}, {sigma_v!r} must be >= 0")
        if int(n_drift_samples) != n_drift_samples or n_drift_samples < 1:
            raise DriftConstraintError(f"policy.fisher-drift.n_drift_samples = {n_drift_samples!r} must be an "
                                       f"integer >= 1")
        if not (damping_c > 0):
            raise DriftConstraintError(f"plant.damping_c = {damping_c!r} must be > 0 (stopping point p + v/c)")
        feedback = StabilisingFeedback.from_parameters(target, damping_c, period_s, u_max, radius_m, kappa_s)
        moment = noise_moment(theta, sigma_p, sigma_v, feedback.kappa_s, damping_c, rng, n_moment_samples)
        lam_min = lambda_min(theta, feedback, moment)
        if lam_min >= 1.0:
            needed_r = math.log(moment) / (theta * feedback.rho)
            raise DriftConstraintError(
                f"λ_min = {lam_min:.4g} >= 1 at policy.fisher-drift.theta = {theta:g}, policy.r_m = {radius_m:g}: "
                f"raise policy.r_m above log M(θ)/(θ ρ) = {needed_r:.4g} (<= b_z U_max = {feedback.b_z * u_max:g}) "
                f"or lower policy.fisher-drift.theta")
        if not (lam_min <= lam < 1.0):
            raise DriftConstraintError(
                f"policy.fisher-drift.drift_lambda = {lam!r} must be in [λ_min, 1) = [{lam_min:.4g}, 1)")
        transition, control = discretise(damping_c, period_s)
        sigmas = np.array([sigma_p] * 3 + [sigma_v] * 3)
        noise = rng.standard_normal((int(n_drift_samples), 6)) * sigmas
        logger.info("drift constraint: M(θ=%g) = %.4f, λ_min = %.4f, λ = %g, N_dr = %d",
                    theta, moment, lam_min, lam, n_drift_samples)
        return cls(feedback, float(theta), float(lam), moment, lam_min, transition, control, noise)

    @property
    def log_lambda(self) -> float:
        """``log λ``: the right-hand side of the constraint."""
        return math.log(self.lam)

    @property
    def progress_per_step_m(self) -> float:
        """``-log(λ)/θ``: the guaranteed mean decrease of ``s`` per step, metres."""
        return -math.log(self.lam) / self.theta

    def log_drift_ratio(self, x_hat: np.ndarray, u0: np.ndarray) -> float:
        """``logsumexp_ℓ(θ s(A x̂ + B u0 + ξ̃_ℓ)) - log N_dr - θ s(x̂)``: the sampled ``log E[V+]/V``.

        x_hat: (6,); u0: (3,).
        """
        x_hat = np.asarray(x_hat, dtype=float)
        mean_next = self.transition @ x_hat + self.control @ np.asarray(u0, dtype=float)
        exponents = self.theta * self.feedback.s(mean_next + self.noise_samples)  # (N_dr,)
        return float(logsumexp(exponents) - math.log(exponents.size) - self.theta * self.feedback.s(x_hat))

    def satisfied(self, x_hat: np.ndarray, u0: np.ndarray) -> bool:
        """``log_drift_ratio(x̂, u0) <= log λ``."""
        return self.log_drift_ratio(x_hat, u0) <= self.log_lambda

    def casadi_function(self, eps_m: float = 1e-3):
        """:meth:`casadi_expression` as an SX ``Function`` ``(x̂ (6), u0 (3)) -> drift``: one call node in an MX
        graph (and inlined in an SX one) instead of ~1500 MX instructions for the ``N_dr`` samples' norms."""
        import casadi

        x_hat, u0 = casadi.SX.sym("x_hat", 6), casadi.SX.sym("u0", 3)
        return casadi.Function("drift", [x_hat, u0], [self.casadi_expression(x_hat, u0, eps_m)])

    def casadi_expression(self, x_hat_sym, u0_sym, eps_m: float = 1e-3):
        """The left-hand side of the constraint as a CasADi expression (SX or MX).

        Every norm is smoothed as ``sqrt(||·||² + ε²)``, so each ``s`` exceeds the exact one by at
        most ``ε(1 + κ)`` and the result differs from :meth:`log_drift_ratio` by at most
        ``2 θ ε (1 + κ)``. The logsumexp is shifted by ``θ s̃(A x̂ + B u0)`` (the noise-free next
        state), which keeps every exponent bounded by ``θ(||w̃_z|| + κ||w̃_v||)`` and is exact.

        x_hat_sym: (6, 1) symbol; u0_sym: (3, 1) symbol; returns a scalar expression.
        """
        import casadi

        fb = self.feedback
        target = casadi.DM(fb.target)
        c = fb.damping_c

        def smooth_s(x):
            z = x[0:3] + x[3:6] / c - target
            return _smooth_norm_casadi(z, eps_m) + fb.kappa_s * _smooth_norm_casadi(x[3:6], eps_m)

        mean_next = casadi.mtimes(casadi.DM(self.transition), x_hat_sym) + casadi.mtimes(
            casadi.DM(self.control), u0_sym)
        shift = self.theta * smooth_s(mean_next)
        terms = [casadi.exp(self.theta * smooth_s(mean_next + casadi.DM(xi)) - shift) for xi in self.noise_samples]
        n = len(terms)
        return shift + casadi.log(casadi.sum1(casadi.vertcat(*terms))) - math.log(n) - self.theta * smooth_s(x_hat_sym)
