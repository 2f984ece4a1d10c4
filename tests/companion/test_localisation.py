"""Arrival needs a localised filter; fisher-drift seeks while it is not and makes progress once it is."""

import numpy as np
import pytest

from dualnav.companion.localisation import LocalisationGate, horizontal_two_sigma
from dualnav.companion.particle_filter import Posterior

TARGET = np.array([11000.0, 9000.0, -1150.0])


def cov_with_two_sigma(two_sigma_m):
    """A covariance whose horizontal 2 sqrt(P_nn + P_ee) is ``two_sigma_m`` (equal axes)."""
    var = (two_sigma_m / 2.0) ** 2 / 2.0
    return np.diag([var, var, 1.0, 0.01, 0.01, 0.01])


def test_two_sigma_is_twice_the_root_of_the_horizontal_trace():
    cov = np.diag([9.0, 16.0, 100.0, 1.0, 1.0, 1.0])
    assert horizontal_two_sigma(cov) == pytest.approx(10.0)
    assert horizontal_two_sigma(cov_with_two_sigma(50.0)) == pytest.approx(50.0)


def test_gate_latches_below_the_bound_and_releases_only_above_the_lost_bound():
    gate = LocalisationGate(50.0, 100.0)
    v = gate.update(cov_with_two_sigma(400.0), in_target_set=False)
    assert not v.localised and not v.latched and v.seeking and not v.arrived
    v = gate.update(cov_with_two_sigma(49.0), in_target_set=False)
    assert v.localised and v.latched and not v.seeking
    v = gate.update(cov_with_two_sigma(90.0), in_target_set=False)  # between the bounds: still progress
    assert not v.localised and v.latched and not v.seeking
    v = gate.update(cov_with_two_sigma(101.0), in_target_set=False)
    assert not v.latched and v.seeking
    v = gate.update(cov_with_two_sigma(60.0), in_target_set=False)  # not yet under 50 again
    assert not v.latched and v.seeking
    v = gate.update(np.full((6, 6), np.nan), in_target_set=False)
    assert not v.latched and v.seeking


def test_arrival_needs_the_target_set_and_the_bound_and_inside_c_an_unlocalised_filter_seeks():
    gate = LocalisationGate(50.0, 100.0)
    gate.update(cov_with_two_sigma(40.0), in_target_set=False)  # latched on the way
    v = gate.update(cov_with_two_sigma(70.0), in_target_set=True)
    assert v.in_target_set and not v.latched and not v.arrived and v.seeking  # waiting in C would not help
    v = gate.update(cov_with_two_sigma(72.0), in_target_set=False)  # the search left C: it goes on
    assert v.seeking and not v.latched
    v = gate.update(cov_with_two_sigma(45.0), in_target_set=True)
    assert v.arrived and not v.seeking
    lenient = LocalisationGate(50.0, 100.0, required=False)
    assert lenient.update(cov_with_two_sigma(700.0), in_target_set=True).arrived


def test_relocalising_is_seeking_after_a_fix_or_inside_the_target_set():
    gate = LocalisationGate(50.0, 100.0)
    v = gate.update(cov_with_two_sigma(800.0), in_target_set=False)
    assert v.seeking and not v.relocalising  # the first search
    assert gate.update(cov_with_two_sigma(800.0), in_target_set=True).relocalising  # arrived lost
    gate.update(cov_with_two_sigma(40.0), in_target_set=False)
    v = gate.update(cov_with_two_sigma(120.0), in_target_set=False)  # lost again after a fix
    assert v.seeking and v.relocalising


def test_relocalising_blurs_the_field_by_half_the_seek_radius(policy):
    gate = LocalisationGate(50.0, 100.0)
    first = gate.update(cov_with_two_sigma(800.0), in_target_set=False)
    assert policy.relocalise_blur_m(first) == 0.0 and policy.relocalise_blur_m(None) == 0.0
    gate.update(cov_with_two_sigma(40.0), in_target_set=False)
    again = gate.update(cov_with_two_sigma(120.0), in_target_set=False)
    assert policy.relocalise_blur_m(again) == pytest.approx(0.5 * policy.seek_radius_m)


