"""Control policies: one verb, ``result = policy.step(posterior)``.

A policy turns the filter's posterior (mean, covariance, particles) into the acceleration to hold
over the next control period. Every policy returns a :class:`PolicyResult` carrying its own verdict
(``success``, ``status``, counters, solve time); the service decides what a failure means (it applies
``α(x̂)``, which is always admissible). Nothing silently returns a stale input.

Policies are chosen by name from :data:`POLICIES`; the MPC policies register themselves there too.
Inside the target set ``C`` every policy applies ``α(x̂)`` (no probing, as in the paper).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from companion.lyapunov import StabilisingFeedback
from companion.particle_filter import Posterior

__all__ = ["PolicyResult", "Policy", "AlphaPolicy", "POLICIES", "make_policy", "MODE_CODES"]

#: Numeric codes of the policy modes, as published in NAMED_VALUE_FLOAT ``mode``.
MODE_CODES = {"alpha": 0.0, "inside_target": 1.0, "mpc": 2.0, "fallback": 3.0}


@dataclass(frozen=True)
class PolicyResult:
    """What a policy decided for one control period.

    u_ned: (3,) acceleration in m/s², ``||u|| <= U_max``; mode: one of :data:`MODE_CODES`;
    success: the policy produced its intended control (False means the caller should fall back);
    status: solver or policy status text; iterations: solver iterations (0 for feedback laws);
    solve_time_s: wall time spent in ``step``.
    """

    u_ned: np.ndarray
    mode: str
    success: bool = True
    status: str = "ok"
    iterations: int = 0
    solve_time_s: float = 0.0


class Policy(Protocol):
    """The policy interface: a name and ``step(posterior) -> PolicyResult``."""

    name: str

    def step(self, posterior: Posterior) -> PolicyResult: ...


class AlphaPolicy:
    """Certainty-equivalent stabilising feedback: ``u = α(x̂)`` (DESIGN section 6)."""

    name = "alpha"

    def __init__(self, feedback: StabilisingFeedback):
        self.feedback = feedback

    def step(self, posterior: Posterior) -> PolicyResult:
        start = time.perf_counter()
        u = self.feedback.control(posterior.mean)
        mode = "inside_target" if self.feedback.in_target_set(posterior.mean) else "alpha"
        return PolicyResult(u_ned=u, mode=mode, solve_time_s=time.perf_counter() - start)


#: Policy factories by name: ``factory(mission, feedback, terrain) -> Policy``.
def _lq(mission, feedback, terrain) -> Policy:
    from companion.mpc_lq import LqMpc  # CasADi is imported only when an MPC flies

    return LqMpc(feedback, horizon=mission.policy.horizon, solve_deadline_s=mission.policy.solve_deadline_s)


def _fisher_drift(mission, feedback, terrain) -> Policy:
    from companion.drift import DriftConstraint
    from companion.mpc_fisher import FisherDriftMpc
    from companion.plant_model import PlantModel
    from missions import seed_streams

    p, pol = mission.plant, mission.policy
    rng = seed_streams(mission.seed)["policy"]
    drift = DriftConstraint.from_parameters(mission.target.position_ned_m, p.damping_c, p.control_period_s,
                                            p.u_max_m_s2, pol.r_m, pol.kappa_s, pol.theta, pol.drift_lambda,
                                            p.sigma_p_m, p.sigma_v_m_s, pol.n_drift_samples, rng)
    model = PlantModel.from_spec(p)
    return FisherDriftMpc(feedback, drift, terrain, model, mission.sensors.altimeter_sigma_m,
                          mission.sensors.velocity_sigma_m_s, rng, horizon=pol.horizon, n_scenarios=pol.n_scenarios,
                          fisher_kind=pol.g_fish, w_eco=pol.w_eco, stage_periods=pol.stage_periods,
                          information_blur=pol.information_blur, information_average=pol.information_average,
                          solve_deadline_s=pol.solve_deadline_s)


def _fisher_distance(mission, feedback, terrain) -> Policy:
    from companion.mpc_fisher import FisherDriftMpc
    from companion.plant_model import PlantModel
    from missions import seed_streams

    p, pol = mission.plant, mission.policy
    model = PlantModel.from_spec(p)
    return FisherDriftMpc(feedback, None, terrain, model, mission.sensors.altimeter_sigma_m,
                          mission.sensors.velocity_sigma_m_s, seed_streams(mission.seed)["policy"],
                          horizon=pol.horizon, n_scenarios=pol.n_scenarios, fisher_kind=pol.g_fish, w_eco=pol.w_eco,
                          stage_periods=pol.stage_periods, fisher_weight=pol.fisher_weight,
                          fisher_decay_s=pol.fisher_decay_s, information_blur=pol.information_blur,
                          information_average=pol.information_average, solve_deadline_s=pol.solve_deadline_s)


POLICIES: dict[str, Callable[..., Policy]] = {
    "alpha": lambda mission, feedback, terrain: AlphaPolicy(feedback),
    "lq": _lq,
    "fisher-drift": _fisher_drift,
    "fisher-distance": _fisher_distance,
}


def make_policy(name: str, mission, feedback: StabilisingFeedback, terrain) -> Policy:
    """Build the named policy once per flight (solvers are built here, not per step)."""
    try:
        factory = POLICIES[name]
    except KeyError:
        raise ValueError(f"unknown policy {name!r} (known: {', '.join(POLICIES)})") from None
    return factory(mission, feedback, terrain)
