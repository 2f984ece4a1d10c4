"""The scenarios' position-information recursion as a CasADi function, evaluated by compiled kernels.

``ScenarioCriteria(n_scenarios, horizon, q, k)`` is a ``casadi.Function`` (a ``casadi.Callback``)
``(P_0 entries (6, 1), moments (5, S T)) -> (1, T)``: per stage the sum over the scenarios of ``tr([P_{i+1}]_ne)``
(:mod:`companion.scenario_criterion_kernels`, the recursion of
:func:`companion.scenario_mpc.scenario_position_covariance_step`), with forward and reverse derivatives (any
number of directions). In the SX graph the recursion was most of the objective's instructions (17 000 of the
objective, 47 000 of its gradient, for 20 scenarios and 10 stages).
"""

from __future__ import annotations

import casadi
import numpy as np

from dualnav.companion.information_field import N_MOMENTS
from dualnav.companion.kernel_callback import KernelCallback, KernelDerivative, buffer_array
from dualnav.companion.scenario_criterion_kernels import (position_criteria, position_criteria_adjoint,
                                                          position_criteria_tangent)

__all__ = ["ScenarioCriteria"]

_ENTRIES = 6


class _Shape:
    def __init__(self, n_scenarios: int, horizon: int, q: float, k: float):
        self.n_scenarios, self.horizon, self.q, self.k = int(n_scenarios), int(horizon), float(q), float(k)
        self.points = self.n_scenarios * self.horizon
        # where an adjoint nobody asked for goes
        self.scratch_p0, self.scratch_moments = np.empty(_ENTRIES), np.empty((self.points, N_MOMENTS))

    def nominal(self, arg) -> tuple[np.ndarray, np.ndarray]:
        moments = buffer_array(arg[1], N_MOMENTS * self.points).reshape(self.points, N_MOMENTS)
        return buffer_array(arg[0], _ENTRIES), moments


class ScenarioCriteria(KernelCallback):
    """``(P_0 (6, 1), moments (5, S T)) -> (1, T)`` (module docstring). Keep a reference to it while any function
    built on it may be called (a CasADi callback dies with its Python object)."""

    def __init__(self, name: str, n_scenarios: int, horizon: int, q: float, k: float):
        super().__init__(name, _Shape(n_scenarios, horizon, q, k))

    def get_n_in(self) -> int:
        return 2

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ("p0", "moments")[i]

    def get_name_out(self, i: int) -> str:
        return "criteria"

    def get_sparsity_in(self, i: int) -> casadi.Sparsity:
        return casadi.Sparsity.dense(_ENTRIES, 1) if i == 0 else casadi.Sparsity.dense(N_MOMENTS, self.shared.points)

    def get_sparsity_out(self, i: int) -> casadi.Sparsity:
        return casadi.Sparsity.dense(1, self.shared.horizon)

    def eval_buffer(self, arg, res) -> int:
        shape: _Shape = self.shared
        if res[0] is not None:
            p0, moments = shape.nominal(arg)
            position_criteria(p0, moments, shape.q, shape.k, shape.n_scenarios, shape.horizon,
                              np.frombuffer(res[0], dtype=np.float64))
        return 0


class _Forward(KernelDerivative):
    """``(p0, moments, criteria, seeds p0 (6, d), seeds moments (5, S T d)) -> (1, T d)``."""

    def get_n_in(self) -> int:
        return 5

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> casadi.Sparsity:
        shape, d = self.shared, self.directions
        return [casadi.Sparsity.dense(_ENTRIES, 1), casadi.Sparsity.dense(N_MOMENTS, shape.points),
                casadi.Sparsity.dense(1, shape.horizon), casadi.Sparsity.dense(_ENTRIES, d),
                casadi.Sparsity.dense(N_MOMENTS, shape.points * d)][i]

    def get_sparsity_out(self, i: int) -> casadi.Sparsity:
        return casadi.Sparsity.dense(1, self.shared.horizon * self.directions)

    def eval_buffer(self, arg, res) -> int:
        shape, d = self.shared, self.directions
        if res[0] is None:
            return 0
        p0, moments = shape.nominal(arg)
        seeds_p0 = buffer_array(arg[3], _ENTRIES * d).reshape(d, _ENTRIES)
        seeds_moments = buffer_array(arg[4], N_MOMENTS * shape.points * d).reshape(d, shape.points, N_MOMENTS)
        out = np.frombuffer(res[0], dtype=np.float64).reshape(d, shape.horizon)
        for direction in range(d):
            position_criteria_tangent(p0, moments, shape.q, shape.k, shape.n_scenarios, shape.horizon,
                                      seeds_p0[direction], seeds_moments[direction], out[direction])
        return 0


class _Reverse(KernelDerivative):
    """``(p0, moments, criteria, seeds (1, T d)) -> (adjoint p0 (6, d), adjoint moments (5, S T d))``."""

    def get_n_in(self) -> int:
        return 4

    def get_n_out(self) -> int:
        return 2

    def get_sparsity_in(self, i: int) -> casadi.Sparsity:
        shape, d = self.shared, self.directions
        return [casadi.Sparsity.dense(_ENTRIES, 1), casadi.Sparsity.dense(N_MOMENTS, shape.points),
                casadi.Sparsity.dense(1, shape.horizon), casadi.Sparsity.dense(1, shape.horizon * d)][i]

    def get_sparsity_out(self, i: int) -> casadi.Sparsity:
        shape, d = self.shared, self.directions
        return casadi.Sparsity.dense(_ENTRIES, d) if i == 0 else casadi.Sparsity.dense(N_MOMENTS, shape.points * d)

    def eval_buffer(self, arg, res) -> int:
        shape, d = self.shared, self.directions
        p0, moments = shape.nominal(arg)
        seeds = buffer_array(arg[3], shape.horizon * d).reshape(d, shape.horizon)
        adj_p0 = None if res[0] is None else np.frombuffer(res[0], dtype=np.float64).reshape(d, _ENTRIES)
        adj_moments = (None if res[1] is None
                       else np.frombuffer(res[1], dtype=np.float64).reshape(d, shape.points, N_MOMENTS))
        for direction in range(d):
            out_p0 = shape.scratch_p0 if adj_p0 is None else adj_p0[direction]
            out_moments = shape.scratch_moments if adj_moments is None else adj_moments[direction]
            position_criteria_adjoint(p0, moments, shape.q, shape.k, shape.n_scenarios, shape.horizon,
                                      seeds[direction], out_p0, out_moments)
        return 0


ScenarioCriteria.forward_class, ScenarioCriteria.reverse_class = _Forward, _Reverse
