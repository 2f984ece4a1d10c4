r"""``fisher-drift``: the dual scenario MPC of the paper, problem ``P_ex^{k,N}`` (the red curve).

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
- minimise

  .. math::

      \sum_{i=1}^{T} \text{information term}_i + w_{eco} \sum_{i=0}^{T-1} \frac{\|u_i\|^2}{U_{max}^2}
      \quad \text{s.t.} \quad \|u_i\| \le U_{max}, \quad
      \text{drift}(\hat x, u_0) \le \log λ \ \ (\hat x \notin C),

  the drift constraint of :class:`companion.drift.DriftConstraint` (``N_dr`` fixed samples): the
  mean of ``V = exp(θ s)`` must shrink by ``λ`` per step, which guarantees progress to the target
  while leaving a cone of directions in which the information term can steer.

While the filter seeks information near the target (the service's localisation verdict), the
policy seeks in the *seek set* ``{|p̂ - p*| ≤ R_seek}`` (:mod:`companion.seek_set`): there the drift
constraint is released, and instead

.. math::

    |\bar p_i - p^*|^2 \le (R_{seek} + d_{stage}/2)^2 \ (i = 1..T), \qquad
    \text{cost} \mathrel{+}= w_g \frac{|\bar p_T - q|^2}{(T d_{stage})^2}
        - w_v \sum_{i=1}^{T} \frac{|\bar v_i|^2}{v_{max}^2},

``p̄_i, v̄_i`` the scenarios' mean position and velocity, ``q`` the guide's node (the nearest localising
node, while the estimate is not on localising terrain), ``w_g`` = :data:`GUIDE_WEIGHT`, ``w_v`` =
``seek_speed_weight``; the set grows while the plan sits on its edge (:meth:`FisherDriftMpc._track_pinning`).
Once localised the policy applies ``α(x̂)``, and so it does inside ``C`` without a verdict (the paper).

The NLP is built once per flight (CasADi MX, Ipopt with a
limited-memory Hessian) with the scenarios, ``x̂``, ``J_0`` and the normaliser as parameters, and
warm-started from the previous plan shifted by one step. A solve that fails, runs out of its budget
(Ipopt's 100 iterations; in real time also the wall-clock ``solve_deadline_s``, ``solve_budget``) or
returns a ``u0`` that violates the drift constraint (checked again in numpy) is reported as a failure,
and the service applies ``α(x̂)``.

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

from dualnav.companion.drift import DriftConstraint
from dualnav.companion.fisher import casadi_g_fish, casadi_information_step, g_fish, initial_information
from dualnav.companion.field_window import SLOT_PARAMETERS, InformationWindow, window_cells
from dualnav.companion.information_field import casadi_moment_measurement_information, field_levels, stage_distance_m
from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.particle_filter import Posterior
from dualnav.companion.plant_model import PlantModel, discretise
from dualnav.companion.localisation import Localisation
from dualnav.companion.ipopt_budget import ipopt_budget_options, ipopt_failure_cause
from dualnav.companion.policy_result import PolicyResult
from dualnav.companion.seek_set import SeekSet
from dualnav.companion.resampling import systematic_resample
from dualnav.missions.schema import FisherDistanceSpec, FisherDriftSpec, PolicySpec

# The settings' defaults: class attributes of the schema's dataclasses.
_POLICY, _DRIFT, _DISTANCE = PolicySpec, FisherDriftSpec, FisherDistanceSpec

__all__ = ["FisherDriftMpc", "INFORMATION_AVERAGES", "scenario_horizontal_criterion", "scenario_position_criterion"]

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


# ``fisher-distance`` (CDC 2017) is the same scenario MPC with ``drift=None``: no drift constraint,
# and the cost ``Σ_i mean_l ||p_i^l - p*||² / D² + w(t) g_fish(J_i)/g_fish(J_0) + w_eco ...`` with
# ``D`` the current distance to the target and ``w(t) = w_0 exp(-t/τ)`` (:meth:`FisherDriftMpc.fisher_weight_at`).

log = logging.getLogger(__name__)

#: :meth:`FisherDriftMpc.plan_seek_radius_m` when the plan is not held in the seek set.
NO_SEEK_SET_M = float("inf")
#: Control steps the plan may sit on the seek set's edge before the set grows by half the plan's reach.
SEEK_PINNED_STEPS = 30
#: Weight of the guide ``(|p̄_T - q| / (T d_stage))²`` to the nearest localising node ``q`` (companion.seek_set):
#: a plan that closes its whole reach towards ``q`` gains about as much as one stage's information term.
GUIDE_WEIGHT = 1.0


class FisherDriftMpc:
    """The ``fisher-drift`` policy: ``result = policy.step(posterior)``.

    The settings' defaults are the mission schema's (:class:`missions.schema.PolicySpec` and its sub-tables),
    defined there once;
    ``solve_budget`` is the resolved one (``"wall"`` or ``"iterations"``, :meth:`PolicySpec.resolved_solve_budget`).
    """

    name = "fisher-drift"

    def __init__(self, feedback: StabilisingFeedback, drift: DriftConstraint | None, terrain, model: PlantModel,
                 sigma_alt_m: float, sigma_vel_m_s: float, rng: np.random.Generator, *, solve_budget: str,
                 horizon: int = _POLICY.horizon, n_scenarios: int = _POLICY.n_scenarios,
                 fisher_kind: str = _POLICY.g_fish, w_eco: float = _POLICY.w_eco,
                 solve_deadline_s: float = _POLICY.solve_deadline_s, stage_periods: int = _POLICY.stage_periods,
                 fisher_weight: float = _DISTANCE.fisher_weight, fisher_decay_s: float = _DISTANCE.fisher_decay_s,
                 information_blur: float = _POLICY.information_blur, information_field: InformationWindow | None = None,
                 information_average: str = _POLICY.information_average,
                 seek_radius_m: float = _DRIFT.seek_radius_m, localised_feedback: bool = _DRIFT.localised_feedback,
                 seek_set: SeekSet | None = None, seek_radius_max_m: float = _DRIFT.seek_radius_max_m,
                 seek_speed_weight: float = _DRIFT.seek_speed_weight):
        self.feedback = feedback
        self.solve_budget = solve_budget
        # With a localisation verdict (step's ``localisation``): while seeking, the drift constraint
        # holds only outside the seek set {|p - p*| <= R_seek} and the plan is kept inside it; once
        # localised, alpha flies (progress). ``seek_set`` (companion.seek_set) sizes R_seek from the
        # map and gives the guide's nodes.
        self.seek_set = seek_set
        self.seek_radius_m = float(seek_radius_m) if seek_set is None else float(seek_set.radius_m)
        # The set grows (up to seek_radius_max_m) while the plan sits on its edge (seek_radius_now_m).
        self.seek_radius_max_m = max(float(seek_radius_max_m), self.seek_radius_m)
        self.seek_growth_m = 0.0
        self._pinned_steps = 0
        self.seek_speed_weight = float(seek_speed_weight)
        self.localised_feedback = bool(localised_feedback)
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
        self._parameters = None  # the NLP's parameter vector (casadi.DM), built at the first step
        self._solver = self._build(w_eco, solve_deadline_s)
        self._warm: np.ndarray | None = None
        #: The last successful plan ``u_0 .. u_{T-1}`` (T, 3), m/s² (None before one).
        self.last_plan: np.ndarray | None = None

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
        fish_weight = sym.sym("fish_weight")  # fisher-distance: the time-decreasing weight
        distance_scale = sym.sym("distance_scale")
        field = [sym.sym("field_slots", 2 * SLOT_PARAMETERS)] + [
            sym.sym(f"field_{label}", self._field.coefficients_per_slot) for label in ("a", "b")]
        jh0 = sym.sym("jh0", 3)  # horizontal information of the posterior: (J_nn, J_ne, J_ee)
        jp0 = sym.sym("jp0", 6)  # position information of the posterior: (J_nn, J_ne, J_nd, J_ee, J_ed, J_dd)
        scale_h = sym.sym("scale_h")  # tr of the posterior's horizontal covariance
        guide = sym.sym("guide", 4)  # the guide's node (north, east), its weight and the speed reward's (0: off)
        target = casadi.DM(self.feedback.target)
        A, B = casadi.DM(self.A), casadi.DM(self.B)
        Q = casadi.DM(self.Q)
        window = self._field
        if moments_of is None:
            def field_at(north, east):
                return window.casadi_moments(north, east, *field)
        else:
            def field_at(north, east):
                return moments_of(north, east, field)
        seek_offsets = []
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
                *jp, trace = scenario_position_criterion(*jp, self.Q[0, 0], k_alt, per_scenario[0, :],
                                                         per_scenario[1, :], per_scenario[2, :],
                                                         per_scenario[3, :], per_scenario[4, :])
                information_term = casadi.sum2(trace) / (S * scale_h)
            else:
                *jl, trace = scenario_horizontal_criterion(*jl, self.Q[0, 0], k_alt, per_scenario[2, :],
                                                           per_scenario[3, :], per_scenario[4, :])
                information_term = casadi.sum2(trace) / (S * scale_h)
            cost += w_eco * casadi.sumsqr(u[:, i]) / self.feedback.u_max**2
            if self.drift is not None:  # the scenarios' mean position, held in the seek set by ubg
                offset = casadi.sum2(x[0:2, :]) / S - target[0:2]
                seek_offsets.append(casadi.sumsqr(offset))
                speed = casadi.sum2(x[3:5, :]) / S
                cost -= guide[3] * casadi.sumsqr(speed) / (self.feedback.u_max / self.feedback.damping_c) ** 2
                if i == T - 1:  # the guide to localising terrain (companion.seek_set)
                    cost += guide[2] * casadi.sumsqr(offset + target[0:2] - guide[0:2]) / (T * self.stage_m) ** 2
            if self.drift is not None:
                cost += information_term
            else:  # CDC 2017: mean squared distance of the scenarios to the target + weighted information
                offsets = x[0:3, :] - casadi.repmat(target, 1, S)
                cost += casadi.sumsqr(offsets) / (S * distance_scale**2)
                cost += fish_weight * information_term
        constraints = [casadi.sumsqr(u[:, i]) for i in range(T)]
        if self.drift is not None:
            constraints.append(self.drift.casadi_expression(x_hat, u[:, 0]))
            constraints.extend(seek_offsets)
        params = casadi.vertcat(x_hat, casadi.vec(x0), casadi.vec(noise), casadi.vec(j0), scale, fish_weight,
                                distance_scale, jh0, jp0, scale_h, guide, *field)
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

    def relocalise_blur_m(self, localisation: Localisation | None) -> float:
        """The least blur of the field while the filter *re*-localises (it was localised once, or the
        estimate is in ``C`` unlocalised) without a guide (no seek set, or no localising terrain in it):
        half the seek radius. The cloud is compact then, so the blur of ``information_blur × σ_h`` would
        show the plan only the flat ground around it, with zero gradient (measured on lake-ridge-west: in
        ``C`` with 2σ = 61 m over the water, the vehicle hovered for 1100 s while the ridge 0.9 km away
        could have relocalised it). With a guide, 0: the guide leads to the relief, and a field blurred
        wider than the cloud credits flat ground near relief with the relief's information
        (:mod:`companion.seek_set`). 0 also for the first search (it keeps its blur)."""
        if self.drift is None or localisation is None or not localisation.relocalising:
            return 0.0
        if self.seek_set is not None and np.isfinite(self.seek_set.localising_distance_m):
            return 0.0
        return 0.5 * self.seek_radius_m

    def guide(self, x_hat, localisation: Localisation | None) -> tuple[float, float, float, float]:
        """The guide's parameters ``(north, east, weight, speed weight)`` while the plan is held in the seek
        set: the nearest localising node (:meth:`companion.seek_set.SeekSet.guide_ne`) unless the estimate
        is on localising terrain, and the speed reward (``seek_speed_weight``); else zeros."""
        if self.plan_seek_radius_m(x_hat, localisation) >= NO_SEEK_SET_M:
            return 0.0, 0.0, 0.0, 0.0
        node = None if self.seek_set is None else self.seek_set.guide_ne(np.asarray(x_hat, dtype=float)[:2])
        if node is None:
            return 0.0, 0.0, 0.0, self.seek_speed_weight
        return float(node[0]), float(node[1]), GUIDE_WEIGHT, self.seek_speed_weight

    def plan_seek_radius_m(self, x_hat, localisation: Localisation | None) -> float:
        """The seek-set radius the plan is held in: ``R_seek`` while the drift constraint is released for
        seeking, else :data:`NO_SEEK_SET_M`. The constraints ``|p̄_i - p*|² ≤ (R_seek + d_stage/2)²`` on the
        scenarios' mean positions ``p̄_i`` (``d_stage`` the distance one stage flies: a margin for the
        zero-order hold, the noise's mean and braking) hold from ``|p̂ - p*| ≤ R_seek`` unless the vehicle
        is on the edge flying outwards faster than ~17 m/s (50 m of braking); then Ipopt reports the
        problem infeasible and ``α`` flies (a logged fallback). Without them the
        vehicle planned past the set's edge, the drift constraint stopped it there, and it hovered on
        the edge over flat ground (lake-front at 600 m cells, 800 s). A soft penalty in the cost was
        measured first: Ipopt hit its iteration limit on 29 % of the steps."""
        if (self.drift is None or localisation is None or not localisation.seeking
                or self.drift_active(x_hat, localisation)):
            return NO_SEEK_SET_M
        return self.seek_radius_now_m

    @property
    def seek_radius_now_m(self) -> float:
        """The seek set's radius now: ``R_seek`` plus its growth, at most ``seek_radius_max_m``."""
        return min(self.seek_radius_m + self.seek_growth_m, self.seek_radius_max_m)

    def plan_path(self, x_hat, plan) -> np.ndarray:
        """``x_{i+1} = A x_i + B u_i`` from ``x_0 = x̂`` without noise: the states ``x_1 .. x_T`` (T, 6) of ``plan``
        (``T × 3`` controls, flat or not)."""
        x = np.asarray(x_hat, dtype=float)
        path = []
        for u in np.asarray(plan, dtype=float).reshape(-1, 3):
            x = self.A @ x + self.B @ u
            path.append(x)
        return np.array(path)

    def _track_pinning(self, x_hat: np.ndarray, plan: np.ndarray, seek_radius: float, seeking: bool) -> None:
        """Grow the seek set by half the plan's reach after :data:`SEEK_PINNED_STEPS` consecutive plans
        whose noise-free mean path reaches its edge. A plan pinned to the edge wants the relief beyond it,
        and the vehicle held there hovers: its information is then of one slope, in one direction, and the
        filter's 2σ grew from 45 to 245 m over 800 s (detour seed 4). Growing the set keeps a bounded set,
        so the drift guarantee of the grown set holds."""
        if self.seek_radius_now_m >= self.seek_radius_max_m:
            return
        if seek_radius >= NO_SEEK_SET_M:  # the drift binds: on the edge band, still pinned; else not
            seeking_on_edge = seeking and self._seek_distance_m(x_hat) <= self.seek_radius_now_m + self.stage_m
            self._pinned_steps = self._pinned_steps + 1 if seeking_on_edge else 0
            return
        offsets = self.plan_path(x_hat, plan)[:, :2] - self.feedback.target[:2]
        reach = float(np.hypot(offsets[:, 0], offsets[:, 1]).max())
        self._pinned_steps = self._pinned_steps + 1 if reach >= seek_radius else 0
        if self._pinned_steps >= SEEK_PINNED_STEPS:
            self._pinned_steps = 0
            self.seek_growth_m += 0.5 * self.horizon * self.stage_m
            log.info("seek set grown to %.0f m: the plan sat on its edge for %d steps", self.seek_radius_now_m,
                     SEEK_PINNED_STEPS)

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
        if self._parameters is None:
            self._parameters = casadi.DM.zeros(n_step + self._field.n_parameters, 1)
            changed = [0, 1]
        slots = np.concatenate([step_parameters, self._field.slot_parameters()])
        self._parameters[:slots.size] = slots
        for slot in changed:
            first = slots.size + slot * n_coefficients
            self._parameters[first:first + n_coefficients] = self._field.slot_coefficients(slot)
        return self._parameters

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
        self._ubg = np.full(T, self.feedback.u_max**2 * (1 - 1e-6))
        if self.drift is not None:
            # Margin on the drift bound: the smoothed CasADi form differs from the exact one by at most
            # 2 θ ε (1 + κ) (ε = 1e-3 m), and the solution is checked again against the exact numpy form.
            margin = 2.0 * self.drift.theta * 1e-3 * (1.0 + self.feedback.kappa_s) + 1e-6
            self._ubg = np.concatenate([self._ubg, [self.drift.log_lambda - margin], np.full(T, np.inf)])
        return solver

    def _nlp_solver(self, name: str, nlp: dict, options: dict):
        """Ipopt on ``nlp`` with ``options`` (``benchmarks/mpc_solver_variants.py`` builds others)."""
        return casadi.nlpsol(name, "ipopt", nlp, options)

    def fisher_weight_at(self, t_s: float) -> float:
        """``fisher-distance``'s information weight ``w(t) = w_0 exp(-t/τ)`` (the 2017 paper needed a
        decreasing weight, or the vehicle settled far from the target)."""
        return self.fisher_weight * float(np.exp(-t_s / self.fisher_decay_s))

    def drift_active(self, x_hat: np.ndarray, localisation: Localisation | None) -> bool:
        """Does the drift constraint bind ``u0``? Outside ``C`` always, except for fisher-drift while
        the filter seeks information: then only outside the seek set ``{|p̂ - p*| <= R_seek}`` (horizontal,
        :attr:`seek_radius_now_m`), so that a vehicle that reached the target's neighbourhood unlocalised
        may go to informative terrain within that radius (outside it the constraint brings it back:
        ``s ≥ |p̂ - p*|`` decreases, the drift guarantee of the larger set). The set is on the position,
        not on ``s``: ``s`` adds ``κ ||v||`` (100 m at the top speed), and a vehicle cruising along the
        edge crossed ``s = R_seek`` every few steps, each crossing another problem for the warm start
        (lake-front at 600 m cells: 65 iteration-limit fallbacks at ``s`` = 1983-2000 m)."""
        if self.drift is None:
            return False
        s = float(self.feedback.s(x_hat))
        if localisation is None or not localisation.seeking:
            return s > self.feedback.target_radius_m
        return s > self.feedback.target_radius_m and self._seek_distance_m(x_hat) > self.seek_radius_now_m

    def _seek_distance_m(self, x_hat) -> float:
        """``|p̂ - p*|``, horizontal (m)."""
        return float(np.hypot(*(np.asarray(x_hat, dtype=float)[:2] - self.feedback.target[:2])))

    def step(self, posterior: Posterior, localisation: Localisation | None = None) -> PolicyResult:
        """The control for one period from the posterior; ``localisation`` is the service's verdict
        (:mod:`companion.localisation`; None: the paper's rule, ``α(x̂)`` inside ``C``)."""
        start = time.perf_counter()
        x_hat = np.asarray(posterior.mean, dtype=float)
        alpha = self.feedback.control(x_hat)
        in_c = bool(self.feedback.in_target_set(x_hat))
        gated = self.drift is not None and localisation is not None  # fisher-drift with a verdict
        seeking = gated and localisation.seeking
        if in_c and not seeking:
            return PolicyResult(alpha, "inside_target", solve_time_s=time.perf_counter() - start)
        if gated and localisation.returning:  # the return deadline: fly to the target with the fix there is
            return PolicyResult(alpha, "returning", solve_time_s=time.perf_counter() - start)
        if gated and not seeking and self.localised_feedback:
            return PolicyResult(alpha, "localised", solve_time_s=time.perf_counter() - start)
        drift_active = self.drift_active(x_hat, localisation)
        T, S = self.horizon, self.n_scenarios
        weights = np.asarray(posterior.weights, dtype=float)
        chosen = systematic_resample(weights / weights.sum(), self.rng, S)
        x0 = np.asarray(posterior.particles)[chosen].T  # (6, S)
        noise = self._noise_factor @ self.rng.standard_normal((6, S * T))
        j0 = initial_information(posterior.cov)
        scale = max(g_fish(j0, self.fisher_kind), 1e-9) if self.fisher_kind == "A" else 1.0
        distance = max(float(np.linalg.norm(x_hat[:3] - self.feedback.target)), 100.0)
        cov = np.asarray(posterior.cov, dtype=float)
        horizontal = cov[:2, :2] + 1e-6 * np.eye(2)
        jh = np.linalg.inv(horizontal)
        jp = np.linalg.inv(cov[:3, :3] + 1e-6 * np.eye(3))
        params = self._field_parameters(posterior, np.concatenate([
            x_hat, x0.ravel(order="F"), noise.ravel(order="F"), j0.ravel(order="F"),
            [scale, self.fisher_weight_at(posterior.time_s), distance, jh[0, 0], jh[0, 1], jh[1, 1],
             jp[0, 0], jp[0, 1], jp[0, 2], jp[1, 1], jp[1, 2], jp[2, 2], float(np.trace(horizontal)),
             *self.guide(x_hat, localisation)]]),
            blur_floor_m=self.relocalise_blur_m(localisation))
        guess = self._warm if self._warm is not None else np.tile(alpha, T)
        ubg = self._ubg
        seek_radius = self.plan_seek_radius_m(x_hat, localisation)
        if self.drift is not None and (not drift_active or seek_radius < NO_SEEK_SET_M):
            ubg = ubg.copy()
            if not drift_active:
                ubg[T] = np.inf
            if seek_radius < NO_SEEK_SET_M:
                ubg[T + 1:] = (seek_radius + 0.5 * self.stage_m) ** 2
        arguments = {"x0": guess, "p": params, "lbg": -np.inf, "ubg": ubg}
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
        elif drift_active and not self.drift.satisfied(x_hat, u0):
            cause = "drift_check"
        success = not cause
        if success:
            self.last_plan = plan.reshape(T, 3)
            self._track_pinning(x_hat, plan, seek_radius, seeking)
            self._warm = np.concatenate([plan[3:], plan[-3:]])
        else:
            self._warm = None
        return PolicyResult(u0 if success else alpha, "mpc" if success else "fallback", success=success, status=status,
                            iterations=int(stats.get("iter_count", 0)), solve_time_s=time.perf_counter() - start,
                            cause=cause)
