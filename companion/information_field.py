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

Resolution (measured, see docs/notes/what-is-flown.md): the field is computed on its own lattices,
never on the DEM's grid, so the MPC sees the same field on a 30 m and on a 2.5 km DEM of the same
surface. The rule, from the physics of the plan (:func:`field_levels`):

- *blur floor* ``b_min`` = the distance one MPC stage can fly, ``stage_periods × Δ × U_max / c``
  (100 m at the defaults): the plan samples the terrain at stage ends that far apart, so it cannot
  steer by finer detail; and a Gaussian narrower than a cell does nothing (on a 2 km DEM the old
  field at small blur was the raw piecewise cubic of 2 km cells, and Ipopt stopped at its iteration
  limit on 37-80 % of the steps);
- *levels* ``b_k = b_min 2^{k/2}`` (ratio √2, as the old 0-1200 m table), the field linear in ``b``
  between two adjacent levels;
- per level, the slopes are *sampled* at ``b_k / 4`` from the map's C² spline (four samples per blur
  standard deviation: sampling then errs by ~exp(-2π² 4²), the truncation at 4 std by ~6e-5), smoothed
  there, and
  the smoothed moments tabulated at ``b_k / 2`` (two nodes per blur standard deviation: the bicubic
  interpolant of a field smoothed by ``b`` at spacing ``b/2`` is within ~1e-3 of it, measured in the
  tests), so every level costs the same whatever the map's size and spacing.

:func:`smoothed_moments` computes one level's smoothed moments on a block of its lattice;
:mod:`companion.field_window` keeps a fixed-size window of them around the vehicle for the MPC.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi
import numpy as np
from scipy.ndimage import gaussian_filter

__all__ = ["FieldLevels", "field_levels", "smoothed_moments", "moment_measurement_information",
           "casadi_moment_measurement_information", "terrain_moments", "blur_interpolation"]

#: Levels per doubling of the blur (ratio √2 between adjacent levels).
LEVELS_PER_DOUBLING = 2
#: Number of levels: ``b_min`` to ``16 b_min`` (100-1600 m at the defaults; the old table went to 1200 m).
N_LEVELS = 9
#: Slope samples per blur standard deviation (the lattice on which the Gaussian is applied).
SAMPLES_PER_BLUR = 4
#: Field nodes per blur standard deviation (the bicubic spline the MPC evaluates).
NODES_PER_BLUR = 2
#: Gaussian truncation, standard deviations (``scipy.ndimage.gaussian_filter``'s default).
GAUSSIAN_TRUNCATE = 4.0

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




@dataclass(frozen=True)
class FieldLevels:
    """The blur levels ``b_k`` (m, increasing) and, per level, its sample and node spacings (m)."""

    blur_m: tuple[float, ...]

    @property
    def sample_spacing_m(self) -> tuple[float, ...]:
        """``b_k / SAMPLES_PER_BLUR``: where the slopes are sampled and smoothed."""
        return tuple(b / SAMPLES_PER_BLUR for b in self.blur_m)

    @property
    def node_spacing_m(self) -> tuple[float, ...]:
        """``b_k / NODES_PER_BLUR``: the nodes of the level's bicubic spline."""
        return tuple(b / NODES_PER_BLUR for b in self.blur_m)


def stage_distance_m(stage_periods: int, period_s: float, u_max: float, damping_c: float) -> float:
    """The farthest one MPC stage flies: ``stage_periods × Δ × v_max`` with ``v_max = U_max / c``."""
    return float(stage_periods) * float(period_s) * float(u_max) / float(damping_c)


def field_levels(stage_distance: float) -> FieldLevels:
    """``b_k = b_min 2^{k / LEVELS_PER_DOUBLING}``, ``k = 0 .. N_LEVELS - 1``, with ``b_min`` the stage distance
    (see the module docstring for why)."""
    if not np.isfinite(stage_distance) or stage_distance <= 0:
        raise ValueError(f"stage distance must be > 0 (got {stage_distance!r})")
    return FieldLevels(tuple(float(stage_distance) * 2.0 ** (k / LEVELS_PER_DOUBLING) for k in range(N_LEVELS)))


def blur_interpolation(levels_m, blur_m: float) -> tuple[int, float]:
    """``(k, w)`` with ``E[m](b) = (1 - w) E_k + w E_{k+1}``: linear in ``b`` between the levels around
    ``b``, which is clamped to ``[b_0, b_{L-1}]`` (at the top, ``k = L - 2`` and ``w = 1``)."""
    levels = np.asarray(levels_m, dtype=float)
    b = float(np.clip(blur_m, levels[0], levels[-1]))
    k = int(np.clip(np.searchsorted(levels, b, side="right") - 1, 0, levels.size - 2))
    return k, float((b - levels[k]) / (levels[k + 1] - levels[k]))


def gaussian_radius_samples(blur_m: float, spacing_m: float) -> int:
    """Half-width in samples of ``scipy.ndimage.gaussian_filter``'s kernel: ``int(truncate σ + 0.5)``, σ in samples."""
    return int(GAUSSIAN_TRUNCATE * blur_m / spacing_m + 0.5)


def smoothed_moments(terrain, blur_m: float, spacing_m: float, first: tuple[int, int],
                     shape: tuple[int, int]) -> np.ndarray:
    r"""``E[m]`` smoothed by ``b`` on a block of the lattice ``(i Δ_s, j Δ_s)`` (``Δ_s`` = ``spacing_m``):

    .. math::  E[m](n_i, e_j; b) = \sum_{p, q} g_b(i - p) g_b(j - q)\, m(\mathrm{clamp}(p Δ_s), \mathrm{clamp}(q Δ_s)),

    ``g_b`` the normalised sampled Gaussian of std ``b/Δ_s`` samples truncated at 4 std, the slopes of
    the map's C² spline at lattice points clamped to the map (the nearest edge value beyond it). The
    block ``i = first[0] .. first[0] + shape[0] - 1`` (likewise ``j``) is padded by the kernel's
    half-width before filtering, so its values do not depend on the block: two blocks agree exactly
    where they overlap. Returns ``(5, shape[0], shape[1])``.
    """
    pad = gaussian_radius_samples(blur_m, spacing_m)
    rows = (np.arange(first[0] - pad, first[0] + shape[0] + pad)) * spacing_m
    cols = (np.arange(first[1] - pad, first[1] + shape[1] + pad)) * spacing_m
    n0, n1, e0, e1 = terrain.extent
    grid_n, grid_e = np.meshgrid(np.clip(rows, n0, n1), np.clip(cols, e0, e1), indexing="ij")
    _, grad_n, grad_e = terrain.elevation_and_gradient(grid_n.ravel(), grid_e.ravel())
    exact = terrain_moments(grad_n, grad_e).reshape(rows.size, cols.size, N_MOMENTS)
    sigma = blur_m / spacing_m
    inner = (slice(pad, pad + shape[0]), slice(pad, pad + shape[1]))
    return np.stack([gaussian_filter(exact[:, :, i], sigma, mode="nearest", truncate=GAUSSIAN_TRUNCATE)[inner]
                     for i in range(N_MOMENTS)])
