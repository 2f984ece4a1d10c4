r"""``fisher-drift``: the dual scenario MPC of the paper, problem ``P_ex^{k,N}`` (the red curve).

At each control period, with the filter's posterior:

- draw ``N_s`` scenario initial states ``X_0^l`` from the particles (systematic resampling, so the
  scenarios have equal weights) and stage noises ``ξ_i^l ~ N(0, Q)``;
- propagate ``X_{i+1}^l = A X_i^l + B u_i + ξ_i^l`` (affine in the controls);
- information term, ``information_average``:

  - ``"information"`` (the paper, DESIGN section 7): one posterior information recursion along the
    horizon, ``J_{i+1} = (Q + A J_i^{-1} A^T)^{-1} + (1/N_s) Σ_l E[H^T R^{-1} H](X_{i+1}^l)``, from
    ``J_0`` = the inverse of the particle covariance; stage term ``g_fish(J_i)/g_fish(J_0)``;
  - ``"criterion"`` (default, measured): each scenario its own horizontal recursion
    (:func:`scenario_horizontal_criterion`), stage term ``mean_l tr(J_l⁻¹) / tr(P_0)``. The averaged
    information is satisfied once *some* scenarios are informed; the averaged criterion wants all of
    them informed, which is what moves the whole cloud (and so the truth) onto the relief;

  the scenario information uses the smoothed slope moments of :mod:`companion.information_field`;
- minimise

  .. math::

      \sum_{i=1}^{T} \text{information term}_i + w_{eco} \sum_{i=0}^{T-1} \frac{\|u_i\|^2}{U_{max}^2}
      \quad \text{s.t.} \quad \|u_i\| \le U_{max}, \quad
      \text{drift}(\hat x, u_0) \le \log λ \ \ (\hat x \notin C),

  the drift constraint of :class:`companion.drift.DriftConstraint` (``N_dr`` fixed samples): the
  mean of ``V = exp(θ s)`` must shrink by ``λ`` per step, which guarantees progress to the target
  while leaving a cone of directions in which the information term can steer.

Inside ``C`` the policy applies ``α(x̂)``. The NLP is built once per flight (CasADi MX, Ipopt with a
limited-memory Hessian) with the scenarios, ``x̂``, ``J_0`` and the normaliser as parameters, and
warm-started from the previous plan shifted by one step. A solve that fails, runs out of its CPU
budget or returns a ``u0`` that violates the drift constraint (checked again in numpy) is reported
as a failure, and the service applies ``α(x̂)``.
"""

from __future__ import annotations

import logging
import time

import casadi
import numpy as np

from companion.drift import DriftConstraint
from companion.fisher import (
    casadi_g_fish,
    casadi_information_step,
    g_fish,
    initial_information,
)
from companion.information_field import InformationField, casadi_moment_measurement_information
from companion.lyapunov import StabilisingFeedback
from companion.particle_filter import Posterior
from companion.plant_model import PlantModel, discretise
from companion.policy import PolicyResult
from companion.resampling import systematic_resample

__all__ = ["FisherDriftMpc", "INFORMATION_AVERAGES", "scenario_horizontal_criterion"]

#: How the scenarios enter the information term: ``"information"`` (the paper, DESIGN section 7: one
#: recursion on the scenario-averaged information, cost ``g_fish(J_i)``) or ``"criterion"`` (each
#: scenario its own horizontal recursion, cost the scenarios' mean ``tr(J_l⁻¹)``).
INFORMATION_AVERAGES = ("information", "criterion")


def scenario_horizontal_criterion(j_nn, j_ne, j_ee, q, k, m_nn, m_ne, m_ee):
    """One stage of the per-scenario horizontal information recursion (arrays, numpy or CasADi rows):

    ``P = J⁻¹``, ``J⁺ = (P + q I)⁻¹ + k M`` with ``M = [[m_nn, m_ne], [m_ne, m_ee]]`` the scenario's
    expected slope moments and ``k = n/σ_alt²`` (``n`` readings); returns ``(J⁺ entries, tr(J⁺⁻¹))``.
    Closed-form 2×2 inverses: ``[[a, b], [b, c]]⁻¹ = [[c, -b], [-b, a]] / (ac - b²)``.
    """
    det = j_nn * j_ee - j_ne * j_ne
    p_nn, p_ne, p_ee = j_ee / det + q, -j_ne / det, j_nn / det + q
    det_p = p_nn * p_ee - p_ne * p_ne
    a = p_ee / det_p + k * m_nn
    b = -p_ne / det_p + k * m_ne
    c = p_nn / det_p + k * m_ee
    return a, b, c, (a + c) / (a * c - b * b)

# ``fisher-distance`` (CDC 2017) is the same scenario MPC with ``drift=None``: no drift constraint,
# and the cost ``Σ_i mean_l ||p_i^l - p*||² / D² + w(t) g_fish(J_i)/g_fish(J_0) + w_eco ...`` with
# ``D`` the current distance to the target and ``w(t) = w_0 exp(-t/τ)`` (:meth:`FisherDriftMpc.fisher_weight_at`).

