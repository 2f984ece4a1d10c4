"""CasADi functions evaluated by compiled kernels: the ``casadi.Callback`` machinery the MPC's field and scenario
recursion share (:mod:`companion.field_window_function`, :mod:`companion.scenario_criterion_function`).

A :class:`KernelCallback` reads and writes CasADi's own buffers (``eval_buffer``: no copies, no ``DM``), builds its
forward and reverse derivatives (any number of directions) as :class:`KernelDerivative` objects of the classes it
names, and keeps them alive with itself: a CasADi callback dies with its Python object, so whoever builds a graph on
one must keep a reference to it while the graph may be evaluated.
"""

from __future__ import annotations

import casadi
import numpy as np

__all__ = ["KernelCallback", "KernelDerivative", "buffer_array"]


def buffer_array(buffer, size: int) -> np.ndarray:
    """A CasADi buffer as a float64 array of ``size`` values; CasADi passes no buffer for an input that is
    structurally zero (then zeros)."""
    return np.zeros(size) if buffer is None else np.frombuffer(buffer, dtype=np.float64)


class KernelCallback(casadi.Callback):
    """Base of a function on compiled kernels: ``shared`` is what it and its derivatives read (shapes, constants,
    scratch arrays, a window); ``forward_class`` and ``reverse_class`` are :class:`KernelDerivative` subclasses
    (None: no such derivative)."""

    forward_class: type | None = None
    reverse_class: type | None = None

    def __init__(self, name: str, shared):
        casadi.Callback.__init__(self)
        self.shared = shared
        self._derivatives: list[casadi.Callback] = []  # kept alive with this object
        self.construct(name, {"enable_fd": False})

    def has_eval_buffer(self) -> bool:
        return True

    def has_forward(self, nfwd: int) -> bool:
        return self.forward_class is not None

    def get_forward(self, nfwd: int, name: str, inames, onames, opts) -> casadi.Function:
        assert self.forward_class is not None  # has_forward said so
        return self._keep(self.forward_class(name, self.shared, nfwd))

    def has_reverse(self, nadj: int) -> bool:
        return self.reverse_class is not None

    def get_reverse(self, nadj: int, name: str, inames, onames, opts) -> casadi.Function:
        assert self.reverse_class is not None  # has_reverse said so
        return self._keep(self.reverse_class(name, self.shared, nadj))

    def _keep(self, derivative: casadi.Callback) -> casadi.Callback:
        self._derivatives.append(derivative)
        return derivative


class KernelDerivative(KernelCallback):
    """A forward or reverse derivative over ``directions`` directions (no derivatives of its own)."""

    def __init__(self, name: str, shared, directions: int):
        self.directions = int(directions)  # before construct(), which asks for the sparsities
        super().__init__(name, shared)
