"""The information field's window as a CasADi function of the scenario points, evaluated by compiled kernels.

``WindowMoments(window, n_points)`` is a ``casadi.Function`` (a ``casadi.Callback``) ``(north (1, P), east (1, P)) ->
E[m] (5, P)``: the five smoothed slope moments of the window's current levels and weights
(:class:`companion.field_window.InformationWindow`, evaluated by :mod:`companion.field_window_kernels`), with its
forward and reverse derivatives (any number of directions) and the sparsity of its Jacobian (moment ``m`` of point
``k`` depends on point ``k`` only).

The window's coefficients are the function's state, not inputs: the MPC points the window at the cloud before
each solve (:meth:`InformationWindow.update`), and every evaluation during that solve reads the same field. As NLP
parameters (about 10⁵ values) they were copied into the solver at every solve and gathered by a symbolic index in
the MX graph, which was most of an objective evaluation (0.3 ms of 200 points, against 0.04 ms here); without them
the rest of the NLP is an SX graph (:meth:`companion.scenario_mpc.ScenarioMpc._problem`).
"""

from __future__ import annotations

import casadi
import numpy as np

from dualnav.companion.field_window_kernels import window_moments, window_moments_and_gradient
from dualnav.companion.information_field import N_MOMENTS
from dualnav.companion.kernel_callback import KernelCallback, KernelDerivative, buffer_array

__all__ = ["WindowMoments"]


class _State:
    """What the function and its derivatives share: the window and scratch arrays for ``P`` points."""

    def __init__(self, window, n_points: int):
        self.window, self.n_points = window, int(n_points)
        self.values = np.empty((self.n_points, N_MOMENTS))
        self.d_north = np.empty((self.n_points, N_MOMENTS))
        self.d_east = np.empty((self.n_points, N_MOMENTS))

    def evaluate(self, north: np.ndarray, east: np.ndarray, out: np.ndarray) -> None:
        window = self.window
        window_moments(window.kernel_coefficients, window.kernel_slots, window.n_cells, north, east, out)

    def gradient(self, north: np.ndarray, east: np.ndarray) -> None:
        window = self.window
        window_moments_and_gradient(window.kernel_coefficients, window.kernel_slots, window.n_cells, north, east,
                                    self.values, self.d_north, self.d_east)


def _vector(buffer) -> np.ndarray:
    return np.frombuffer(buffer, dtype=np.float64)


class WindowMoments(KernelCallback):
    """``(north (1, P), east (1, P)) -> E[m] (5, P)`` (module docstring). Keep a reference to it while any function
    built on it may be called (a CasADi callback dies with its Python object)."""

    def __init__(self, name: str, window, n_points: int):
        super().__init__(name, _State(window, n_points))

    def get_n_in(self) -> int:
        return 2

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ("north", "east")[i]

    def get_name_out(self, i: int) -> str:
        return "moments"

    def get_sparsity_in(self, i: int) -> casadi.Sparsity:
        return casadi.Sparsity.dense(1, self.shared.n_points)

    def get_sparsity_out(self, i: int) -> casadi.Sparsity:
        return casadi.Sparsity.dense(N_MOMENTS, self.shared.n_points)

    def eval_buffer(self, arg, res) -> int:
        if res[0] is not None:
            p = self.shared.n_points
            out = _vector(res[0]).reshape(p, N_MOMENTS)
            self.shared.evaluate(buffer_array(arg[0], p), buffer_array(arg[1], p), out)
        return 0

    def has_jacobian_sparsity(self) -> bool:
        return True

    def get_jacobian_sparsity(self) -> casadi.Sparsity:
        """Rows ``m + 5k`` (the moments, column-major), columns ``k`` (north) and ``P + k`` (east)."""
        p = self.shared.n_points
        rows = np.repeat(np.arange(N_MOMENTS * p), 2)
        columns = np.column_stack([np.repeat(np.arange(p), N_MOMENTS), p + np.repeat(np.arange(p), N_MOMENTS)]).ravel()
        return casadi.Sparsity.triplet(N_MOMENTS * p, 2 * p, rows.tolist(), columns.tolist())


class _Forward(KernelDerivative):
    """``(north, east, moments, seeds north (1, P d), seeds east (1, P d)) -> sensitivities (5, P d)``:
    ``δE[m]_k = ∂_n E[m]_k δn_k + ∂_e E[m]_k δe_k`` for each of the ``d`` directions."""

    def get_n_in(self) -> int:
        return 5

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> casadi.Sparsity:
        p = self.shared.n_points
        return {0: casadi.Sparsity.dense(1, p), 1: casadi.Sparsity.dense(1, p),
                2: casadi.Sparsity.dense(N_MOMENTS, p)}.get(i, casadi.Sparsity.dense(1, p * self.directions))

    def get_sparsity_out(self, i: int) -> casadi.Sparsity:
        return casadi.Sparsity.dense(N_MOMENTS, self.shared.n_points * self.directions)

    def eval_buffer(self, arg, res) -> int:
        state, p, d = self.shared, self.shared.n_points, self.directions
        if res[0] is None:
            return 0
        state.gradient(buffer_array(arg[0], p), buffer_array(arg[1], p))
        seeds_n, seeds_e = buffer_array(arg[3], d * p).reshape(d, p, 1), buffer_array(arg[4], d * p).reshape(d, p, 1)
        out = _vector(res[0]).reshape(d, p, N_MOMENTS)
        np.multiply(state.d_north, seeds_n, out=out)
        out += state.d_east * seeds_e
        return 0


class _Reverse(KernelDerivative):
    """``(north, east, moments, seeds (5, P d)) -> (adjoint north (1, P d), adjoint east (1, P d))``:
    ``n̄_k = Σ_m ∂_n E[m]_k Ē[m]_k`` (and ``ē_k``) for each of the ``d`` directions."""

    def get_n_in(self) -> int:
        return 4

    def get_n_out(self) -> int:
        return 2

    def get_sparsity_in(self, i: int) -> casadi.Sparsity:
        p = self.shared.n_points
        return {0: casadi.Sparsity.dense(1, p), 1: casadi.Sparsity.dense(1, p),
                2: casadi.Sparsity.dense(N_MOMENTS, p)}.get(i, casadi.Sparsity.dense(N_MOMENTS, p * self.directions))

    def get_sparsity_out(self, i: int) -> casadi.Sparsity:
        return casadi.Sparsity.dense(1, self.shared.n_points * self.directions)

    def eval_buffer(self, arg, res) -> int:
        state, p, d = self.shared, self.shared.n_points, self.directions
        state.gradient(buffer_array(arg[0], p), buffer_array(arg[1], p))
        seeds = buffer_array(arg[3], d * p * N_MOMENTS).reshape(d, p, N_MOMENTS)
        for buffer, derivative in ((res[0], state.d_north), (res[1], state.d_east)):
            if buffer is not None:
                np.einsum("km,dkm->dk", derivative, seeds, out=_vector(buffer).reshape(d, p))
        return 0


WindowMoments.forward_class, WindowMoments.reverse_class = _Forward, _Reverse