def test_gate_refuses_bounds_in_the_wrong_order():
    with pytest.raises(ValueError, match="lost_two_sigma_m"):
        LocalisationGate(50.0, 40.0)
    with pytest.raises(ValueError, match="two_sigma_m"):
        LocalisationGate(0.0, 40.0)


@pytest.fixture(scope="module")
def policy(fisher_drift_factory):
    return fisher_drift_factory(solve_budget="iterations", seek_radius_m=1500.0)


def cloud(mean, std, n=2000, seed=3):
    rng = np.random.default_rng(seed)
    return Posterior.from_particles(0.0, np.asarray(mean) + np.asarray(std) * rng.standard_normal((n, 6)))


WIDE = np.array([300.0, 300.0, 20.0, 1.0, 1.0, 1.0])
NARROW = np.array([5.0, 5.0, 1.0, 0.1, 0.1, 0.1])


def verdict(posterior, policy, gate=None):
    gate = gate or LocalisationGate(50.0, 100.0)
    return gate.update(posterior.cov, bool(policy.feedback.in_target_set(posterior.mean)))


def test_localised_far_from_the_target_flies_alpha(policy):
    posterior = cloud([6000.0, 5000.0, -1150.0, 3.0, 2.0, 0.0], NARROW)
    result = policy.step(posterior, verdict(posterior, policy))
    assert result.mode == "localised" and result.success
    np.testing.assert_allclose(result.u_ned, policy.feedback.control(posterior.mean))


def test_unlocalised_inside_the_target_set_it_seeks_without_the_drift_constraint(policy):
    posterior = cloud(np.concatenate([TARGET + [5.0, 5.0, 0.0], np.zeros(3)]), WIDE)
    v = verdict(posterior, policy)
    assert v.in_target_set and v.seeking
    assert not policy.drift_active(posterior.mean, v)
    result = policy.step(posterior, v)
    assert result.mode == "mpc" and result.success, result.status
    assert np.linalg.norm(result.u_ned) <= 2.0 + 1e-6
    # Without a verdict (the paper's rule) the same posterior gets alpha inside C.
    assert policy.step(posterior).mode == "inside_target"


def test_seeking_outside_the_seek_radius_keeps_the_drift_constraint(policy):
    far = cloud([6000.0, 5000.0, -1150.0, 3.0, 2.0, 0.0], WIDE)
    v = verdict(far, policy)
    assert v.seeking and policy.drift_active(far.mean, v)
    result = policy.step(far, v)
    assert result.success and policy.drift.satisfied(far.mean, result.u_ned)
    near = cloud(np.concatenate([TARGET + [900.0, 0.0, 0.0], np.zeros(3)]), WIDE)
    assert not policy.drift_active(near.mean, verdict(near, policy))  # s = 900 m <= 1500 m


def test_localised_inside_the_target_set_applies_alpha(policy):
    posterior = cloud(np.concatenate([TARGET + [5.0, 5.0, 0.0], np.zeros(3)]), NARROW)
    v = verdict(posterior, policy)
    assert v.arrived
    assert policy.step(posterior, v).mode == "inside_target"


@pytest.mark.parametrize("status, cause", [("Maximum_Iterations_Exceeded", "iteration_limit"),
                                           ("Maximum_WallTime_Exceeded", "deadline"),
                                           ("Infeasible_Problem_Detected", "infeasible"),
                                           ("Invalid_Number_Detected", "solver_error")])
def test_every_failed_solve_names_its_cause(policy, monkeypatch, status, cause):
    posterior = cloud([6000.0, 5000.0, -1150.0, 0.0, 0.0, 0.0], WIDE)
    solver = policy._solver

    class Reporting:
        def __call__(self, **kwargs):
            return solver(**kwargs)

        def stats(self):
            return {**solver.stats(), "success": False, "return_status": status}

    monkeypatch.setattr(policy, "_solver", Reporting())
    result = policy.step(posterior)
    assert not result.success and result.mode == "fallback" and result.cause == cause


def test_a_solution_that_breaks_the_drift_check_is_a_drift_check_fallback(policy, monkeypatch):
    posterior = cloud([6000.0, 5000.0, -1150.0, 0.0, 0.0, 0.0], WIDE)
    monkeypatch.setattr(type(policy.drift), "satisfied", lambda self, x, u: False)
    result = policy.step(posterior)
    assert not result.success and result.cause == "drift_check"


