r"""The terrain's expected information under position uncertainty: a smooth field for the MPC.

The altimeter reading's information at a state is ``Hᵀ R⁻¹ H`` with ``H``'s altimeter row
``a = (-∂h/∂n, -∂h/∂e, -1, 0, 0, 0)``; it depends on the position only through the five *moments*

.. math::  m(n, e) = (h_n,\ h_e,\ h_n^2,\ h_n h_e,\ h_e^2), \qquad h_n = ∂h_m/∂n,\ h_e = ∂h_m/∂e,

since ``E[Hᵀ R⁻¹ H] = W₀₀ E[a aᵀ] + E[a] W₀ᵥ G + Gᵀ Wᵥ₀ E[a]ᵀ + Gᵀ Wᵥᵥ G`` (``W = R⁻¹``,
``G = [0₃ₓ₃ I₃]``), and ``E[a aᵀ]`` and ``E[a]`` are linear in ``E[m]``.

The MPC's scenarios are draws from the particle cloud: a scenario state is known only to within the
cloud's spread. This module gives ``E[m]`` at a position whose horizontal coordinates are Gaussian
with standard deviation ``b`` per axis (``b = 0``: the exact moments of the map's spline). Averaging
the scenarios' smoothed moments is a kernel estimate of the expectation in the paper's cost, and it
has the property that matters over a wide flat area: where every scenario sits on flat ground the
exact moments are zero with zero gradient (the optimiser cannot see the rough relief 1 km away and
flies straight), while the smoothed field still slopes towards the relief.

Computation: the exact moments on the map grid (from the spline's gradient), a Gaussian filter per
level ``b ∈ levels`` (``scipy.ndimage.gaussian_filter``, nearest-value edges), and one CasADi B-spline
(bicubic in ``(n, e)`` with the map's not-a-knot coefficients, linear in ``b``) returning all five
moments of every level at once; built once per flight in well under a second.
"""

from __future__ import annotations

import casadi
import numpy as np
from scipy.ndimage import gaussian_filter

from terrain.terrain_map import bicubic_coefficients

__all__ = ["InformationField", "DEFAULT_BLUR_LEVELS_M", "moment_measurement_information",
           "casadi_moment_measurement_information", "terrain_moments"]

#: Smoothing levels ``b`` (m, per-axis standard deviation) at which the field is tabulated.
DEFAULT_BLUR_LEVELS_M = (0.0, 50.0, 100.0, 200.0, 300.0, 450.0, 650.0, 900.0, 1200.0)

N_MOMENTS = 5


def terrain_moments(grad_n, grad_e) -> np.ndarray:
    """``m = (h_n, h_e, h_n², h_n h_e, h_e²)`` stacked on a new last axis: ``(...,)`` -> ``(..., 5)``."""
    grad_n, grad_e = np.broadcast_arrays(np.asarray(grad_n, dtype=float), np.asarray(grad_e, dtype=float))
    return np.stack([grad_n, grad_e, grad_n * grad_n, grad_n * grad_e, grad_e * grad_e], axis=-1)


def _split_weights(measurement_cov):
    r = np.asarray(measurement_cov, dtype=float)
    if r.shape != (4, 4) or not np.allclose(r, r.T):
        raise ValueError(f"measurement_cov: expected a symmetric (4, 4) matrix (got shape {r.shape})")
    w = np.linalg.inv(r)
    g = np.hstack([np.zeros((3, 3)), np.eye(3)])
    return w[0, 0], w[0, 1:], w[1:, 1:], g


def moment_measurement_information(moments, measurement_cov) -> np.ndarray:
    """``E[Hᵀ R⁻¹ H]`` (6, 6) from the expected moments ``E[m]`` (5,) (see the module docstring).

    Equal to :func:`companion.fisher.expected_measurement_information` of ``S`` gradients when
    ``E[m]`` is the mean of their :func:`terrain_moments`.
    """
    m = np.asarray(moments, dtype=float).reshape(N_MOMENTS)
    w00, w0v, wvv, g = _split_weights(measurement_cov)
    ea = np.array([-m[0], -m[1], -1.0, 0.0, 0.0, 0.0])
    eaa = np.zeros((6, 6))
    eaa[:3, :3] = [[m[2], m[3], m[0]], [m[3], m[4], m[1]], [m[0], m[1], 1.0]]
    cross = np.outer(ea, w0v @ g)
    return w00 * eaa + cross + cross.T + g.T @ wvv @ g


