r"""Compiled (numba) position-information recursion of the MPC's scenarios, with its tangent and adjoint.

For each scenario ``l`` and stage ``i = 0 .. T-1``, on the position covariance ``P = J⁻¹`` of ``(n, e, d)``
(:func:`companion.scenario_mpc.scenario_position_covariance_step`, the SX reference):

.. math::  A_i = P_i + q I,\quad W_i = A_i^{-1},\quad Y_i = W_i + k \bar H_i,\quad P_{i+1} = Y_i^{-1},
           \qquad \bar H = \begin{pmatrix} m_{nn} & m_{ne} & m_n \\ m_{ne} & m_{ee} & m_e \\ m_n & m_e & 1
           \end{pmatrix},

``P_0`` the posterior's position covariance (the same for every scenario), ``H̄_i`` from scenario ``l``'s field
moments at stage ``i`` (``m = (m_n, m_e, m_nn, m_ne, m_ee)``, column ``l T + i`` of the moments). Output: the
per-stage sums over the scenarios ``c_i = Σ_l ([P^l_{i+1}]_{nn} + [P^l_{i+1}]_{ee})``.

Derivatives (``d(Y⁻¹) = -Y⁻¹ dY Y⁻¹``), with ``E = diag(1, 1, 0)``:

- tangent: ``dA_i = dP_i``, ``dW_i = -W_i dA_i W_i``, ``dY_i = dW_i + k dH̄_i``, ``dP_{i+1} = -P_{i+1} dY_i P_{i+1}``,
  ``dc_i = Σ_l tr(E dP^l_{i+1})``;
- adjoint, backwards from ``P̄_T = c̄_{T-1} E``: ``Ȳ_i = -P_{i+1} P̄_{i+1} P_{i+1}``, ``H̄̄_i = k Ȳ_i``,
  ``Ā_i = -W_i Ȳ_i W_i``, ``P̄_i = Ā_i + c̄_{i-1} E`` (no ``E`` term at ``i = 0``); a symmetric entry's adjoint is the
  sum of its two places (``m̄_ne = H̄̄_01 + H̄̄_10``, ``p̄_ne = P̄_01 + P̄_10``, ...); ``P̄_0`` summed over the scenarios.

The inverses are the reference's cofactor formulas in its order of operations, so the values agree with the SX
graph to rounding. Arrays: ``p0`` (6,) ``(nn, ne, nd, ee, ed, dd)``; ``moments`` (S T, 5), row ``l T + i`` (CasADi's
column-major (5, S T)); ``@njit(cache=True)``.
"""

from __future__ import annotations

import time

import numpy as np
from numba import njit

__all__ = ["position_criteria", "position_criteria_tangent", "position_criteria_adjoint", "warm_up"]


@njit(cache=True, inline="always")
def _inverse(a: float, b: float, c: float, d: float, e: float, f: float, out: np.ndarray) -> None:
    """``[[a, b, c], [b, d, e], [c, e, f]]⁻¹`` into ``out`` (3, 3), by cofactors (the reference's order)."""
    c_aa, c_ab, c_ac = d * f - e * e, c * e - b * f, b * e - c * d
    c_dd, c_de, c_ff = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c_aa + b * c_ab + c * c_ac
    out[0, 0] = c_aa / det
    out[0, 1] = out[1, 0] = c_ab / det
    out[0, 2] = out[2, 0] = c_ac / det
    out[1, 1] = c_dd / det
    out[1, 2] = out[2, 1] = c_de / det
    out[2, 2] = c_ff / det


@njit(cache=True, inline="always")
def _sandwich(left: np.ndarray, middle: np.ndarray, out: np.ndarray, scale: float) -> None:
    """``out = scale · L M L`` for symmetric 3 × 3 ``L`` (``out`` not ``M``)."""
    for r in range(3):
        for c in range(3):
            total = 0.0
            for a in range(3):
                inner = 0.0
                for b in range(3):
                    inner += middle[a, b] * left[b, c]
                total += left[r, a] * inner
            out[r, c] = scale * total


@njit(cache=True)
def _forward(p0: np.ndarray, moments: np.ndarray, q: float, k: float, scenario: int, horizon: int,
             covariances: np.ndarray, inverses: np.ndarray) -> None:
    """Scenario ``scenario``'s ``P_0 .. P_T`` into ``covariances`` (T + 1, 3, 3) and ``W_0 .. W_{T-1}`` into
    ``inverses`` (T, 3, 3)."""
    first = covariances[0]
    first[0, 0], first[0, 1], first[0, 2] = p0[0], p0[1], p0[2]
    first[1, 0], first[1, 1], first[1, 2] = p0[1], p0[3], p0[4]
    first[2, 0], first[2, 1], first[2, 2] = p0[2], p0[4], p0[5]
    for i in range(horizon):
        p = covariances[i]
        w = inverses[i]
        _inverse(p[0, 0] + q, p[0, 1], p[0, 2], p[1, 1] + q, p[1, 2], p[2, 2] + q, w)
        m = moments[scenario * horizon + i]
        _inverse(w[0, 0] + k * m[2], w[0, 1] + k * m[3], w[0, 2] + k * m[0], w[1, 1] + k * m[4], w[1, 2] + k * m[1],
                 w[2, 2] + k, covariances[i + 1])


