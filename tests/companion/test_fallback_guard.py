"""The guard between a policy and the wire: late, failed or non-finite results fly alpha, once, counted by cause."""

import numpy as np
import pytest

from dualnav.companion.fallback_guard import FallbackGuard, fallback_cause, wire_setpoint
from dualnav.companion.particle_filter import Posterior
from dualnav.companion.policy_result import PolicyResult


class Feedback:
    """alpha(x) = -x[3:6] (any admissible law will do for the guard)."""

    def control(self, x):
        return -np.asarray(x, dtype=float)[3:6]


def posterior(mean):
    mean = np.asarray(mean, dtype=float)
    return Posterior(time_s=1.0, mean=mean, cov=np.eye(6), ess=1.0, n_particles=1, resampled=False,
                     particles=mean[None, :], weights=np.ones(1))


def guard(budget="wall"):
    return FallbackGuard(u_max_m_s2=2.0, solve_budget=budget, solve_deadline_s=0.5)


def test_an_on_time_successful_result_is_flown_as_on_the_wire():
    g = guard()
    control = g.apply(PolicyResult(np.array([0.1, 0.2, 0.0]), "mpc", solve_time_s=0.1), posterior(np.zeros(6)),
                      Feedback(), 1.0)
    assert control.mode == "mpc" and control.cause is None and g.fallbacks == 0
    np.testing.assert_array_equal(control.u_ned, np.array([0.1, 0.2, 0.0], dtype=np.float32).astype(float))


@pytest.mark.parametrize("result, cause", [
    (PolicyResult(np.zeros(3), "mpc", solve_time_s=0.6), "deadline"),
    (PolicyResult(np.zeros(3), "mpc", success=False, cause="iteration_limit"), "iteration_limit"),
    (PolicyResult(np.zeros(3), "mpc", success=False, cause="no such cause"), "solver_error"),
    (PolicyResult(np.array([np.nan, 0.0, 0.0]), "mpc"), "bound"),
    (PolicyResult(np.zeros(2), "mpc"), "bound"),
])
def test_what_falls_back_and_why(result, cause):
    g = guard()
    control = g.apply(result, posterior([0, 0, 0, 1.0, -0.5, 0]), Feedback(), 1.0)
    assert control.mode == "fallback" and control.cause == cause
    assert g.fallbacks == 1 and g.causes == {cause: 1}
    assert g.policy_failures == (0 if result.success else 1)
    np.testing.assert_allclose(control.u_ned, [-1.0, 0.5, 0.0])


def test_under_the_iteration_budget_a_slow_solve_is_not_late():
    g = guard("iterations")
    control = g.apply(PolicyResult(np.zeros(3), "mpc", solve_time_s=5.0), posterior(np.zeros(6)), Feedback(), 1.0)
    assert control.cause is None and g.deadline_misses == 0


def test_a_broken_estimate_commands_zero_acceleration():
    g = guard()
    control = g.apply(PolicyResult(np.zeros(3), "mpc", success=False), posterior([0, 0, 0, np.nan, 0, 0]),
                      Feedback(), 1.0)
    np.testing.assert_array_equal(control.u_ned, np.zeros(3))


def test_the_wire_bound_holds_after_float32_rounding():
    u = wire_setpoint(np.array([3.0, 4.0, 0.0]), 2.0)
    assert np.linalg.norm(u) <= 2.0 and np.linalg.norm(u) == pytest.approx(2.0, rel=1e-5)
    assert fallback_cause(PolicyResult(np.zeros(3), "x"), False, np.zeros(3)) is None


def test_the_wall_budget_keeps_the_reserve_for_the_policys_own_work():
    from dualnav.companion.ipopt_budget import ipopt_budget_options

    assert ipopt_budget_options("wall", 0.5, 0.1) == {"ipopt.max_wall_time": pytest.approx(0.4)}
    assert ipopt_budget_options("wall", 0.1, 0.08) == {"ipopt.max_wall_time": pytest.approx(0.05)}
    assert ipopt_budget_options("iterations", 0.5, 0.1) == {}
