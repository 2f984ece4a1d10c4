r"""``fisher-distance``: the authors' 2017 scenario MPC (CDC 2017), the baseline without a drift constraint,
on the shared scenario MPC of :mod:`companion.scenario_mpc`.

The cost is

.. math::

    \sum_{i=1}^{T} \Big( \frac{1}{N_s} \sum_l \frac{\|p_i^l - p^*\|^2}{D^2} + w(t)\, \text{information term}_i \Big)
    + w_{eco} \sum_{i=0}^{T-1} \frac{\|u_i\|^2}{U_{max}^2} \quad \text{s.t.} \quad \|u_i\| \le U_{max},

``D = max(‖x̂_p - p*‖, 100 m)`` the current distance to the target and ``w(t) = w_0 exp(-t/τ)``
(:meth:`FisherDistanceMpc.fisher_weight_at`; the 2017 paper needed a decreasing weight, or the vehicle settled
far from the target). Inside ``C`` it applies ``α(x̂)``, and it ignores the service's localisation verdict.
"""

from __future__ import annotations

import casadi
import numpy as np

from dualnav.companion.localisation import Localisation
from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.particle_filter import Posterior
from dualnav.companion.plant_model import PlantModel
from dualnav.companion.scenario_mpc import ScenarioMpc
from dualnav.missions.schema import FisherDistanceSpec

__all__ = ["FisherDistanceMpc", "MIN_DISTANCE_SCALE_M", "fisher_weight"]

#: The least distance normaliser ``D`` (m), so that the distance term stays bounded near the target.
MIN_DISTANCE_SCALE_M = 100.0


def fisher_weight(t_s: float, weight: float, decay_s: float) -> float:
    """The information weight ``w(t) = w_0 exp(-t/τ)``."""
    return weight * float(np.exp(-t_s / decay_s))


class FisherDistanceMpc(ScenarioMpc):
    """The ``fisher-distance`` policy: ``result = policy.step(posterior)``.

    ``scenario_settings`` are :class:`companion.scenario_mpc.ScenarioMpc`'s; the own settings' defaults are the
    mission schema's (:class:`missions.schema.FisherDistanceSpec`).
    """

    name = "fisher-distance"

    def __init__(self, feedback: StabilisingFeedback, terrain, model: PlantModel, sigma_alt_m: float,
                 sigma_vel_m_s: float, rng: np.random.Generator, *, solve_budget: str,
                 fisher_weight: float = FisherDistanceSpec.fisher_weight,
                 fisher_decay_s: float = FisherDistanceSpec.fisher_decay_s, **scenario_settings):
        self.fisher_weight = float(fisher_weight)
        self.fisher_decay_s = float(fisher_decay_s)
        super().__init__(feedback, terrain, model, sigma_alt_m, sigma_vel_m_s, rng, solve_budget=solve_budget,
                         **scenario_settings)

    def fisher_weight_at(self, t_s: float) -> float:
        """``w(t) = w_0 exp(-t/τ)`` at the posterior's time ``t_s``."""
        return fisher_weight(t_s, self.fisher_weight, self.fisher_decay_s)

    def _own_symbols(self, sym) -> list:
        return [sym.sym("fish_weight"), sym.sym("distance_scale")]  # w(t) and D

    def _stage_cost(self, cost, i: int, x, information_term, own: list) -> tuple:
        """The scenarios' mean squared distance to the target over ``D²``, then ``w(t)`` times the information."""
        fish_weight, distance_scale = own
        S = self.n_scenarios
        offsets = x[0:3, :] - casadi.repmat(casadi.DM(self.feedback.target), 1, S)
        cost += casadi.sumsqr(offsets) / (S * distance_scale**2)
        cost += fish_weight * information_term
        return cost, []

    def _own_parameter_values(self, posterior: Posterior, x_hat: np.ndarray,
                              localisation: Localisation | None) -> list[float]:
        distance = max(float(np.linalg.norm(x_hat[:3] - self.feedback.target)), MIN_DISTANCE_SCALE_M)
        return [self.fisher_weight_at(posterior.time_s), distance]