@njit(cache=True)
def position_criteria(p0: np.ndarray, moments: np.ndarray, q: float, k: float, n_scenarios: int, horizon: int,
                      out: np.ndarray) -> None:
    """``out[i] = c_i`` (T,) (module docstring)."""
    covariances, inverses = np.empty((horizon + 1, 3, 3)), np.empty((horizon, 3, 3))
    for i in range(horizon):
        out[i] = 0.0
    for scenario in range(n_scenarios):
        _forward(p0, moments, q, k, scenario, horizon, covariances, inverses)
        for i in range(horizon):
            out[i] += covariances[i + 1, 0, 0] + covariances[i + 1, 1, 1]


@njit(cache=True)
def position_criteria_tangent(p0: np.ndarray, moments: np.ndarray, q: float, k: float, n_scenarios: int,
                              horizon: int, d_p0: np.ndarray, d_moments: np.ndarray, out: np.ndarray) -> None:
    """``out[i] = dc_i`` (T,) for the tangents ``d_p0`` (6,) and ``d_moments`` (S T, 5) (module docstring)."""
    covariances, inverses = np.empty((horizon + 1, 3, 3)), np.empty((horizon, 3, 3))
    d_p, d_w = np.empty((3, 3)), np.empty((3, 3))
    for i in range(horizon):
        out[i] = 0.0
    for scenario in range(n_scenarios):
        _forward(p0, moments, q, k, scenario, horizon, covariances, inverses)
        d_p[0, 0], d_p[0, 1], d_p[0, 2] = d_p0[0], d_p0[1], d_p0[2]
        d_p[1, 0], d_p[1, 1], d_p[1, 2] = d_p0[1], d_p0[3], d_p0[4]
        d_p[2, 0], d_p[2, 1], d_p[2, 2] = d_p0[2], d_p0[4], d_p0[5]
        for i in range(horizon):
            _sandwich(inverses[i], d_p, d_w, -1.0)
            dm = d_moments[scenario * horizon + i]
            d_w[0, 0] += k * dm[2]
            d_w[0, 1] += k * dm[3]
            d_w[1, 0] += k * dm[3]
            d_w[0, 2] += k * dm[0]
            d_w[2, 0] += k * dm[0]
            d_w[1, 1] += k * dm[4]
            d_w[1, 2] += k * dm[1]
            d_w[2, 1] += k * dm[1]
            _sandwich(covariances[i + 1], d_w, d_p, -1.0)
            out[i] += d_p[0, 0] + d_p[1, 1]


@njit(cache=True)
def position_criteria_adjoint(p0: np.ndarray, moments: np.ndarray, q: float, k: float, n_scenarios: int,
                              horizon: int, seeds: np.ndarray, adj_p0: np.ndarray, adj_moments: np.ndarray) -> None:
    """The adjoints ``adj_p0`` (6,) and ``adj_moments`` (S T, 5) of the seeds ``c̄`` (T,) (module docstring)."""
    covariances, inverses = np.empty((horizon + 1, 3, 3)), np.empty((horizon, 3, 3))
    bar_p, bar_y = np.empty((3, 3)), np.empty((3, 3))
    for j in range(6):
        adj_p0[j] = 0.0
    for scenario in range(n_scenarios):
        _forward(p0, moments, q, k, scenario, horizon, covariances, inverses)
        bar_p[:, :] = 0.0
        for i in range(horizon - 1, -1, -1):
            bar_p[0, 0] += seeds[i]
            bar_p[1, 1] += seeds[i]
            _sandwich(covariances[i + 1], bar_p, bar_y, -1.0)
            am = adj_moments[scenario * horizon + i]
            am[0] = k * (bar_y[0, 2] + bar_y[2, 0])
            am[1] = k * (bar_y[1, 2] + bar_y[2, 1])
            am[2] = k * bar_y[0, 0]
            am[3] = k * (bar_y[0, 1] + bar_y[1, 0])
            am[4] = k * bar_y[1, 1]
            _sandwich(inverses[i], bar_y, bar_p, -1.0)
        adj_p0[0] += bar_p[0, 0]
        adj_p0[1] += bar_p[0, 1] + bar_p[1, 0]
        adj_p0[2] += bar_p[0, 2] + bar_p[2, 0]
        adj_p0[3] += bar_p[1, 1]
        adj_p0[4] += bar_p[1, 2] + bar_p[2, 1]
        adj_p0[5] += bar_p[2, 2]


def warm_up() -> float:
    """Compile (or load from the cache) before the first solve, for the argument types the solver passes (the inputs
    read-only, as CasADi's input buffers are, or writable); returns the wall time, s."""
    started = time.perf_counter()
    p0 = np.array([100.0, 1.0, 0.0, 100.0, 0.0, 50.0])
    moments = np.tile([0.0, 0.0, 1e-3, 0.0, 1e-3], (4, 1))
    seeds = np.ones(2)
    for writable in (True, False):
        arrays = [array.copy() for array in (p0, moments, seeds, p0, moments)]
        for array in arrays:
            array.setflags(write=writable)
        a_p0, a_moments, a_seeds, a_dp0, a_dmoments = arrays
        position_criteria(a_p0, a_moments, 1.0, 0.1, 2, 2, np.empty(2))
        position_criteria_tangent(a_p0, a_moments, 1.0, 0.1, 2, 2, a_dp0, a_dmoments, np.empty(2))
        position_criteria_adjoint(a_p0, a_moments, 1.0, 0.1, 2, 2, a_seeds, np.empty(6), np.empty((4, 5)))
    return time.perf_counter() - started
