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
  read from a fixed-size window around the cloud (:mod:`companion.field_window`) by a compiled CasADi
  function of the scenario points (:class:`companion.field_window_function.WindowMoments`): the solver's
  size and build time do not depend on the map's;
- the cost is the policy's stage terms (:class:`companion.mpc_fisher.FisherDriftMpc`,
  :class:`companion.mpc_fisher_distance.FisherDistanceMpc`) plus ``w_eco Σ_i ‖u_i‖²/U_max²``, subject to
  ``‖u_i‖ ≤ U_max`` and the policy's own constraints.

The NLP is built once per flight (a CasADi SX graph around the field's function, Ipopt with a limited-memory
Hessian) with the scenarios, ``x̂``, ``J_0``, the normalisers and the policy's own parameters as parameters,
and warm-started from the previous plan shifted by one step. A solve that fails, runs out of its budget
(Ipopt's 100 iterations; in real time also the wall-clock ``solve_deadline_s``, ``solve_budget``) or
returns a ``u0`` the policy's own check refuses is reported as a failure, and the service applies ``α(x̂)``.

The solver is Ipopt (MUMPS) with a limited-memory Hessian (20 pairs, the extended augmented system) on a
graph that uses the scenarios' independence (:meth:`ScenarioMpc._problem`: the controls' common effect
added to parameter free trajectories, the field read once on all ``N_s T`` points, each scenario's
recursion one SX function mapped over the scenarios, the drift constraint one SX call), ``calc_lam_p =
False``. Other graphs, fields, Hessians, solvers and C code generation were measured
(``benchmarks/mpc_solver_variants.py``, timed by ``benchmarks/bench_mpc.py --variants``) and are kept there.
"""

from __future__ import annotations

import logging
import time

import casadi
import numpy as np

from dualnav.companion.fisher import casadi_g_fish, casadi_information_step, g_fish, initial_information
from dualnav.companion.field_window import InformationWindow, window_cells
from dualnav.companion.field_window_function import WindowMoments
from dualnav.companion import field_window_kernels, scenario_criterion_kernels
from dualnav.companion.scenario_criterion_function import ScenarioCriteria
from dualnav.companion.information_field import casadi_moment_measurement_information, field_levels, stage_distance_m
from dualnav.companion.ipopt_budget import ipopt_budget_options, ipopt_failure_cause
from dualnav.companion.localisation import Localisation
from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.particle_filter import Posterior
from dualnav.companion.plant_model import PlantModel, discretise
from dualnav.companion.policy_result import PolicyResult
from dualnav.companion.resampling import systematic_resample
from dualnav.missions.schema import PolicySpec

__all__ = ["ScenarioMpc", "PREPARATION_RESERVE_S", "INFORMATION_AVERAGES",
           "scenario_horizontal_criterion", "scenario_position_criterion", "scenario_horizontal_covariance_step",
           "scenario_position_covariance_step"]

log = logging.getLogger(__name__)

#: How the scenarios enter the information term: ``"information"`` (the paper: one
#: recursion on the scenario-averaged information, cost ``g_fish(J_i)``), ``"criterion"`` (each
#: scenario its own recursion on ``(n, e, d)``, cost the scenarios' mean ``tr([J_l⁻¹]_ne)``) or
#: ``"criterion-horizontal"`` (the same on ``(n, e)`` alone, which credits a constant slope).
INFORMATION_AVERAGES = ("information", "criterion", "criterion-horizontal")

#: Wall time kept for a step's work outside Ipopt under the ``"wall"`` budget (s): at most two of the field's
#: window levels recomputed (~35 ms each, measured on jacksboro) and the scenarios drawn (<1 ms), with margin.
PREPARATION_RESERVE_S = 0.1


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


def _symmetric_inverse_3(a, b, c, d, e, f):
    """``[[a, b, c], [b, d, e], [c, e, f]]⁻¹`` as its 6 entries ``(nn, ne, nd, ee, ed, dd)``, by cofactors."""
    c_aa, c_ab, c_ac = d * f - e * e, c * e - b * f, b * e - c * d
    c_dd, c_de, c_ff = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c_aa + b * c_ab + c * c_ac
    return c_aa / det, c_ab / det, c_ac / det, c_dd / det, c_de / det, c_ff / det


def scenario_position_covariance_step(p_nn, p_ne, p_nd, p_ee, p_ed, p_dd, q, k, m_n, m_e, m_nn, m_ne, m_ee):
    """:func:`scenario_position_criterion` carried on the covariance ``P = J⁻¹`` (arrays, numpy or CasADi):
    ``P⁺ = ((P + q I₃)⁻¹ + k [[M, m], [mᵀ, 1]])⁻¹``; returns ``(P⁺ entries, tr([P⁺]_ne))``.

    Two 3×3 inverses per stage instead of three: the J form inverts ``J`` at the start of a stage, which is
    the inverse the previous stage ended with."""
    w = _symmetric_inverse_3(p_nn + q, p_ne, p_nd, p_ee + q, p_ed, p_dd + q)
    inv = _symmetric_inverse_3(w[0] + k * m_nn, w[1] + k * m_ne, w[2] + k * m_n, w[3] + k * m_ee, w[4] + k * m_e,
                               w[5] + k)
    return (*inv, inv[0] + inv[3])


def scenario_horizontal_covariance_step(p_nn, p_ne, p_ee, q, k, m_nn, m_ne, m_ee):
    """:func:`scenario_horizontal_criterion` carried on ``P = J⁻¹``: ``P⁺ = ((P + q I)⁻¹ + k M)⁻¹``; returns
    ``(P⁺ entries, tr(P⁺))``. Closed-form 2×2 inverses."""
    det_p = (p_nn + q) * (p_ee + q) - p_ne * p_ne
    a = (p_ee + q) / det_p + k * m_nn
    b = -p_ne / det_p + k * m_ne
    c = (p_nn + q) / det_p + k * m_ee
    det = a * c - b * b
    return c / det, -b / det, a / det, (a + c) / det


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
    #: The ``"criterion"`` recursion by :class:`ScenarioCriteria` (compiled) rather than as an SX function mapped
    #: over the scenarios (:meth:`_scenario_recursion`, the reference; ``benchmarks/mpc_solver_variants.py``).
    compiled_recursion = True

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
        field_window_kernels.warm_up()
        #: The field at the scenario points, a function of theirs (kept: the solver calls it).
        self._moments = WindowMoments("information_window", self._field, self.horizon * self.n_scenarios)
        scenario_criterion_kernels.warm_up()
        #: The scenarios' position recursion (``information_average = "criterion"``), compiled (kept alive likewise).
        self._criteria = ScenarioCriteria("scenario_criteria", self.n_scenarios, self.horizon,
                                          *self._recursion_constants())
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

    def _problem(self, w_eco: float, sym=casadi.SX, moments_of=None):
        """The NLP ``{x, p, f, g}`` on ``sym`` symbols; ``moments_of(north (1, P), east (1, P), field) -> (5, P)``
        evaluates the information field at ``P`` points from the symbols ``field`` of :meth:`_field_symbols`, the
        last NLP parameters (None: the window's compiled function, :class:`WindowMoments`, as flown;
        ``benchmarks/mpc_solver_variants.py`` passes others).

        The structure uses that the scenarios differ only by their start and noise, not by their controls.
        The dynamics are affine, so scenario ``l``'s state after stage ``i`` splits into a free part and
        a common controlled part,

        ``X_{i+1}^l = F_{i+1}^l + C_{i+1}``,  ``F_{i+1}^l = A F_i^l + ξ_i^l`` (``F_0^l = X_0^l``),
        ``C_{i+1} = Σ_{j≤i} A^{i-j} B u_j = Γ_{i+1} vec(u)``.

        The free parts are parameters (computed in numpy per step, :meth:`free_states`), so the graph adds
        one ``(6T × 3T)`` product to them. The field is read once, on all ``S T`` points in a row
        (scenario-major, column ``l T + i``), and each scenario's information recursion over the
        ``T`` stages is one small SX function mapped over the scenarios (:meth:`_scenario_recursion`),
        which sums their criteria per stage. The earlier graph held the same operations per stage on rows
        of ``S``: 5700 MX instructions for the cost against a few hundred now."""
        T, S = self.horizon, self.n_scenarios
        u = sym.sym("u", 3, T)
        x_hat = sym.sym("x_hat", 6)
        free = sym.sym("free", 6, S * T)  # F_{i+1}^l in column l T + i
        j0 = sym.sym("j0", 6, 6)
        scale = sym.sym("scale")
        field = self._field_symbols(sym)
        ph0 = sym.sym("ph0", 3)  # horizontal covariance of the posterior: (P_nn, P_ne, P_ee)
        pp0 = sym.sym("pp0", 6)  # position covariance of the posterior: (P_nn, P_ne, P_nd, P_ee, P_ed, P_dd)
        scale_h = sym.sym("scale_h")  # tr of the posterior's horizontal covariance
        own = self._own_symbols(sym)
        A, Q = casadi.DM(self.A), casadi.DM(self.Q)
        response = casadi.sparsify(casadi.DM(self.control_response()))
        common = casadi.reshape(casadi.mtimes(response, casadi.vec(u)), 6, T)  # C_1..C_T
        points = free[0:2, :] + casadi.repmat(common[0:2, :], 1, S)
        if moments_of is None:
            moments = self._moments(points[0, :], points[1, :])
        else:
            moments = moments_of(points[0, :], points[1, :], field)
        if self.information_average == "information":
            means = casadi.mtimes(moments, casadi.sparsify(casadi.DM(np.kron(np.ones((S, 1)), np.eye(T)) / S)))
            J = j0
            terms = []
            for i in range(T):
                info = self.stage_periods * casadi_moment_measurement_information(means[:, i], self.R)
                J = casadi_information_step(J, A, Q, info)
                terms.append(casadi_g_fish(J, self.fisher_kind) / scale)
        elif self.information_average == "criterion" and self.compiled_recursion:
            traces = self._criteria(pp0, moments)  # (1, T): Σ_l tr([J_{i+1}^l]⁻¹_ne)
            terms = [traces[0, i] / (S * scale_h) for i in range(T)]
        else:
            position = self.information_average == "criterion"
            recursion = self._scenario_recursion(position).map("scenario_information", "serial", S, [0], [0])
            traces = recursion(pp0 if position else ph0, moments)  # (1, T): Σ_l tr([J_{i+1}^l]⁻¹_ne)
            terms = [traces[0, i] / (S * scale_h) for i in range(T)]
        stage_constraints = []
        cost = 0
        for i in range(T):
            x = free[:, i::T] + casadi.repmat(common[:, i], 1, S)  # the scenarios after stage i: (6, S)
            cost += w_eco * casadi.sumsqr(u[:, i]) / self.feedback.u_max**2
            cost, constraints = self._stage_cost(cost, i, x, terms[i], own)
            stage_constraints.extend(constraints)
        constraints = [casadi.sumsqr(u[:, i]) for i in range(T)] + self._own_constraints(x_hat, u, stage_constraints)
        params = casadi.vertcat(x_hat, casadi.vec(free), casadi.vec(j0), scale, ph0, pp0, scale_h, *own, *field)
        return {"x": casadi.vec(u), "p": params, "f": cost, "g": casadi.vertcat(*constraints)}

    def _recursion_constants(self) -> tuple[float, float]:
        """``(q, k)`` of the scenarios' recursion: the position process noise over a stage, ``stage_periods/σ_alt²``."""
        return float(self.Q[0, 0]), self.stage_periods / self.R[0, 0]

    def _scenario_recursion(self, position: bool) -> casadi.Function:
        """One scenario's information recursion along the plan, an SX function
        ``(P_0 entries, moments (5, T)) -> (1, T)`` of ``tr([J_{i+1}⁻¹]_ne)``, ``i = 0..T-1``, on the covariance
        ``P = J⁻¹``: :func:`scenario_position_covariance_step` on ``(n, e, d)`` (``position``) or
        :func:`scenario_horizontal_covariance_step` on ``(n, e)``, with ``q`` the position process noise over a
        stage and ``k = stage_periods/σ_alt²``."""
        T = self.horizon
        moments = casadi.SX.sym("moments", 5, T)
        q, k_alt = self._recursion_constants()
        p0 = casadi.SX.sym("p0", 6 if position else 3)
        entries = [p0[i] for i in range(p0.shape[0])]
        traces = []
        for i in range(T):
            m = [moments[r, i] for r in range(5)]
            if position:
                e = entries
                *entries, trace = scenario_position_covariance_step(e[0], e[1], e[2], e[3], e[4], e[5], q, k_alt,
                                                                    m[0], m[1], m[2], m[3], m[4])
            else:
                e = entries
                *entries, trace = scenario_horizontal_covariance_step(e[0], e[1], e[2], q, k_alt, m[2], m[3], m[4])
            traces.append(trace)
        return casadi.Function("scenario_recursion", [p0, moments], [casadi.horzcat(*traces)])

    def control_response(self) -> np.ndarray:
        """``Γ`` (6T, 3T): ``C_{i+1} = Σ_{j≤i} A^{i-j} B u_j`` stacked for ``i = 0..T-1`` from ``vec(u)`` (column-major
        ``(3, T)``: ``u_j`` at rows ``3j..3j+2``)."""
        T = self.horizon
        gamma = np.zeros((6 * T, 3 * T))
        power = np.eye(6)
        blocks = []
        for _ in range(T):
            blocks.append(power @ self.B)
            power = self.A @ power
        for i in range(T):
            for j in range(i + 1):
                gamma[6 * i:6 * i + 6, 3 * j:3 * j + 3] = blocks[i - j]
        return gamma

    def free_states(self, x0: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """The scenarios' free states ``F_{i+1}^l = A F_i^l + ξ_i^l`` from ``F_0 = x0`` (6, S) and the stage noises
        (6, S T; stage ``i`` in columns ``i S .. i S + S - 1``): (6, S T), scenario-major (column ``l T + i``)."""
        T, S = self.horizon, self.n_scenarios
        free = np.empty((6, S, T))
        x = np.asarray(x0, dtype=float)
        for i in range(T):
            x = self.A @ x + noise[:, i * S:(i + 1) * S]
            free[:, :, i] = x
        return free.reshape(6, S * T)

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

    def _field_symbols(self, sym) -> list:
        """The field's NLP parameters (symbols), last in the parameter vector: none for the compiled window
        function, whose coefficients are its own state (``benchmarks/mpc_solver_variants.py`` has others)."""
        return []

    def _parameters(self, posterior: Posterior, step_parameters: np.ndarray, blur_floor_m: float = 0.0):
        """Point the field's window at the cloud, then return the NLP's parameter vector (this step's
        ``step_parameters``, then the field's: none here).

        The blur is ``b = information_blur × σ_h`` (σ_h the cloud's horizontal std per axis), clamped to the
        field's levels; the window is re-centred or re-levelled when needed (:meth:`InformationWindow.update`).
        """
        self._update_field(posterior, blur_floor_m)
        return step_parameters

    def _update_field(self, posterior: Posterior, blur_floor_m: float) -> list[int]:
        """:meth:`InformationWindow.update` for this posterior; returns the slots recomputed."""
        cov = np.asarray(posterior.cov, dtype=float)
        sigma_h = float(np.sqrt(max(0.5 * (cov[0, 0] + cov[1, 1]), 0.0)))
        return self._field.update(np.asarray(posterior.mean, dtype=float)[:2], sigma_h,
                                  max(self.information_blur * sigma_h, blur_floor_m))

    def _build(self, w_eco: float, solve_deadline_s: float):
        """The solver. Ipopt's options (measured, ``benchmarks/bench_mpc.py``): an L-BFGS
        history of 20 pairs instead of 6 (14.9 instead of 18.5 iterations on average, p95 25 instead of 33)
        and the step from one factorisation of the extended augmented system instead of Sherman-Morrison
        updates over the history (``limited_memory_aug_solver = "extended"``: Ipopt's own time per
        iteration 0.8 instead of 1.2 ms)."""
        T, S = self.horizon, self.n_scenarios
        options = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                   "ipopt.hessian_approximation": "limited-memory", "ipopt.limited_memory_max_history": 20,
                   "ipopt.limited_memory_aug_solver": "extended", "ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-4,
                   "ipopt.max_iter": 100,
                   **ipopt_budget_options(self.solve_budget, solve_deadline_s, PREPARATION_RESERVE_S),
                   "calc_lam_p": False}  # the parameters' multipliers are never used
        self._ubg = np.concatenate([np.full(T, self.feedback.u_max**2 * (1 - 1e-6)), self._own_upper_bounds()])
        started = time.perf_counter()
        solver = self._nlp_solver(self.name.replace("-", "_") + "_mpc", self._problem(w_eco), options)
        log.info("%s MPC built in %.2f s (T=%d x %d periods, N_s=%d)", self.name, time.perf_counter() - started, T,
                 self.stage_periods, S)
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
        position = cov[:3, :3] + 1e-6 * np.eye(3)
        params = self._parameters(posterior, np.concatenate([
            x_hat, self.free_states(x0, noise).ravel(order="F"), j0.ravel(order="F"),
            [scale, horizontal[0, 0], horizontal[0, 1], horizontal[1, 1], position[0, 0], position[0, 1],
             position[0, 2], position[1, 1], position[1, 2], position[2, 2],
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
