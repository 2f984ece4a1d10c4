r"""``lq``: constrained certainty-equivalent LQ MPC on the estimate (the paper's blue curve).

At each control period, from the estimate ``x̂`` (no information term, no probing):

.. math::

    \min_{u_0..u_{T-1}} \sum_{i=0}^{T-1} \left( e_i^T Q_c e_i + u_i^T R_c u_i \right) + e_T^T P e_T,
    \quad e_i = x_i - x^*, \quad x_{i+1} = A x_i + B u_i, \quad x_0 = \hat x,
    \quad \|u_i\|^2 \le U_{max}^2,

with ``x* = (p*, 0)``, ``A, B`` the zero-order hold of one control period and ``P`` the solution of
the discrete algebraic Riccati equation for ``(A, B, Q_c, R_c)``. With that terminal cost, whenever
no input bound is active the first control is exactly the infinite-horizon LQR law
``u_0 = -K (x̂ - x*)`` (the known answer the tests check).

Scaling: ``Q_c = diag(1/L_p², 1/L_p², 1/L_p², 1/L_v², ...)`` and ``R_c = I / U_max²`` so a
position error of ``L_p`` costs as much as a full-thrust input; the defaults are ``L_p = 100 m``,
``L_v = 10 m/s``.

The solver (Ipopt through CasADi) is built once per flight with ``x̂`` as a parameter and is
warm-started from the previous solution shifted by one step. In real time each solve has a
wall-clock budget (Ipopt's ``max_wall_time`` = the mission's ``policy.solve_deadline_s``); in
lockstep only Ipopt's iteration limit (``policy.solve_budget``). A failed or late solve returns
``success = False`` and the service applies ``α(x̂)``.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import casadi
import numpy as np
import scipy.linalg

from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.particle_filter import Posterior
from dualnav.companion.plant_model import discretise
from dualnav.companion.localisation import Localisation
from dualnav.companion.ipopt_budget import ipopt_budget_options, ipopt_failure_cause
from dualnav.companion.policy_result import PolicyResult
from dualnav.missions.schema import PolicySpec

__all__ = ["LqMpc", "lqr_gain"]

log = logging.getLogger(__name__)


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Infinite-horizon discrete LQR: ``P`` solves the DARE and ``K = (R + BᵀPB)⁻¹ BᵀPA``; returns ``(K, P)``."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, P


class LqMpc:
    """The ``lq`` policy: ``result = policy.step(posterior)``. Defaults are the mission schema's
    (:class:`missions.schema.PolicySpec`); ``solve_budget`` is the resolved one (``"wall"`` or ``"iterations"``)."""

    name = "lq"

    def __init__(self, feedback: StabilisingFeedback, *, solve_budget: str, horizon: int = PolicySpec.horizon,
                 position_scale_m: float = 100.0, velocity_scale_m_s: float = 10.0,
                 solve_deadline_s: float = PolicySpec.solve_deadline_s):
        self.feedback = feedback
        self.horizon = int(horizon)
        A, B = discretise(feedback.damping_c, feedback.period_s)
        self.A, self.B = A, B
        self.Q = np.diag([1 / position_scale_m**2] * 3 + [1 / velocity_scale_m_s**2] * 3)
        self.R = np.eye(3) / feedback.u_max**2
        self.K, self.P = lqr_gain(A, B, self.Q, self.R)
        self.target_state = np.concatenate([feedback.target, np.zeros(3)])
        self.solve_budget = solve_budget
        self._solver = self._build(solve_deadline_s)
        self._warm = np.zeros(3 * self.horizon)

    def _build(self, solve_deadline_s: float):
        T = self.horizon
        u = casadi.SX.sym("u", 3, T)
        x0 = casadi.SX.sym("x0", 6)  # error state x̂ - x*
        A, B, Q, R, P = (casadi.DM(m) for m in (self.A, self.B, self.Q, self.R, self.P))
        cost: Any = 0  # an SX from the first stage on
        e = x0
        constraints = []
        for i in range(T):
            cost += casadi.bilin(Q, e, e) + casadi.bilin(R, u[:, i], u[:, i])
            constraints.append(casadi.sumsqr(u[:, i]))
            e = A @ e + B @ u[:, i]
        cost += casadi.bilin(P, e, e)
        nlp = {"x": casadi.vec(u), "p": x0, "f": cost, "g": casadi.vertcat(*constraints)}
        options: dict[str, Any] = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-8,
                   **ipopt_budget_options(self.solve_budget, solve_deadline_s)}
        return casadi.nlpsol("lq_mpc", "ipopt", nlp, options)

    def step(self, posterior: Posterior, localisation: Localisation | None = None) -> PolicyResult:
        start = time.perf_counter()
        x_hat = np.asarray(posterior.mean, dtype=float)
        if self.feedback.in_target_set(x_hat):
            return PolicyResult(self.feedback.control(x_hat), "inside_target", solve_time_s=time.perf_counter() - start)
        u_max2 = self.feedback.u_max**2
        try:
            solution = self._solver(x0=self._warm, p=x_hat - self.target_state, lbg=-np.inf, ubg=u_max2)
        except RuntimeError as exc:  # CasADi raises on evaluation errors
            return PolicyResult(self.feedback.control(x_hat), "fallback", success=False, status=str(exc),
                                solve_time_s=time.perf_counter() - start, cause="solver_error")
        stats = self._solver.stats()
        plan = np.asarray(solution["x"]).reshape(-1)
        u0 = plan[:3].copy()
        status = str(stats.get("return_status", ""))
        solved = bool(stats.get("success", False))
        success = solved and bool(np.all(np.isfinite(u0)))
        if success:
            self._warm = np.concatenate([plan[3:], plan[-3:]])  # shift by one step, repeat the last
        cause = "" if success else ("bound" if solved else ipopt_failure_cause(status))
        return PolicyResult(u0, "mpc", success=success, status=status, iterations=int(stats.get("iter_count", 0)),
                            solve_time_s=time.perf_counter() - start, cause=cause)
