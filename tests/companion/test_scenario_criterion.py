"""The compiled scenario recursion (``companion/scenario_criterion_*.py``) against the SX reference,
:func:`companion.scenario_mpc.scenario_position_covariance_step` mapped over the scenarios, and its derivatives
against CasADi's of the reference."""

import casadi
import numpy as np
import pytest

from dualnav.companion.scenario_criterion_function import ScenarioCriteria
from dualnav.companion.scenario_mpc import scenario_position_covariance_step

S, T, Q, K = 5, 4, 30.0, 0.25


def reference() -> casadi.Function:
    """The recursion as the SX graph had it: one scenario's SX function mapped over the scenarios, summed."""
    p0, moments = casadi.SX.sym("p0", 6), casadi.SX.sym("moments", 5, T)
    entries, traces = [p0[i] for i in range(6)], []
    for i in range(T):
        *entries, trace = scenario_position_covariance_step(*entries, Q, K, *[moments[r, i] for r in range(5)])
        traces.append(trace)
    one = casadi.Function("one", [p0, moments], [casadi.horzcat(*traces)])
    return one.map("all", "serial", S, [0], [0])


def inputs(seed=0):
    rng = np.random.default_rng(seed)
    root = rng.standard_normal((3, 3)) * np.array([200.0, 200.0, 15.0])[:, None]
    cov = root @ root.T + np.diag([100.0, 100.0, 10.0])
    p0 = np.array([cov[0, 0], cov[0, 1], cov[0, 2], cov[1, 1], cov[1, 2], cov[2, 2]])
    slopes = rng.normal(0.0, 0.1, (2, S * T))
    spread = rng.uniform(0.0, 0.02, (3, S * T))  # the slope moments' variances, so that E[m mᵀ] ⪰ E[m] E[m]ᵀ
    moments = np.vstack([slopes, slopes[0] ** 2 + spread[0], slopes[0] * slopes[1],
                         slopes[1] ** 2 + spread[2]])
    return p0, moments


def test_values_equal_the_sx_reference_to_rounding():
    compiled = ScenarioCriteria("criteria", S, T, Q, K)
    for seed in range(3):
        p0, moments = inputs(seed)
        expected = np.array(reference()(p0, moments))
        got = np.array(compiled(p0, moments))
        assert np.allclose(got, expected, rtol=1e-13, atol=0)


@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_jacobians_equal_casadis_of_the_reference(mode):
    compiled = ScenarioCriteria("criteria", S, T, Q, K)
    p0, moments = casadi.MX.sym("p0", 6), casadi.MX.sym("moments", 5, S * T)
    inputs_ = casadi.vertcat(p0, casadi.vec(moments))
    jacobians = []
    for function in (compiled, reference()):
        out = casadi.vec(function(p0, moments))
        if mode == "forward":  # T outputs, 6 + 5 S T inputs: columns by forward directions
            seeds = casadi.MX.sym("seeds", inputs_.shape[0], 7)
            jacobian = casadi.jtimes(out, inputs_, seeds)
        else:
            seeds = casadi.MX.sym("seeds", T, 3)
            jacobian = casadi.jtimes(out, inputs_, seeds, True)
        jacobians.append(casadi.Function(f"j_{mode}", [p0, moments, seeds], [jacobian]))
    rng = np.random.default_rng(7)
    for seed in range(2):
        values = inputs(seed)
        directions = rng.standard_normal((6 + 5 * S * T, 7) if mode == "forward" else (T, 3))
        got, expected = (np.array(j(*values, directions)) for j in jacobians)
        assert np.allclose(got, expected, rtol=1e-9, atol=1e-12 * np.abs(expected).max())
