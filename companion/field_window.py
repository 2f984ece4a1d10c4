r"""A fixed-size window of the information field around the vehicle, for the MPC.

The MPC reads the smoothed slope moments ``E[m](n, e; b)`` of :mod:`companion.information_field` at
its scenario points. Instead of tabulating them over the whole map (on a 1201 × 1201 SRTM tile that
was 134 s and 9 GB to build a solver with the tables baked in as constants), the field is kept on a
window of ``n_cells × n_cells`` nodes around the cloud, per blur level, and the window's bicubic
B-spline coefficients are the state of a CasADi function of the scenario points
(:class:`companion.field_window_function.WindowMoments`): the solver is built once per flight, its size
independent of the map, and the window is recomputed in numpy (milliseconds) when the cloud drifts
towards its edge or the blur moves to another pair of levels.

Per level ``b_k`` (nodes ``Δ_k = b_k / 2`` apart on the lattice ``(I Δ_k, J Δ_k)``, anchored at the map
origin so that a re-centred window has the same nodes): the smoothed moments at the window's nodes
and ``SPLINE_MARGIN`` more on every side (:func:`companion.information_field.smoothed_moments`), the
not-a-knot bicubic spline of those (:class:`terrain.TerrainMap`), and its coefficients cropped to the
window. A uniform B-spline restricted to a sub-grid is the B-spline of the cropped coefficients, so
inside the window the field is that spline exactly; the margin's end conditions reach the window only
through the spline's decay factor ``2 - √3`` per node, ``(2 - √3)^10 ≈ 2e-6`` of the field.

Each of two slots holds one level (level ``k`` in slot ``k mod 2``, so that moving up or down one level
keeps the other slot's window), with its origin, inverse spacing and blend weight:

.. math::  E[m](n, e; b) = (1 - w) S_k(n, e) + w S_{k+1}(n, e),

``S_k`` evaluated as ``w(u)ᵀ C[i:i+4, j:j+4] w(v)`` with the cell ``(i, j)`` and the local coordinates
``(u, v)`` of the point (:mod:`companion.field_window_kernels`, which also gives the derivatives). Points
outside the window are clamped to it (constant extension, as points outside the map were).

How it was evaluated before (``benchmarks/mpc_solver_variants.py`` keeps it, the ``gather`` field): the
coefficients as NLP parameters, gathered by a symbolic index in the MX graph (CasADi ``GetNonzerosParam``),
0.3 ms per objective evaluation of 200 points and 0.75 ms with its gradient, most of both, against 0.04 and
0.08 ms for the compiled function. CasADi 3.8's parametric ``casadi.bspline(x, coeffs_MX, ...)`` was measured
before that: 52 ms per evaluation of 200 points of a 100 × 100 window (the coefficient vector is copied per point).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import cast

import numpy as np

from dualnav.companion.information_field import (N_MOMENTS, NODES_PER_BLUR, SAMPLES_PER_BLUR, FieldLevels,
                                                  blur_interpolation, smoothed_moments)
from dualnav.terrain.terrain_map import TerrainMap

__all__ = ["InformationWindow", "WindowLevel", "window_cells", "SPLINE_MARGIN", "SLOT_PARAMETERS"]

log = logging.getLogger(__name__)

#: Extra nodes on each side of a window whose not-a-knot ends are cropped away: ``(2 - √3)^10 ≈ 2e-6``.
SPLINE_MARGIN = 10
#: Parameters per slot: origin north, origin east (m, the window's node 0), 1/spacing (1/m), weight.
SLOT_PARAMETERS = 4
#: Scenario spread covered by the window, in the cloud's horizontal standard deviations.
SPREAD_STDS = 3.0


def window_cells(reach_m: float, recentre_margin_m: float, blur_floor_m: float, information_blur: float) -> int:
    """Cells across the window (even): ``2 ⌈(R + M + 3 σ_0) / Δ_0⌉`` with ``R`` the plan's reach, ``M`` how far the
    cloud may drift before the window is re-centred, ``σ_0 = b_0 / max(information_blur, 0.5)`` the cloud's std at
    the lowest level and ``Δ_0 = b_0 / 2`` its node spacing. A level ``b_k`` has the same number of cells
    ``Δ_k = b_k / 2`` apart, so its window covers ``R + M + 3 σ`` at every level (it grows with the blur)."""
    spacing = blur_floor_m / NODES_PER_BLUR
    spread = SPREAD_STDS * blur_floor_m / max(information_blur, 0.5)
    return 2 * int(math.ceil((reach_m + recentre_margin_m + spread) / spacing))


@dataclass(frozen=True)
class WindowLevel:
    """One level's window: nodes ``(I Δ, J Δ)`` for ``I = centre[0] - n/2 .. centre[0] + n/2`` (likewise ``J``)."""

    level: int
    blur_m: float
    spacing_m: float
    centre: tuple[int, int]
    n_cells: int
    coefficients: np.ndarray  # (5, n + 3, n + 3), row-major flat in the NLP
    moment_maps: tuple  # the five splines on the window plus margin (numpy evaluation)

    @property
    def origin_m(self) -> tuple[float, float]:
        """``(north, east)`` of the window's node 0."""
        half = self.n_cells // 2
        return (self.centre[0] - half) * self.spacing_m, (self.centre[1] - half) * self.spacing_m

    @property
    def half_width_m(self) -> float:
        return 0.5 * self.n_cells * self.spacing_m

    def covers(self, mean_ne, need_m: float) -> bool:
        """The box ``mean ± need`` lies inside the window (or, if it cannot, the mean is within one node of the
        centre: a cloud wider than the window keeps its window until it moves)."""
        centre = np.array(self.centre, dtype=float) * self.spacing_m
        offset = float(np.max(np.abs(np.asarray(mean_ne, dtype=float) - centre)))
        return offset <= max(self.half_width_m - need_m, 0.0) + self.spacing_m

    def values(self, north, east) -> np.ndarray:
        """numpy ``S_k`` at points clamped to the window: ``(5,) + shape``."""
        n0, e0 = self.origin_m
        width = self.n_cells * self.spacing_m
        north = np.clip(np.asarray(north, dtype=float), n0, n0 + width)
        east = np.clip(np.asarray(east, dtype=float), e0, e0 + width)
        return np.stack([spline.elevation(north, east) for spline in self.moment_maps])

    @classmethod
    def compute(cls, terrain, levels: FieldLevels, level: int, centre_ne, n_cells: int) -> WindowLevel:
        """The window of ``level`` centred on the node nearest ``centre_ne`` (see the module docstring)."""
        blur, spacing, sample_spacing = (levels.blur_m[level], levels.node_spacing_m[level],
                                         levels.sample_spacing_m[level])
        ratio = SAMPLES_PER_BLUR // NODES_PER_BLUR
        centre = cast(tuple[int, int], tuple(int(round(float(c) / spacing)) for c in centre_ne))
        low = [c - n_cells // 2 - SPLINE_MARGIN for c in centre]
        nodes = n_cells + 1 + 2 * SPLINE_MARGIN
        samples = smoothed_moments(terrain, blur, sample_spacing, (ratio * low[0], ratio * low[1]),
                                   (ratio * (nodes - 1) + 1, ratio * (nodes - 1) + 1))[:, ::ratio, ::ratio]
        north = (low[0] + np.arange(nodes)) * spacing
        east = (low[1] + np.arange(nodes)) * spacing
        maps = tuple(TerrainMap(north, east, samples[i], name=f"information moment {i}") for i in range(N_MOMENTS))
        keep = slice(SPLINE_MARGIN, SPLINE_MARGIN + n_cells + 3)
        coefficients = np.stack([spline.bspline_coefficients[keep, keep] for spline in maps])
        return cls(level, blur, spacing, centre, n_cells, coefficients, maps)


class InformationWindow:
    """The MPC's view of the information field: two level slots of a fixed-size window (see the module docstring).

    Args:
        terrain: the map.
        levels: the blur levels (:func:`companion.information_field.field_levels`).
        n_cells: cells across every level's window (:func:`window_cells`).
        reach_m: how far the plan flies (``T`` stages), for the re-centring rule.
    """

    def __init__(self, terrain, levels: FieldLevels, n_cells: int, reach_m: float):
        if n_cells < 2 or n_cells % 2:
            raise ValueError(f"n_cells: must be even and >= 2 (got {n_cells})")
        self.terrain = terrain
        self.levels = levels
        self.n_cells = int(n_cells)
        self.reach_m = float(reach_m)
        self.slots: list[WindowLevel | None] = [None, None]
        self.weights = np.zeros(2)
        self.recomputations = 0
        #: The slots as :mod:`companion.field_window_kernels` reads them: the coefficients (2, 5 (n + 3)²), row per
        #: slot (zeros while empty), and :meth:`slot_parameters`; kept up to date by :meth:`update`.
        self.kernel_coefficients = np.zeros((2, self.coefficients_per_slot))
        self.kernel_slots = np.zeros(2 * SLOT_PARAMETERS)

    @property
    def coefficients_per_slot(self) -> int:
        return N_MOMENTS * (self.n_cells + 3) ** 2

    def update(self, mean_ne, spread_m: float, blur_m: float) -> list[int]:
        """Point the slots at the two levels around ``blur_m`` (:func:`blur_interpolation`), re-centring a level's
        window on ``mean_ne`` when the box ``mean ± (reach + 3 spread)`` leaves it; returns the slots recomputed.
        A level of weight 0 (at the floor, the blur is exactly ``b_0``) is left as it is: it contributes nothing."""
        k, w = blur_interpolation(self.levels.blur_m, blur_m)
        need = self.reach_m + SPREAD_STDS * float(spread_m)
        changed = []
        for level, weight in ((k, 1.0 - w), (k + 1, w)):
            slot = level % 2
            current = self.slots[slot]
            if weight == 0.0:
                continue
            if current is None or current.level != level or not current.covers(mean_ne, need):
                started = time.perf_counter()
                window = WindowLevel.compute(self.terrain, self.levels, level, mean_ne, self.n_cells)
                self.slots[slot] = window
                self.kernel_coefficients[slot] = window.coefficients.ravel()
                self.recomputations += 1
                changed.append(slot)
                log.debug("information window: level %d (b = %.0f m) centred at %s in %.1f ms", level,
                          self.levels.blur_m[level], window.origin_m, 1e3 * (time.perf_counter() - started))
        self.weights[k % 2], self.weights[(k + 1) % 2] = 1.0 - w, w
        self.kernel_slots[:] = self.slot_parameters()
        return changed

    def slot_parameters(self) -> np.ndarray:
        """``(2 × SLOT_PARAMETERS,)``: per slot origin north, origin east, 1/spacing, weight (zeros while empty)."""
        values = np.zeros(2 * SLOT_PARAMETERS)
        for slot, level in enumerate(self.slots):
            if level is not None:
                values[slot * SLOT_PARAMETERS:(slot + 1) * SLOT_PARAMETERS] = [*level.origin_m, 1.0 / level.spacing_m,
                                                                               self.weights[slot]]
        return values

    def slot_coefficients(self, slot: int) -> np.ndarray:
        """The slot's coefficients, flat (``m (n + 3)² + a (n + 3) + b``; zeros while empty): a view of
        :attr:`kernel_coefficients`."""
        return self.kernel_coefficients[slot]

    def values(self, north, east) -> np.ndarray:
        """numpy ``E[m]`` at the points for the current slots and weights: ``(5,) + shape``."""
        total = np.zeros((N_MOMENTS,) + np.broadcast(np.asarray(north), np.asarray(east)).shape)
        for slot, level in enumerate(self.slots):
            if level is not None and self.weights[slot] != 0.0:
                total += self.weights[slot] * level.values(north, east)
        return total