def casadi_moment_measurement_information(moments, measurement_cov):
    """CasADi twin of :func:`moment_measurement_information`; ``moments`` a 5-vector (SX or MX)."""
    w00, w0v, wvv, g = _split_weights(measurement_cov)
    m = moments
    zero = casadi.DM.zeros(1, 1)
    ea = casadi.vertcat(-m[0], -m[1], -1.0, zero, zero, zero)
    top = casadi.vertcat(casadi.horzcat(m[2], m[3], m[0]), casadi.horzcat(m[3], m[4], m[1]),
                         casadi.horzcat(m[0], m[1], 1.0))
    eaa = casadi.diagcat(top, casadi.DM.zeros(3, 3))
    cross = casadi.mtimes(ea, casadi.DM(w0v @ g).T)
    return w00 * eaa + cross + cross.T + casadi.DM(g.T @ wvv @ g)


class InformationField:
    """``E[m](n, e; b)`` of a :class:`terrain.TerrainMap` (numpy on the tabulated levels, CasADi anywhere).

    Args:
        terrain: the map (its grid and spline).
        levels_m: increasing smoothing levels, the first 0.
    """

    def __init__(self, terrain, levels_m=DEFAULT_BLUR_LEVELS_M):
        levels = np.asarray(levels_m, dtype=float)
        if levels.ndim != 1 or levels.size < 2 or levels[0] != 0.0 or np.any(np.diff(levels) <= 0):
            raise ValueError(f"levels_m: expected increasing levels starting at 0 (got {list(levels_m)})")
        self.terrain = terrain
        self.levels_m = levels
        north, east = terrain.north_m, terrain.east_m
        grid_n, grid_e = np.meshgrid(north, east, indexing="ij")
        _, grad_n, grad_e = terrain.elevation_and_gradient(grid_n.ravel(), grid_e.ravel())
        exact = np.moveaxis(terrain_moments(grad_n, grad_e).reshape(north.size, east.size, N_MOMENTS), -1, 0)
        d_north, d_east = terrain.spacing_m
        tables = np.empty((N_MOMENTS, north.size, east.size, levels.size))
        for k, level in enumerate(levels):
            for i in range(N_MOMENTS):
                tables[i, :, :, k] = exact[i] if level == 0 else gaussian_filter(
                    exact[i], (level / d_north, level / d_east), mode="nearest")
        self.tables = tables  # (5, nr, nc, L): the smoothed moments on the map grid
        self._casadi_function = None

    def on_grid(self, level_index: int) -> np.ndarray:
        """The tabulated moments at level ``levels_m[level_index]``: ``(5, nr, nc)``."""
        return self.tables[:, :, :, level_index]

    def casadi_function(self) -> casadi.Function:
        """``Function('information_moments', [north, east, blur], [m (5,)])``: bicubic in ``(n, e)`` (the
        map's not-a-knot spline of each tabulated field), linear in ``blur``; inputs clamped to the map
        and to ``[0, levels_m[-1]]``. Built once and cached."""
        if self._casadi_function is None:
            knots_north, knots_east = self.terrain.bspline_knots
            levels = self.levels_m
            knots_level = np.concatenate([[levels[0]], levels, [levels[-1]]])  # degree 1, clamped
            coefficients = np.empty((N_MOMENTS, self.terrain.north_m.size + 2, self.terrain.east_m.size + 2, levels.size))
            for k in range(levels.size):
                for i in range(N_MOMENTS):
                    coefficients[i, :, :, k] = bicubic_coefficients(self.tables[i, :, :, k])
            spline = casadi.Function.bspline(
                "information_bspline", [knots_north.tolist(), knots_east.tolist(), knots_level.tolist()],
                coefficients.ravel(order="F").tolist(), [3, 3, 1], N_MOMENTS,
                {"lookup_mode": ["exact", "exact", "binary"]})
            north, east, blur = casadi.MX.sym("north"), casadi.MX.sym("east"), casadi.MX.sym("blur")
            n0, n1, e0, e1 = self.terrain.extent
            point = casadi.vertcat(casadi.fmin(casadi.fmax(north, n0), n1), casadi.fmin(casadi.fmax(east, e0), e1),
                                   casadi.fmin(casadi.fmax(blur, levels[0]), levels[-1]))
            self._casadi_function = casadi.Function("information_moments", [north, east, blur], [spline(point)],
                                                    ["north", "east", "blur"], ["moments"], {"never_inline": True})
        return self._casadi_function