log = logging.getLogger(__name__)


class FisherDriftMpc:
    """The ``fisher-drift`` policy: ``result = policy.step(posterior)``."""

    name = "fisher-drift"

    def __init__(self, feedback: StabilisingFeedback, drift: DriftConstraint | None, terrain, model: PlantModel,
                 sigma_alt_m: float, sigma_vel_m_s: float, rng: np.random.Generator, horizon: int = 10,
                 n_scenarios: int = 20, fisher_kind: str = "A", w_eco: float = 0.1, solve_deadline_s: float = 0.5,
                 stage_periods: int = 5, fisher_weight: float = 1.0, fisher_decay_s: float = 300.0,
                 information_blur: float = 1.0, information_field: InformationField | None = None,
                 information_average: str = "criterion"):
        self.feedback = feedback
        self.drift = drift
        self.name = "fisher-drift" if drift is not None else "fisher-distance"
        self.fisher_weight = float(fisher_weight)
        self.fisher_decay_s = float(fisher_decay_s)
        self.rng = rng
        self.horizon = int(horizon)
        self.n_scenarios = int(n_scenarios)
        self.fisher_kind = fisher_kind
        # Each of the T stages holds its control for ``stage_periods`` control periods (u0 is still
        # applied for one period only and re-planned), so the horizon looks T·stage_periods periods
        # ahead; the stage's information counts one reading per period (``stage_periods`` of them).
        self.stage_periods = int(stage_periods)
        stage_s = feedback.period_s * self.stage_periods
        self.A, self.B = discretise(feedback.damping_c, stage_s)
        self.Q = model.process_noise_cov(stage_s)
        self._noise_factor = np.linalg.cholesky(self.Q)
        # One reading of each sensor per control period enters the information (a conservative choice;
        # the filter gets ten per period at 10 Hz).
        self.R = np.diag([sigma_alt_m**2, sigma_vel_m_s**2, sigma_vel_m_s**2, sigma_vel_m_s**2])
        # The scenarios' measurement information is the smoothed-moment form of companion.information_field,
        # with the smoothing b = information_blur x the cloud's horizontal std per axis (0: exact moments).
        self.information_blur = float(information_blur)
        if information_average not in INFORMATION_AVERAGES:
            raise ValueError(f"information_average: must be one of {INFORMATION_AVERAGES} (got {information_average!r})")
        self.information_average = information_average
        self._field = information_field if information_field is not None else InformationField(terrain)
        self._solver = self._build(w_eco, solve_deadline_s)
        self._warm: np.ndarray | None = None

    def _build(self, w_eco: float, solve_deadline_s: float):
        T, S = self.horizon, self.n_scenarios
        u = casadi.MX.sym("u", 3, T)
        x_hat = casadi.MX.sym("x_hat", 6)
        x0 = casadi.MX.sym("x0", 6, S)
        noise = casadi.MX.sym("noise", 6, S * T)
        j0 = casadi.MX.sym("j0", 6, 6)
        scale = casadi.MX.sym("scale")
        fish_weight = casadi.MX.sym("fish_weight")  # fisher-distance: the time-decreasing weight
        distance_scale = casadi.MX.sym("distance_scale")
        blur = casadi.MX.sym("blur")
        jh0 = casadi.MX.sym("jh0", 3)  # horizontal information of the posterior: (J_nn, J_ne, J_ee)
        scale_h = casadi.MX.sym("scale_h")  # tr of the posterior's horizontal covariance
        target = casadi.DM(self.feedback.target)
        A, B = casadi.DM(self.A), casadi.DM(self.B)
        Q = casadi.DM(self.Q)
        moments_of = self._field.casadi_function().map(S)
        x = x0
        J = j0
        jl = [casadi.repmat(jh0[k], 1, S) for k in range(3)]
        k_alt = self.stage_periods / self.R[0, 0]
        cost = 0
        for i in range(T):
            x = casadi.mtimes(A, x) + casadi.repmat(casadi.mtimes(B, u[:, i]), 1, S) + noise[:, i * S:(i + 1) * S]
            per_scenario = moments_of(x[0, :], x[1, :], casadi.repmat(blur, 1, S))  # (5, S)
            if self.information_average == "information":
                moments = casadi.sum2(per_scenario) / S
                info = self.stage_periods * casadi_moment_measurement_information(moments, self.R)
                J = casadi_information_step(J, A, Q, info)
                information_term = casadi_g_fish(J, self.fisher_kind) / scale
            else:
                *jl, trace = scenario_horizontal_criterion(*jl, self.Q[0, 0], k_alt, per_scenario[2, :],
                                                           per_scenario[3, :], per_scenario[4, :])
                information_term = casadi.sum2(trace) / (S * scale_h)
            cost += w_eco * casadi.sumsqr(u[:, i]) / self.feedback.u_max**2
            if self.drift is not None:
                cost += information_term
            else:  # CDC 2017: mean squared distance of the scenarios to the target + weighted information
                offsets = x[0:3, :] - casadi.repmat(target, 1, S)
                cost += casadi.sumsqr(offsets) / (S * distance_scale**2)
                cost += fish_weight * information_term
        constraints = [casadi.sumsqr(u[:, i]) for i in range(T)]
        if self.drift is not None:
            constraints.append(self.drift.casadi_expression(x_hat, u[:, 0]))
        params = casadi.vertcat(x_hat, casadi.vec(x0), casadi.vec(noise), casadi.vec(j0), scale, fish_weight,
                                distance_scale, blur, jh0, scale_h)
        nlp = {"x": casadi.vec(u), "p": params, "f": cost, "g": casadi.vertcat(*constraints)}
        options = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                   "ipopt.max_wall_time": solve_deadline_s, "ipopt.hessian_approximation": "limited-memory",
                   "ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-4, "ipopt.max_iter": 100}
        started = time.perf_counter()
        solver = casadi.nlpsol(self.name.replace("-", "_") + "_mpc", "ipopt", nlp, options)
        log.info("%s MPC built in %.2f s (T=%d x %d periods, N_s=%d)", self.name, time.perf_counter() - started, T,
                 self.stage_periods, S)
        self._ubg = np.full(T, self.feedback.u_max**2 * (1 - 1e-6))
        if self.drift is not None:
            # Margin on the drift bound: the smoothed CasADi form differs from the exact one by at most
            # 2 θ ε (1 + κ) (ε = 1e-3 m), and the solution is checked again against the exact numpy form.
            margin = 2.0 * self.drift.theta * 1e-3 * (1.0 + self.feedback.kappa_s) + 1e-6
            self._ubg = np.concatenate([self._ubg, [self.drift.log_lambda - margin]])
        return solver

    def fisher_weight_at(self, t_s: float) -> float:
        """``fisher-distance``'s information weight ``w(t) = w_0 exp(-t/τ)`` (the 2017 paper needed a
        decreasing weight, or the vehicle settled far from the target)."""
        return self.fisher_weight * float(np.exp(-t_s / self.fisher_decay_s))

    def step(self, posterior: Posterior) -> PolicyResult:
        start = time.perf_counter()
        x_hat = np.asarray(posterior.mean, dtype=float)
        alpha = self.feedback.control(x_hat)
        if self.feedback.in_target_set(x_hat):
            return PolicyResult(alpha, "inside_target", solve_time_s=time.perf_counter() - start)
        T, S = self.horizon, self.n_scenarios
        weights = np.asarray(posterior.weights, dtype=float)
        chosen = systematic_resample(weights / weights.sum(), self.rng, S)
        x0 = np.asarray(posterior.particles)[chosen].T  # (6, S)
        noise = self._noise_factor @ self.rng.standard_normal((6, S * T))
        j0 = initial_information(posterior.cov)
        scale = max(g_fish(j0, self.fisher_kind), 1e-9) if self.fisher_kind == "A" else 1.0
        distance = max(float(np.linalg.norm(x_hat[:3] - self.feedback.target)), 100.0)
        cov = np.asarray(posterior.cov, dtype=float)
        blur = self.information_blur * float(np.sqrt(max(0.5 * (cov[0, 0] + cov[1, 1]), 0.0)))
        horizontal = cov[:2, :2] + 1e-6 * np.eye(2)
        jh = np.linalg.inv(horizontal)
        params = np.concatenate([x_hat, x0.ravel(order="F"), noise.ravel(order="F"), j0.ravel(order="F"),
                                 [scale, self.fisher_weight_at(posterior.time_s), distance, blur,
                                  jh[0, 0], jh[0, 1], jh[1, 1], float(np.trace(horizontal))]])
        guess = self._warm if self._warm is not None else np.tile(alpha, T)
        try:
            solution = self._solver(x0=guess, p=params, lbg=-np.inf, ubg=self._ubg)
        except RuntimeError as exc:
            return PolicyResult(alpha, "fallback", success=False, status=str(exc),
                                solve_time_s=time.perf_counter() - start)
        stats = self._solver.stats()
        plan = np.asarray(solution["x"]).reshape(-1)
        u0 = plan[:3].copy()
        status = str(stats.get("return_status", ""))
        success = (bool(stats.get("success", False)) or status == "Solved_To_Acceptable_Level") and bool(
            np.all(np.isfinite(u0))) and np.linalg.norm(u0) <= self.feedback.u_max + 1e-6 and (
            self.drift is None or self.drift.satisfied(x_hat, u0))
        if success:
            self._warm = np.concatenate([plan[3:], plan[-3:]])
        else:
            self._warm = None
        return PolicyResult(u0 if success else alpha, "mpc" if success else "fallback", success=success, status=status,
                            iterations=int(stats.get("iter_count", 0)), solve_time_s=time.perf_counter() - start)
