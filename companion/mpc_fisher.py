r"""``fisher-drift``: the dual scenario MPC of the paper, problem ``P_ex^{k,N}`` (the red curve), on the shared
scenario MPC of :mod:`companion.scenario_mpc` (scenarios, their information term, the solver).

It minimises

.. math::

    \sum_{i=1}^{T} \text{information term}_i + w_{eco} \sum_{i=0}^{T-1} \frac{\|u_i\|^2}{U_{max}^2}
    \quad \text{s.t.} \quad \|u_i\| \le U_{max}, \quad
    \text{drift}(\hat x, u_0) \le \log λ \ \ (\hat x \notin C),

the drift constraint of :class:`companion.drift.DriftConstraint` (``N_dr`` fixed samples): the
mean of ``V = exp(θ s)`` must shrink by ``λ`` per step, which guarantees progress to the target
while leaving a cone of directions in which the information term can steer. A ``u0`` that violates
the drift constraint (checked again in numpy) is a failure, and the service applies ``α(x̂)``.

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
"""

from __future__ import annotations

import logging

import casadi
import numpy as np

from dualnav.companion.drift import DriftConstraint
from dualnav.companion.localisation import Localisation
from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.particle_filter import Posterior
from dualnav.companion.plant_model import PlantModel
from dualnav.companion.scenario_mpc import ScenarioMpc
from dualnav.companion.seek_set import SeekSet
from dualnav.missions.schema import FisherDriftSpec

__all__ = ["FisherDriftMpc", "NO_SEEK_SET_M", "SEEK_PINNED_STEPS", "GUIDE_WEIGHT"]

log = logging.getLogger(__name__)

#: :meth:`FisherDriftMpc.plan_seek_radius_m` when the plan is not held in the seek set.
NO_SEEK_SET_M = float("inf")
#: Control steps the plan may sit on the seek set's edge before the set grows by half the plan's reach.
SEEK_PINNED_STEPS = 30
#: Weight of the guide ``(|p̄_T - q| / (T d_stage))²`` to the nearest localising node ``q`` (companion.seek_set):
#: a plan that closes its whole reach towards ``q`` gains about as much as one stage's information term.
GUIDE_WEIGHT = 1.0


