"""Control policies: one verb, ``result = policy.step(posterior)``.

A policy turns the filter's posterior (mean, covariance, particles) into the acceleration to hold
over the next control period. Every policy returns a :class:`PolicyResult` carrying its own verdict
(``success``, ``status``, counters, solve time); the service decides what a failure means (it applies
``α(x̂)``, which is always admissible). Nothing silently returns a stale input.

Policies are chosen by name from :data:`POLICIES`; the MPC policies register themselves there too.
Inside the target set ``C`` every policy applies ``α(x̂)`` (no probing, as in the paper), except
``fisher-drift`` while the filter is not localised (:mod:`companion.localisation`): the service
passes the gate's verdict as ``step(posterior, localisation)``; the other policies ignore it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from dualnav.companion.localisation import Localisation
from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.particle_filter import Posterior
from dualnav.companion.policy_result import Policy, PolicyResult

log = logging.getLogger(__name__)

__all__ = ["AlphaPolicy", "POLICIES", "make_policy"]

class AlphaPolicy:
    """Certainty-equivalent stabilising feedback: ``u = α(x̂) = -(1/b_z) sat_r(z)`` (docs/design.md, 'Lyapunov
    function')."""

    name = "alpha"

    def __init__(self, feedback: StabilisingFeedback):
        self.feedback = feedback

    def step(self, posterior: Posterior, localisation: Localisation | None = None) -> PolicyResult:
        start = time.perf_counter()
        u = self.feedback.control(posterior.mean)
        mode = "inside_target" if self.feedback.in_target_set(posterior.mean) else "alpha"
        return PolicyResult(u_ned=u, mode=mode, solve_time_s=time.perf_counter() - start)


#: Policy factories by name: ``factory(mission, feedback, terrain) -> Policy``.
def _lq(mission, feedback, terrain) -> Policy:
    from dualnav.companion.mpc_lq import LqMpc  # CasADi is imported only when an MPC flies

    return LqMpc(feedback, horizon=mission.policy.horizon, solve_deadline_s=mission.policy.solve_deadline_s,
                 solve_budget=mission.policy.resolved_solve_budget(mission.sim.mode))


def _fisher_drift(mission, feedback, terrain) -> Policy:
    from dualnav.companion.drift import DriftConstraint
    from dualnav.companion.mpc_fisher import FisherDriftMpc
    from dualnav.companion.plant_model import PlantModel
    from dualnav.missions import seed_streams

    p, pol, fd = mission.plant, mission.policy, mission.policy.fisher_drift
    rng = seed_streams(mission.seed)["policy"]
    drift = DriftConstraint.from_parameters(mission.target.position_ned_m, p.damping_c, p.control_period_s,
                                            p.u_max_m_s2, pol.r_m, pol.kappa_s, fd.theta, fd.drift_lambda,
                                            p.sigma_p_m, p.sigma_v_m_s, fd.n_drift_samples, rng)
    model = PlantModel.from_spec(p)
    return FisherDriftMpc(feedback, drift, terrain, model, mission.sensors.altimeter_sigma_m,
                          mission.sensors.velocity_sigma_m_s, rng, horizon=pol.horizon, n_scenarios=pol.n_scenarios,
                          fisher_kind=pol.g_fish, w_eco=pol.w_eco, stage_periods=pol.stage_periods,
                          information_blur=pol.information_blur, information_average=pol.information_average,
                          solve_deadline_s=pol.solve_deadline_s,
                          solve_budget=pol.resolved_solve_budget(mission.sim.mode), seek_radius_m=fd.seek_radius_m,
                          localised_feedback=fd.localised_feedback, seek_set=_seek_set(mission, terrain),
                          seek_radius_max_m=fd.seek_radius_max_m, seek_speed_weight=fd.seek_speed_weight)


def _seek_set(mission, terrain):
    """fisher-drift's seek set (:mod:`companion.seek_set`): localising terrain is what one MPC horizon of
    altimeter readings localises to ``target.localised_2sigma_m``, mapped at the field's finest blur
    (the distance one stage flies) within ``policy.fisher-drift.seek_radius_max_m`` of the target (0: none)."""
    from dualnav.companion.information_field import stage_distance_m
    from dualnav.companion.seek_set import SeekSet, localising_trace_bound

    p, pol, fd = mission.plant, mission.policy, mission.policy.fisher_drift
    if fd.seek_radius_max_m <= 0:
        return None
    horizon_s = pol.horizon * pol.stage_periods * p.control_period_s
    bound = localising_trace_bound(mission.sensors.altimeter_sigma_m, mission.sensors.altimeter_rate_hz * horizon_s,
                                   mission.target.localised_2sigma_m)
    blur = stage_distance_m(pol.stage_periods, p.control_period_s, p.u_max_m_s2, p.damping_c)
    seek = SeekSet.around(terrain, mission.target.position_ned_m[:2], fd.seek_radius_m,
                          max(fd.seek_radius_max_m, fd.seek_radius_m), blur, bound)
    (log.info if np.isfinite(seek.localising_distance_m) else log.warning)("fisher-drift: %s", seek.describe())
    return seek


def _fisher_distance(mission, feedback, terrain) -> Policy:
    from dualnav.companion.mpc_fisher_distance import FisherDistanceMpc
    from dualnav.companion.plant_model import PlantModel
    from dualnav.missions import seed_streams

    p, pol = mission.plant, mission.policy
    model = PlantModel.from_spec(p)
    return FisherDistanceMpc(feedback, terrain, model, mission.sensors.altimeter_sigma_m,
                             mission.sensors.velocity_sigma_m_s, seed_streams(mission.seed)["policy"],
                             horizon=pol.horizon, n_scenarios=pol.n_scenarios, fisher_kind=pol.g_fish, w_eco=pol.w_eco,
                             stage_periods=pol.stage_periods, fisher_weight=pol.fisher_distance.fisher_weight,
                             fisher_decay_s=pol.fisher_distance.fisher_decay_s, information_blur=pol.information_blur,
                             information_average=pol.information_average, solve_deadline_s=pol.solve_deadline_s,
                             solve_budget=pol.resolved_solve_budget(mission.sim.mode))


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
