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
from dualnav.companion.scenario_criterion_kernels import (position_criteria, position_criteria_adjoint,
                                                          position_criteria_tangent)

__all__ = ["ScenarioCriteria"]

_ENTRIES = 6


def _vector(buffer, size: int) -> np.ndarray:
    """An input buffer; CasADi passes none for an input that is structurally zero."""
    return np.zeros(size) if buffer is None else np.frombuffer(buffer, dtype=np.float64)


class _Shape:
    def __init__(self, n_scenarios: int, horizon: int, q: float, k: float):
        self.n_scenarios, self.horizon, self.q, self.k = int(n_scenarios), int(horizon), float(q), float(k)
        self.points = self.n_scenarios * self.horizon

    def nominal(self, arg) -> tuple[np.ndarray, np.ndarray]:
        return _vector(arg[0], _ENTRIES), _vector(arg[1], N_MOMENTS * self.points).reshape(self.points, N_MOMENTS)


class ScenarioCriteria(casadi.Callback):
    """``(P_0 (6, 1), moments (5, S T)) -> (1, T)`` (module docstring). Keep a reference to it while any function
    built on it may be called (a CasADi callback dies with its Python object)."""

    def __init__(self, name: str, n_scenarios: int, horizon: int, q: float, k: float):
        casadi.Callback.__init__(self)
        self._shape = _Shape(n_scenarios, horizon, q, k)
        self._derivatives: list[casadi.Callback] = []  # kept alive with this object
        self.construct(name, {"enable_fd": False})

    def get_n_in(self) -> int:
        return 2

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ("p0", "moments")[i]

    def get_name_out(self, i: int) -> str:
        return "criteria"

    def get_sparsity_in(self, i: int) -> casadi.Sparsity:
        return casadi.Sparsity.dense(_ENTRIES, 1) if i == 0 else casadi.Sparsity.dense(N_MOMENTS, self._shape.points)

    def get_sparsity_out(self, i: int) -> casadi.Sparsity:
        return casadi.Sparsity.dense(1, self._shape.horizon)

    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg, res) -> int:
        shape = self._shape
        if res[0] is not None:
            position_criteria(*shape.nominal(arg), shape.q, shape.k, shape.n_scenarios, shape.horizon,
                              np.frombuffer(res[0], dtype=np.float64))
        return 0

    def has_forward(self, nfwd: int) -> bool:
        return True

    def get_forward(self, nfwd: int, name: str, inames, onames, opts) -> casadi.Function:
        derivative = _Forward(name, self._shape, nfwd)
        self._derivatives.append(derivative)
        return derivative

    def has_reverse(self, nadj: int) -> bool:
        return True

    def get_reverse(self, nadj: int, name: str, inames, onames, opts) -> casadi.Function:
        derivative = _Reverse(name, self._shape, nadj)
        self._derivatives.append(derivative)
        return derivative


class _Forward(casadi.Callback):
    """``(p0, moments, criteria, seeds p0 (6, d), seeds moments (5, S T d)) -> (1, T d)``."""

    def __init__(self, name: str, shape: _Shape, directions: int):
        casadi.Callback.__init__(self)
        self._shape, self._directions = shape, int(directions)
        self.construct(name, {"enable_fd": False})

    def get_n_in(self) -> int:
        return 5

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> casadi.Sparsity:
        shape, d = self._shape, self._directions
        return [casadi.Sparsity.dense(_ENTRIES, 1), casadi.Sparsity.dense(N_MOMENTS, shape.points),
                casadi.Sparsity.dense(1, shape.horizon), casadi.Sparsity.dense(_ENTRIES, d),
                casadi.Sparsity.dense(N_MOMENTS, shape.points * d)][i]

    def get_sparsity_out(self, i: int) -> casadi.Sparsity:
        return casadi.Sparsity.dense(1, self._shape.horizon * self._directions)

    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg, res) -> int:
        shape, d = self._shape, self._directions
        if res[0] is None:
            return 0
        p0, moments = shape.nominal(arg)
        seeds_p0 = _vector(arg[3], _ENTRIES * d).reshape(d, _ENTRIES)
        seeds_moments = _vector(arg[4], N_MOMENTS * shape.points * d).reshape(d, shape.points, N_MOMENTS)
        out = np.frombuffer(res[0], dtype=np.float64).reshape(d, shape.horizon)
        for direction in range(d):
            position_criteria_tangent(p0, moments, shape.q, shape.k, shape.n_scenarios, shape.horizon,
                                      seeds_p0[direction], seeds_moments[direction], out[direction])
        return 0


class _Reverse(casadi.Callback):
    """``(p0, moments, criteria, seeds (1, T d)) -> (adjoint p0 (6, d), adjoint moments (5, S T d))``."""

    def __init__(self, name: str, shape: _Shape, directions: int):
        casadi.Callback.__init__(self)
        self._shape, self._directions = shape, int(directions)
        self._scratch = (np.empty(_ENTRIES), np.empty((shape.points, N_MOMENTS)))
        self.construct(name, {"enable_fd": False})

    def get_n_in(self) -> int:
        return 4

    def get_n_out(self) -> int:
        return 2

    def get_sparsity_in(self, i: int) -> casadi.Sparsity:
        shape, d = self._shape, self._directions
        return [casadi.Sparsity.dense(_ENTRIES, 1), casadi.Sparsity.dense(N_MOMENTS, shape.points),
                casadi.Sparsity.dense(1, shape.horizon), casadi.Sparsity.dense(1, shape.horizon * d)][i]

    def get_sparsity_out(self, i: int) -> casadi.Sparsity:
        shape, d = self._shape, self._directions
        return casadi.Sparsity.dense(_ENTRIES, d) if i == 0 else casadi.Sparsity.dense(N_MOMENTS, shape.points * d)

    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg, res) -> int:
        shape, d = self._shape, self._directions
        p0, moments = shape.nominal(arg)
        seeds = _vector(arg[3], shape.horizon * d).reshape(d, shape.horizon)
        adj_p0 = None if res[0] is None else np.frombuffer(res[0], dtype=np.float64).reshape(d, _ENTRIES)
        adj_moments = (None if res[1] is None
                       else np.frombuffer(res[1], dtype=np.float64).reshape(d, shape.points, N_MOMENTS))
        for direction in range(d):
            out_p0 = self._scratch[0] if adj_p0 is None else adj_p0[direction]
            out_moments = self._scratch[1] if adj_moments is None else adj_moments[direction]
            position_criteria_adjoint(p0, moments, shape.q, shape.k, shape.n_scenarios, shape.horizon,
                                      seeds[direction], out_p0, out_moments)
        return 0
