r"""The scenario MPC that ``fisher-drift`` and ``fisher-distance`` share: scenarios drawn from the posterior,
their information along the plan, the NLP built once per flight and solved each control period.

At each control period, with the filter's posterior:

- draw ``N_s`` scenario initial states ``X_0^l`` from the particles (systematic resampling, so the
  scenarios have equal weights) and stage noises ``ξ_i^l ~ N(0, Q)``;
- propagate ``X_{i+1}^l = A X_i^l + B u_i + ξ_i^l`` (affine in the controls);
- information term, ``information_average``:

  - ``"information"`` (the paper): one posterior information recursion along the
    horizon, ``J_{i+1} = (Q + A J_i^{-1} A^T)^{-1} + (1/N_s) Σ_l E[H^T R^{-1} H](X_{i+1}^l)``, from
    ``J_0`` = the inverse of the particle covariance; stage term ``g_fish(J_i)/g_fish(J_0)``;
  - ``"criterion"`` (default, measured): each scenario its own recursion on its position ``(n, e, d)``
    (:func:`scenario_position_criterion`), stage term ``mean_l tr([J_l⁻¹]_ne) / tr(P_0)``. The averaged
    information is satisfied once *some* scenarios are informed; the averaged criterion wants all of
    them informed, which is what moves the whole cloud (and so the truth) onto the relief. The height
    is in it because the altimeter reads ``-d - h(p)``: on a constant slope that is ``d + ∇h·p`` alone,
    so only the slope's *variation* along the path tells the horizontal position. Measured on
    lake-ridge-west at 2 km cells: an ideal linearised filter along a flown path reaches 2σ = 25 m
    without the height and 260-340 m with it, as the particle filter did; the horizontal-only
    recursion (``"criterion-horizontal"``, :func:`scenario_horizontal_criterion`, the default before)
    credited hovering on a ramp with that 25 m;

  the scenario information uses the smoothed slope moments of :mod:`companion.information_field`,
  read from a fixed-size window around the cloud whose B-spline coefficients are NLP parameters
  (:mod:`companion.field_window`): the solver's size and build time do not depend on the map's;
- the cost is the policy's stage terms (:class:`companion.mpc_fisher.FisherDriftMpc`,
  :class:`companion.mpc_fisher_distance.FisherDistanceMpc`) plus ``w_eco Σ_i ‖u_i‖²/U_max²``, subject to
  ``‖u_i‖ ≤ U_max`` and the policy's own constraints.

The NLP is built once per flight (CasADi MX, Ipopt with a limited-memory Hessian) with the scenarios,
``x̂``, ``J_0``, the normalisers, the policy's own parameters and the field window as parameters, and
warm-started from the previous plan shifted by one step. A solve that fails, runs out of its budget
(Ipopt's 100 iterations; in real time also the wall-clock ``solve_deadline_s``, ``solve_budget``) or
returns a ``u0`` the policy's own check refuses is reported as a failure, and the service applies ``α(x̂)``.

The solver is Ipopt (MUMPS) with a limited-memory Hessian on an MX graph, the field evaluated on whole
rows, ``calc_lam_p = False``. Other graphs, Hessians, solvers and C code generation were measured
(``benchmarks/mpc_solver_variants.py``, timed by ``benchmarks/bench_mpc.py --variants``) and are kept
there: none is both faster and the same solutions along a flight's warm-start chain.
"""

from __future__ import annotations

import logging
import time

import casadi
import numpy as np

from dualnav.companion.fisher import casadi_g_fish, casadi_information_step, g_fish, initial_information
from dualnav.companion.field_window import SLOT_PARAMETERS, InformationWindow, window_cells
from dualnav.companion.information_field import casadi_moment_measurement_information, field_levels, stage_distance_m
from dualnav.companion.ipopt_budget import ipopt_budget_options, ipopt_failure_cause
from dualnav.companion.localisation import Localisation
from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.particle_filter import Posterior
from dualnav.companion.plant_model import PlantModel, discretise
from dualnav.companion.policy_result import PolicyResult
from dualnav.companion.resampling import systematic_resample
from dualnav.missions.schema import PolicySpec