class FisherDriftMpc(ScenarioMpc):
    """The ``fisher-drift`` policy: ``result = policy.step(posterior, localisation)``.

    ``scenario_settings`` are :class:`companion.scenario_mpc.ScenarioMpc`'s; the own settings' defaults are the
    mission schema's (:class:`missions.schema.FisherDriftSpec`).
    """

    name = "fisher-drift"

    def __init__(self, feedback: StabilisingFeedback, drift: DriftConstraint, terrain, model: PlantModel,
                 sigma_alt_m: float, sigma_vel_m_s: float, rng: np.random.Generator, *, solve_budget: str,
                 seek_radius_m: float = FisherDriftSpec.seek_radius_m,
                 localised_feedback: bool = FisherDriftSpec.localised_feedback, seek_set: SeekSet | None = None,
                 seek_radius_max_m: float = FisherDriftSpec.seek_radius_max_m,
                 seek_speed_weight: float = FisherDriftSpec.seek_speed_weight, **scenario_settings):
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
        super().__init__(feedback, terrain, model, sigma_alt_m, sigma_vel_m_s, rng, solve_budget=solve_budget,
                         **scenario_settings)

    # -- the NLP's own parts --------------------------------------------------------------------------

    def _own_symbols(self, sym) -> list:
        return [sym.sym("guide", 4)]  # the guide's node (north, east), its weight and the speed reward's (0: off)

    def _stage_cost(self, cost, i: int, x, information_term, own: list) -> tuple:
        """The scenarios' mean position is held in the seek set (its squared offset a constraint, bounded per
        step); minus the speed reward, plus at the last stage the guide to localising terrain
        (:mod:`companion.seek_set`), plus the information term."""
        (guide,) = own
        T, S = self.horizon, self.n_scenarios
        target = casadi.DM(self.feedback.target)
        offset = casadi.sum2(x[0:2, :]) / S - target[0:2]
        speed = casadi.sum2(x[3:5, :]) / S
        cost -= guide[3] * casadi.sumsqr(speed) / (self.feedback.u_max / self.feedback.damping_c) ** 2
        if i == T - 1:
            cost += guide[2] * casadi.sumsqr(offset + target[0:2] - guide[0:2]) / (T * self.stage_m) ** 2
        cost += information_term
        return cost, [casadi.sumsqr(offset)]

    def _own_constraints(self, x_hat, u, stage_constraints: list) -> list:
        return [self.drift.casadi_function()(x_hat, u[:, 0]), *stage_constraints]

    def _own_upper_bounds(self) -> np.ndarray:
        # Margin on the drift bound: the smoothed CasADi form differs from the exact one by at most
        # 2 θ ε (1 + κ) (ε = 1e-3 m), and the solution is checked again against the exact numpy form.
        margin = 2.0 * self.drift.theta * 1e-3 * (1.0 + self.feedback.kappa_s) + 1e-6
        return np.concatenate([[self.drift.log_lambda - margin], np.full(self.horizon, np.inf)])

    def _own_parameter_values(self, posterior: Posterior, x_hat: np.ndarray,
                              localisation: Localisation | None) -> list[float]:
        return list(self.guide(x_hat, localisation))

    # -- the decisions around the solve ---------------------------------------------------------------

    def _mode_without_solve(self, x_hat: np.ndarray, localisation: Localisation | None) -> str | None:
        """Inside ``C`` unless seeking; at the return deadline; localised with ``localised_feedback``."""
        seeking = localisation is not None and localisation.seeking
        if bool(self.feedback.in_target_set(x_hat)) and not seeking:
            return "inside_target"
        if localisation is not None and localisation.returning:  # fly to the target with the fix there is
            return "returning"
        if localisation is not None and not seeking and self.localised_feedback:
            return "localised"
        return None

    def _blur_floor_m(self, localisation: Localisation | None) -> float:
        return self.relocalise_blur_m(localisation)

    def _upper_bounds(self, x_hat: np.ndarray, localisation: Localisation | None) -> np.ndarray:
        """The drift bound released where the drift does not bind; the seek set's radius while held in it."""
        T = self.horizon
        drift_active = self.drift_active(x_hat, localisation)
        seek_radius = self.plan_seek_radius_m(x_hat, localisation)
        ubg = self._ubg
        if not drift_active or seek_radius < NO_SEEK_SET_M:
            ubg = ubg.copy()
            if not drift_active:
                ubg[T] = np.inf
            if seek_radius < NO_SEEK_SET_M:
                ubg[T + 1:] = (seek_radius + 0.5 * self.stage_m) ** 2
        return ubg

    def _u0_cause(self, x_hat: np.ndarray, u0: np.ndarray, localisation: Localisation | None) -> str:
        if self.drift_active(x_hat, localisation) and not self.drift.satisfied(x_hat, u0):
            return "drift_check"
        return ""

    def _after_success(self, x_hat: np.ndarray, plan: np.ndarray, localisation: Localisation | None) -> None:
        seeking = localisation is not None and localisation.seeking
        self._track_pinning(x_hat, plan, self.plan_seek_radius_m(x_hat, localisation), seeking)

    def relocalise_blur_m(self, localisation: Localisation | None) -> float:
        """The least blur of the field while the filter *re*-localises (it was localised once, or the
        estimate is in ``C`` unlocalised) without a guide (no seek set, or no localising terrain in it):
        half the seek radius. The cloud is compact then, so the blur of ``information_blur × σ_h`` would
        show the plan only the flat ground around it, with zero gradient (measured on lake-ridge-west: in
        ``C`` with 2σ = 61 m over the water, the vehicle hovered for 1100 s while the ridge 0.9 km away
        could have relocalised it). With a guide, 0: the guide leads to the relief, and a field blurred
        wider than the cloud credits flat ground near relief with the relief's information
        (:mod:`companion.seek_set`). 0 also for the first search (it keeps its blur)."""
        if localisation is None or not localisation.relocalising:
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
        if localisation is None or not localisation.seeking or self.drift_active(x_hat, localisation):
            return NO_SEEK_SET_M
        return self.seek_radius_now_m

    @property
    def seek_radius_now_m(self) -> float:
        """The seek set's radius now: ``R_seek`` plus its growth, at most ``seek_radius_max_m``."""
        return min(self.seek_radius_m + self.seek_growth_m, self.seek_radius_max_m)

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

    def drift_active(self, x_hat: np.ndarray, localisation: Localisation | None) -> bool:
        """Does the drift constraint bind ``u0``? Outside ``C`` always, except for fisher-drift while
        the filter seeks information: then only outside the seek set ``{|p̂ - p*| <= R_seek}`` (horizontal,
        :attr:`seek_radius_now_m`), so that a vehicle that reached the target's neighbourhood unlocalised
        may go to informative terrain within that radius (outside it the constraint brings it back:
        ``s ≥ |p̂ - p*|`` decreases, the drift guarantee of the larger set). The set is on the position,
        not on ``s``: ``s`` adds ``κ ||v||`` (100 m at the top speed), and a vehicle cruising along the
        edge crossed ``s = R_seek`` every few steps, each crossing another problem for the warm start
        (lake-front at 600 m cells: 65 iteration-limit fallbacks at ``s`` = 1983-2000 m)."""
        s = float(self.feedback.s(x_hat))
        if localisation is None or not localisation.seeking:
            return s > self.feedback.target_radius_m
        return s > self.feedback.target_radius_m and self._seek_distance_m(x_hat) > self.seek_radius_now_m

    def _seek_distance_m(self, x_hat) -> float:
        """``|p̂ - p*|``, horizontal (m)."""
        return float(np.hypot(*(np.asarray(x_hat, dtype=float)[:2] - self.feedback.target[:2])))
