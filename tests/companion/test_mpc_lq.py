"""``lq`` MPC: the LQR law where no bound is active, admissible and target-seeking where one is."""

import numpy as np
import pytest

from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.mpc_lq import LqMpc
from dualnav.companion.particle_filter import Posterior

TARGET = np.array([7000.0, 4000.0, -600.0])


def posterior_at(x):
    cloud = np.tile(x, (10, 1))
    return Posterior.from_particles(0.0, cloud)


@pytest.fixture(scope="module")
def policy():
    # r = 5 m: a small target set, so states 150 m away are outside C.
    feedback = StabilisingFeedback.from_parameters(TARGET, 0.1, 1.0, 2.0, 5.0)
    return LqMpc(feedback, horizon=10, solve_budget="wall")


def test_unconstrained_first_control_is_the_lqr_law(policy):
    x = np.concatenate([TARGET + [60.0, -40.0, 5.0], [1.0, 0.5, 0.0]])
    error = x - np.concatenate([TARGET, np.zeros(3)])
    expected = -policy.K @ error
    assert np.linalg.norm(expected) < 2.0 * 0.9  # the bound is inactive for this state
    assert not policy.feedback.in_target_set(x)
    result = policy.step(posterior_at(x))
    assert result.success and result.mode == "mpc"
    np.testing.assert_allclose(result.u_ned, expected, atol=1e-5)


def test_far_away_it_saturates_towards_the_target(policy):
    x = np.concatenate([TARGET + [-5000.0, 300.0, 0.0], np.zeros(3)])
    result = policy.step(posterior_at(x))
    assert result.success
    assert np.linalg.norm(result.u_ned) <= 2.0 + 1e-6
    direction = (TARGET - x[:3]) / np.linalg.norm(TARGET - x[:3])
    assert result.u_ned @ direction > 1.9
    assert result.iterations > 0 and result.solve_time_s > 0


def test_inside_the_target_set_it_applies_alpha(policy):
    x = np.concatenate([TARGET + [1.0, 1.0, 0.0], np.zeros(3)])
    result = policy.step(posterior_at(x))
    assert result.mode == "inside_target"
    np.testing.assert_allclose(result.u_ned, policy.feedback.control(x))


def test_a_solve_past_its_wall_clock_deadline_reports_failure():
    """Ipopt's max_wall_time is the mission's solve deadline: a solve that cannot finish in it fails."""
    feedback = StabilisingFeedback.from_parameters(TARGET, 0.1, 1.0, 2.0, 5.0)
    hurried = LqMpc(feedback, horizon=30, solve_deadline_s=1e-6, solve_budget="wall")
    result = hurried.step(posterior_at(np.concatenate([TARGET + [3000.0, -2000.0, 0.0], [5.0, 0.0, 0.0]])))
    assert not result.success and result.status == "Maximum_WallTime_Exceeded"