__all__ = ["ScenarioMpc", "INFORMATION_AVERAGES", "scenario_horizontal_criterion", "scenario_position_criterion"]

log = logging.getLogger(__name__)

#: How the scenarios enter the information term: ``"information"`` (the paper: one
#: recursion on the scenario-averaged information, cost ``g_fish(J_i)``), ``"criterion"`` (each
#: scenario its own recursion on ``(n, e, d)``, cost the scenarios' mean ``tr([J_l⁻¹]_ne)``) or
#: ``"criterion-horizontal"`` (the same on ``(n, e)`` alone, which credits a constant slope).
INFORMATION_AVERAGES = ("information", "criterion", "criterion-horizontal")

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


def scenario_position_criterion(j_nn, j_ne, j_nd, j_ee, j_ed, j_dd, q, k, m_n, m_e, m_nn, m_ne, m_ee):
    """One stage of the per-scenario position information recursion with the height (arrays, numpy or
    CasADi rows): ``P = J⁻¹``, ``J⁺ = (P + q I₃)⁻¹ + k H̄`` on ``(n, e, d)``, where the altimeter row
    ``H = -(h_n, h_e, 1)`` gives the expected ``H̄ = E[HᵀH] = [[M, m], [mᵀ, 1]]``, ``M`` the scenario's smoothed
    slope moments and ``m = (E h_n, E h_e)`` its mean slope; returns ``(J⁺ entries, tr([J⁺⁻¹]_ne))``.

    Unlike the horizontal recursion it does not credit a constant slope: the reading ``-d - h(p)`` sees only
    ``d + ∇h·p`` there, so the horizontal information is that of the slope's *variation*
    (``M - m mᵀ`` when ``d`` is unknown). Symmetric 3×3 inverses by cofactors.
    """
    def inverse(a, b, c, d, e, f):  # [[a, b, c], [b, d, e], [c, e, f]]⁻¹ as its 6 entries
        c_aa, c_ab, c_ac = d * f - e * e, c * e - b * f, b * e - c * d
        c_dd, c_de, c_ff = a * f - c * c, b * c - a * e, a * d - b * b
        det = a * c_aa + b * c_ab + c * c_ac
        return c_aa / det, c_ab / det, c_ac / det, c_dd / det, c_de / det, c_ff / det

    p_nn, p_ne, p_nd, p_ee, p_ed, p_dd = inverse(j_nn, j_ne, j_nd, j_ee, j_ed, j_dd)
    w = inverse(p_nn + q, p_ne, p_nd, p_ee + q, p_ed, p_dd + q)
    a, b, c = w[0] + k * m_nn, w[1] + k * m_ne, w[2] + k * m_n
    d, e, f = w[3] + k * m_ee, w[4] + k * m_e, w[5] + k
    inv = inverse(a, b, c, d, e, f)
    return a, b, c, d, e, f, inv[0] + inv[3]