def test_the_latch_keeps_a_return_margin_for_the_flat_way_back():
    from dualnav.companion.localisation import flat_ground_growth_m2_s, time_to_go_s

    assert flat_ground_growth_m2_s(1.0, 1.0) == 8.0
    assert time_to_go_s(1200.0, 2.0, 0.1) == pytest.approx(70.0)
    gate = LocalisationGate(50.0, 100.0, growth_m2_s=8.0)
    assert gate.latch_bound_m(0.0) == 50.0
    assert gate.latch_bound_m(70.0) == pytest.approx(np.sqrt(2500.0 - 560.0))  # 44.0 m
    assert gate.latch_bound_m(400.0) == 50.0  # no fix would last the way: latch at L, re-localise near C
    v = gate.update(cov_with_two_sigma(47.0), in_target_set=False, time_to_go_s=70.0)
    assert v.localised and not v.latched and v.seeking  # under L, but it would arrive above it
    v = gate.update(cov_with_two_sigma(43.0), in_target_set=False, time_to_go_s=70.0)
    assert v.latched and not v.seeking
    near = LocalisationGate(50.0, 100.0, growth_m2_s=8.0, margin_within_s=110.0)  # a 2 km seek set
    assert near.latch_bound_m(70.0) == pytest.approx(np.sqrt(2500.0 - 560.0)) and near.latch_bound_m(150.0) == 50.0
    # In C (time to go ~ 1/c) arrival is still sigma2 <= L.
    assert LocalisationGate(50.0, 100.0, growth_m2_s=8.0).update(cov_with_two_sigma(49.0), True, 10.0).arrived
    with pytest.raises(ValueError, match="growth_m2_s"):
        LocalisationGate(50.0, 100.0, growth_m2_s=-1.0)


def test_the_return_deadline_stops_the_search_for_good_and_flies_alpha_to_the_target(policy):
    gate = LocalisationGate(50.0, 100.0, time_limit_s=1500.0, return_reserve_s=120.0)
    assert not gate.return_due(1079.0, 300.0) and gate.return_due(1080.0, 300.0)
    wide = cov_with_two_sigma(300.0)
    v = gate.update(wide, in_target_set=False, time_to_go_s=300.0, time_s=1000.0)
    assert v.seeking and not v.returning
    v = gate.update(wide, in_target_set=False, time_to_go_s=300.0, time_s=1090.0)
    assert v.returning and not v.seeking and not v.arrived
    # For good: nearer the target (less to go) it does not resume the search, in C it holds unlocalised.
    v = gate.update(wide, in_target_set=False, time_to_go_s=10.0, time_s=1100.0)
    assert v.returning and not v.seeking
    v = gate.update(wide, in_target_set=True, time_to_go_s=10.0, time_s=1300.0)
    assert v.in_target_set and not v.seeking and not v.arrived
    # Localised in C after the deadline still arrives.
    assert gate.update(cov_with_two_sigma(40.0), in_target_set=True, time_to_go_s=10.0, time_s=1310.0).arrived
    # A flight that starts past its deadline (too short to reach the target) never arms it: it keeps seeking.
    short = LocalisationGate(50.0, 100.0, time_limit_s=90.0, return_reserve_s=120.0)
    assert short.update(wide, False, 300.0, 0.0).seeking and short.update(wide, False, 10.0, 80.0).seeking
    far = cloud([6000.0, 5000.0, -1150.0, 3.0, 2.0, 0.0], WIDE)
    late = LocalisationGate(50.0, 100.0, time_limit_s=500.0, return_reserve_s=0.0)
    assert late.update(far.cov, False, 400.0, 0.0).seeking
    result = policy.step(far, late.update(far.cov, False, 400.0, 100.0))
    assert result.mode == "returning" and result.success
    np.testing.assert_allclose(result.u_ned, policy.feedback.control(far.mean))
    with pytest.raises(ValueError, match="return_reserve_s"):
        LocalisationGate(50.0, 100.0, return_reserve_s=-1.0)
