"""The guard between a policy and the wire: the solve deadline and the ``α(x̂)`` fallback, applied once.

A policy's result (:class:`dualnav.companion.policy_result.PolicyResult`) is flown only if it is on time,
successful and finite. Otherwise the guard applies the stabilising feedback ``u = α(x̂)``, which is
always admissible (the Lyapunov drift condition holds for it by construction), and records why
(:data:`dualnav.link.diagnostics.FALLBACK_CAUSES`): ``deadline`` (under the ``"wall"`` solve budget,
a solve longer than ``policy.solve_deadline_s``), the policy's own cause (``iteration_limit``,
``infeasible``, ...), or ``bound`` (a control that is not a finite 3-vector). If even ``α(x̂)`` is not
finite (a broken estimate) it commands zero acceleration. Every command then goes through
:func:`wire_setpoint`, the one place the companion bounds what it sends by ``U_max``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.particle_filter import Posterior
from dualnav.companion.policy_result import PolicyResult
from dualnav.link.diagnostics import FALLBACK_CAUSES

__all__ = ["FallbackGuard", "GuardedControl", "wire_setpoint", "fallback_cause"]

log = logging.getLogger(__name__)


def wire_setpoint(u: np.ndarray, u_max: float) -> np.ndarray:
    """The acceleration exactly as it will travel: clamped to ``||u|| <= U_max (1 - 1e-6)``, then
    rounded to float32 (the field type of SET_POSITION_TARGET_LOCAL_NED).

    The filter predicts with this value until the vehicle's echo arrives, and the echo carries the
    same bits (the small margin keeps float32 rounding from pushing the norm over ``U_max``, which
    would make the vehicle clamp it), so the prediction does not depend on which of the two came
    first: a lockstep flight is bit-reproducible.
    """
    u = np.asarray(u, dtype=float)
    limit = u_max * (1.0 - 1e-6)
    norm = float(np.linalg.norm(u))
    if norm > limit:
        u = u * (limit / norm)
    return u.astype(np.float32).astype(float)


def fallback_cause(result: PolicyResult, late: bool, u: np.ndarray) -> str | None:
    """Why a step must apply ``α(x̂)`` instead of the policy's control ``u`` (None: it need not)."""
    if late:
        return "deadline"
    if not result.success:
        return result.cause if result.cause in FALLBACK_CAUSES else "solver_error"
    if u.shape != (3,) or not np.all(np.isfinite(u)):
        return "bound"
    return None


@dataclass(frozen=True)
class GuardedControl:
    """What is sent for one tick: ``u_ned`` as on the wire, the mode flown (the policy's or
    ``"fallback"``) and the fallback cause (None when the policy's control is flown)."""

    u_ned: np.ndarray
    mode: str
    cause: str | None


@dataclass
class FallbackGuard:
    """``guard.apply(result, posterior, feedback, t_s) -> GuardedControl`` (module docstring); counts
    what it did."""

    u_max_m_s2: float
    solve_budget: str  # "wall": a solve over the deadline is late; "iterations": only the solver's own limit
    solve_deadline_s: float
    fallbacks: int = 0
    policy_failures: int = 0
    deadline_misses: int = 0
    causes: dict = field(default_factory=dict)

    def apply(self, result: PolicyResult, posterior: Posterior, feedback: StabilisingFeedback, t_s: float,
              policy_name: str = "policy") -> GuardedControl:
        u = np.asarray(result.u_ned, dtype=float)
        late = self.solve_budget == "wall" and result.solve_time_s > self.solve_deadline_s
        if late:
            self.deadline_misses += 1
        cause = fallback_cause(result, late, u)
        if cause is None:
            return GuardedControl(wire_setpoint(u, self.u_max_m_s2), result.mode, None)
        self.fallbacks += 1
        if not result.success:
            self.policy_failures += 1
        self.causes[cause] = count = self.causes.get(cause, 0) + 1
        if count <= 10 or count % 100 == 0:
            log.warning("t=%.1f s: %s fallback to alpha (%s; %s, %d iterations, %.0f ms)%s", t_s, policy_name, cause,
                        result.status or "-", result.iterations, result.solve_time_s * 1000,
                        f" [{count} so far]" if count > 10 else "")
        return GuardedControl(self.keep_alive(feedback.control(posterior.mean), t_s), "fallback", cause)

    def keep_alive(self, u: np.ndarray, t_s: float | None = None) -> np.ndarray:
        """``u`` on the wire, or zero acceleration if it is not finite (a broken estimate)."""
        u = np.asarray(u, dtype=float)
        if not np.all(np.isfinite(u)):
            if t_s is not None:
                log.error("t=%.1f s: estimate is not finite; commanding zero acceleration", t_s)
            u = np.zeros(3)
        return wire_setpoint(u, self.u_max_m_s2)