class ScenarioMpc:
    """The shared scenario MPC (see the module docstring): ``result = policy.step(posterior, localisation)``.

    A policy derives from it and gives its stage cost (:meth:`_stage_cost`), its parameters
    (:meth:`_own_symbols`, :meth:`_own_parameter_values`), its constraints and their bounds
    (:meth:`_own_constraints`, :meth:`_own_upper_bounds`, :meth:`_upper_bounds`) and its decisions around the
    solve (:meth:`_mode_without_solve`, :meth:`_u0_cause`, :meth:`_after_success`); the defaults are a policy
    with none. The settings' defaults are the mission schema's (:class:`missions.schema.PolicySpec`);
    ``solve_budget`` is the resolved one (``"wall"`` or ``"iterations"``, :meth:`PolicySpec.resolved_solve_budget`).
    """

    name = "scenario-mpc"

    def __init__(self, feedback: StabilisingFeedback, terrain, model: PlantModel, sigma_alt_m: float,
                 sigma_vel_m_s: float, rng: np.random.Generator, *, solve_budget: str,
                 horizon: int = PolicySpec.horizon, n_scenarios: int = PolicySpec.n_scenarios,
                 fisher_kind: str = PolicySpec.g_fish, w_eco: float = PolicySpec.w_eco,
                 solve_deadline_s: float = PolicySpec.solve_deadline_s, stage_periods: int = PolicySpec.stage_periods,
                 information_blur: float = PolicySpec.information_blur,
                 information_field: InformationWindow | None = None,
                 information_average: str = PolicySpec.information_average):
        self.feedback = feedback
        self.solve_budget = solve_budget
        self.rng = rng
        self.horizon = int(horizon)
        self.n_scenarios = int(n_scenarios)
        self.fisher_kind = fisher_kind
        # Each of the T stages holds its control for ``stage_periods`` control periods (u0 is still
        # applied for one period only and re-planned), so the horizon looks T·stage_periods periods
        # ahead; the stage's information counts one reading per period (``stage_periods`` of them).
        self.stage_periods = int(stage_periods)
        stage_s = feedback.period_s * self.stage_periods
        self.stage_m = stage_distance_m(self.stage_periods, feedback.period_s, feedback.u_max, feedback.damping_c)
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
            raise ValueError(f"information_average: must be one of {INFORMATION_AVERAGES} "
                             f"(got {information_average!r})")
        self.information_average = information_average
        self._field = information_field if information_field is not None else self._window(terrain)
        self._parameters: casadi.DM | None = None  # the NLP's parameter vector, built at the first step
        self._solver = self._build(w_eco, solve_deadline_s)
        self._warm: np.ndarray | None = None
        #: The last successful plan ``u_0 .. u_{T-1}`` (T, 3), m/s² (None before one).
        self.last_plan: np.ndarray | None = None

    # -- the policy's parts (a policy with none by default) ---------------------------------------

    def _own_symbols(self, sym) -> list:
        """The policy's own NLP parameters (symbols), after the shared ones."""
        return []

    def _stage_cost(self, cost, i: int, x, information_term, own: list) -> tuple:
        """``(cost, constraints)``: the cost after stage ``i`` of the scenarios ``x`` (6, S), whose information
        term is ``information_term``, and the stage's own constraint expressions (bounded by
        :meth:`_own_upper_bounds`). Terms are added to ``cost`` one by one, in the policy's order."""
        return cost + information_term, []

    def _own_constraints(self, x_hat, u, stage_constraints: list) -> list:
        """The policy's constraints after the bounds on ``‖u_i‖²``, given the stages' own."""
        return stage_constraints

    def _own_upper_bounds(self) -> np.ndarray:
        """Upper bounds of :meth:`_own_constraints`, as built."""
        return np.zeros(0)

    def _own_parameter_values(self, posterior: Posterior, x_hat: np.ndarray,
                              localisation: Localisation | None) -> list[float]:
        """This step's values of :meth:`_own_symbols`, flattened."""
        return []

    def _mode_without_solve(self, x_hat: np.ndarray, localisation: Localisation | None) -> str | None:
        """The result's mode when ``α(x̂)`` flies without a solve (the paper: inside ``C``), else None."""
        return "inside_target" if bool(self.feedback.in_target_set(x_hat)) else None

    def _blur_floor_m(self, localisation: Localisation | None) -> float:
        """The least blur of the field this step (m)."""
        return 0.0

    def _upper_bounds(self, x_hat: np.ndarray, localisation: Localisation | None) -> np.ndarray:
        """This step's upper bounds of the constraints (the built ones by default)."""
        return self._ubg

    def _u0_cause(self, x_hat: np.ndarray, u0: np.ndarray, localisation: Localisation | None) -> str:
        """Why the policy refuses a solved, admissible ``u0`` ("" to accept it)."""
        return ""

    def _after_success(self, x_hat: np.ndarray, plan: np.ndarray, localisation: Localisation | None) -> None:
        """What the policy keeps from a successful plan (flat, ``T × 3``)."""

    # -- the shared machinery ---------------------------------------------------------------------

    def _problem(self, w_eco: float, sym=casadi.MX, moments_of=None):
        """The NLP ``{x, p, f, g}`` on ``sym`` symbols; ``moments_of(north (1, S), east (1, S), field) -> (5, S)``
        evaluates the information field at the scenarios from the field's parameters (None: the window's
        B-spline on whole rows, as flown; ``benchmarks/mpc_solver_variants.py`` passes others)."""
        T, S = self.horizon, self.n_scenarios
        u = sym.sym("u", 3, T)
        x_hat = sym.sym("x_hat", 6)
        x0 = sym.sym("x0", 6, S)
        noise = sym.sym("noise", 6, S * T)
        j0 = sym.sym("j0", 6, 6)
        scale = sym.sym("scale")
        field = [sym.sym("field_slots", 2 * SLOT_PARAMETERS)] + [
            sym.sym(f"field_{label}", self._field.coefficients_per_slot) for label in ("a", "b")]
        jh0 = sym.sym("jh0", 3)  # horizontal information of the posterior: (J_nn, J_ne, J_ee)
        jp0 = sym.sym("jp0", 6)  # position information of the posterior: (J_nn, J_ne, J_nd, J_ee, J_ed, J_dd)
        scale_h = sym.sym("scale_h")  # tr of the posterior's horizontal covariance
        own = self._own_symbols(sym)
        A, B = casadi.DM(self.A), casadi.DM(self.B)
        Q = casadi.DM(self.Q)
        window = self._field
        if moments_of is None:
            def field_at(north, east):
                return window.casadi_moments(north, east, *field)
        else:
            def field_at(north, east):
                return moments_of(north, east, field)
        stage_constraints = []
        x = x0
        J = j0
        jl = [casadi.repmat(jh0[k], 1, S) for k in range(3)]
        jp = [casadi.repmat(jp0[k], 1, S) for k in range(6)]
        k_alt = self.stage_periods / self.R[0, 0]
        cost = 0
        for i in range(T):
            x = casadi.mtimes(A, x) + casadi.repmat(casadi.mtimes(B, u[:, i]), 1, S) + noise[:, i * S:(i + 1) * S]
            per_scenario = field_at(x[0, :], x[1, :])  # (5, S)
            if self.information_average == "information":
                moments = casadi.sum2(per_scenario) / S
                info = self.stage_periods * casadi_moment_measurement_information(moments, self.R)
                J = casadi_information_step(J, A, Q, info)
                information_term = casadi_g_fish(J, self.fisher_kind) / scale
            elif self.information_average == "criterion":
                *jp, trace = scenario_position_criterion(jp[0], jp[1], jp[2], jp[3], jp[4], jp[5], self.Q[0, 0],
                                                         k_alt, per_scenario[0, :], per_scenario[1, :],
                                                         per_scenario[2, :], per_scenario[3, :], per_scenario[4, :])
                information_term = casadi.sum2(trace) / (S * scale_h)
            else:
                *jl, trace = scenario_horizontal_criterion(jl[0], jl[1], jl[2], self.Q[0, 0], k_alt,
                                                           per_scenario[2, :], per_scenario[3, :], per_scenario[4, :])
                information_term = casadi.sum2(trace) / (S * scale_h)
            cost += w_eco * casadi.sumsqr(u[:, i]) / self.feedback.u_max**2
            cost, constraints = self._stage_cost(cost, i, x, information_term, own)
            stage_constraints.extend(constraints)
        constraints = [casadi.sumsqr(u[:, i]) for i in range(T)] + self._own_constraints(x_hat, u, stage_constraints)
        params = casadi.vertcat(x_hat, casadi.vec(x0), casadi.vec(noise), casadi.vec(j0), scale, jh0, jp0, scale_h,
                                *own, *field)
        return {"x": casadi.vec(u), "p": params, "f": cost, "g": casadi.vertcat(*constraints)}

    def _window(self, terrain) -> InformationWindow:
        """The field's window, sized by the physics of the plan (:mod:`companion.information_field`): the blur
        floor is the distance one stage flies, the window covers the plan's reach, a re-centring margin of
        the same length and three standard deviations of the cloud."""
        fb = self.feedback
        stage = stage_distance_m(self.stage_periods, fb.period_s, fb.u_max, fb.damping_c)
        levels = field_levels(stage)
        reach = self.horizon * stage
        n_cells = window_cells(reach, reach, levels.blur_m[0], self.information_blur)
        return InformationWindow(terrain, levels, n_cells, reach)

    def plan_path(self, x_hat, plan) -> np.ndarray:
        """``x_{i+1} = A x_i + B u_i`` from ``x_0 = x̂`` without noise: the states ``x_1 .. x_T`` (T, 6) of ``plan``
        (``T × 3`` controls, flat or not)."""
        x = np.asarray(x_hat, dtype=float)
        path = []
        for u in np.asarray(plan, dtype=float).reshape(-1, 3):
            x = self.A @ x + self.B @ u
            path.append(x)
        return np.array(path)

    def _field_parameters(self, posterior: Posterior, step_parameters: np.ndarray,
                          blur_floor_m: float = 0.0) -> casadi.DM:
        """The NLP's parameter vector: this step's ``step_parameters`` then the field's (:mod:`companion.field_window`).

        The blur is ``b = information_blur × σ_h`` (σ_h the cloud's horizontal std per axis), clamped to the
        field's levels; the window is re-centred or re-levelled when needed. The vector is one ``casadi.DM``
        kept between steps, only its changed parts written (a fresh numpy vector of the field's ~10⁵ values
        costs ~10 ms to convert per solve; a slice of it, 0.2 ms).
        """
        cov = np.asarray(posterior.cov, dtype=float)
        sigma_h = float(np.sqrt(max(0.5 * (cov[0, 0] + cov[1, 1]), 0.0)))
        changed = self._field.update(np.asarray(posterior.mean, dtype=float)[:2], sigma_h,
                                     max(self.information_blur * sigma_h, blur_floor_m))
        n_step, n_coefficients = step_parameters.size, self._field.coefficients_per_slot
        parameters = self._parameters
        if parameters is None:
            parameters = self._parameters = casadi.DM.zeros(n_step + self._field.n_parameters, 1)
            changed = [0, 1]
        slots = np.concatenate([step_parameters, self._field.slot_parameters()])
        parameters[:slots.size] = slots
        for slot in changed:
            first = slots.size + slot * n_coefficients
            parameters[first:first + n_coefficients] = self._field.slot_coefficients(slot)
        return parameters

    def _build(self, w_eco: float, solve_deadline_s: float):
        T, S = self.horizon, self.n_scenarios
        nlp = self._problem(w_eco)
        options = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                   "ipopt.hessian_approximation": "limited-memory", "ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-4,
                   "ipopt.max_iter": 100, **ipopt_budget_options(self.solve_budget, solve_deadline_s),
                   "calc_lam_p": False}  # the parameters' multipliers are never used
        started = time.perf_counter()
        solver = self._nlp_solver(self.name.replace("-", "_") + "_mpc", nlp, options)
        log.info("%s MPC built in %.2f s (T=%d x %d periods, N_s=%d)", self.name, time.perf_counter() - started,
                 T, self.stage_periods, S)
        self._ubg = np.concatenate([np.full(T, self.feedback.u_max**2 * (1 - 1e-6)), self._own_upper_bounds()])
        return solver

    def _nlp_solver(self, name: str, nlp: dict, options: dict):
        """Ipopt on ``nlp`` with ``options`` (``benchmarks/mpc_solver_variants.py`` builds others)."""
        return casadi.nlpsol(name, "ipopt", nlp, options)

    def step(self, posterior: Posterior, localisation: Localisation | None = None) -> PolicyResult:
        """The control for one period from the posterior; ``localisation`` is the service's verdict
        (:mod:`companion.localisation`; None: the paper's rule, ``α(x̂)`` inside ``C``)."""
        start = time.perf_counter()
        x_hat = np.asarray(posterior.mean, dtype=float)
        alpha = self.feedback.control(x_hat)
        mode = self._mode_without_solve(x_hat, localisation)
        if mode is not None:
            return PolicyResult(alpha, mode, solve_time_s=time.perf_counter() - start)
        T, S = self.horizon, self.n_scenarios
        weights = np.asarray(posterior.weights, dtype=float)
        chosen = systematic_resample(weights / weights.sum(), self.rng, S)
        x0 = np.asarray(posterior.particles)[chosen].T  # (6, S)
        noise = self._noise_factor @ self.rng.standard_normal((6, S * T))
        j0 = initial_information(posterior.cov)
        scale = max(g_fish(j0, self.fisher_kind), 1e-9) if self.fisher_kind == "A" else 1.0
        cov = np.asarray(posterior.cov, dtype=float)
        horizontal = cov[:2, :2] + 1e-6 * np.eye(2)
        jh = np.linalg.inv(horizontal)
        jp = np.linalg.inv(cov[:3, :3] + 1e-6 * np.eye(3))
        params = self._field_parameters(posterior, np.concatenate([
            x_hat, x0.ravel(order="F"), noise.ravel(order="F"), j0.ravel(order="F"),
            [scale, jh[0, 0], jh[0, 1], jh[1, 1], jp[0, 0], jp[0, 1], jp[0, 2], jp[1, 1], jp[1, 2], jp[2, 2],
             float(np.trace(horizontal)), *self._own_parameter_values(posterior, x_hat, localisation)]]),
            blur_floor_m=self._blur_floor_m(localisation))
        guess = self._warm if self._warm is not None else np.tile(alpha, T)
        arguments = {"x0": guess, "p": params, "lbg": -np.inf, "ubg": self._upper_bounds(x_hat, localisation)}
        try:
            solution = self._solver(**arguments)
            stats = self._solver.stats()  # can raise (a null status string: the benchmarks' sqpmethod, failed QP)
        except RuntimeError as exc:
            return PolicyResult(alpha, "fallback", success=False, status=str(exc),
                                solve_time_s=time.perf_counter() - start, cause="solver_error")
        plan = np.asarray(solution["x"]).reshape(-1)
        u0 = plan[:3].copy()
        status = str(stats.get("return_status", ""))
        cause = ""
        if not (bool(stats.get("success", False)) or status == "Solved_To_Acceptable_Level"):
            cause = ipopt_failure_cause(status)
        elif not (np.all(np.isfinite(u0)) and np.linalg.norm(u0) <= self.feedback.u_max + 1e-6):
            cause = "bound"
        else:
            cause = self._u0_cause(x_hat, u0, localisation)
        success = not cause
        if success:
            self.last_plan = plan.reshape(T, 3)
            self._after_success(x_hat, plan, localisation)
            self._warm = np.concatenate([plan[3:], plan[-3:]])
        else:
            self._warm = None
        return PolicyResult(u0 if success else alpha, "mpc" if success else "fallback", success=success, status=status,
                            iterations=int(stats.get("iter_count", 0)), solve_time_s=time.perf_counter() - start,
                            cause=cause)
