r"""Where the dual policy may look for a fix near the target: the localising terrain and the seek set.

While the filter is not localised, ``fisher-drift`` releases its drift constraint inside the *seek set*
``{|p̂ - p*| ≤ R_seek}`` around the target (:meth:`companion.mpc_fisher.FisherDriftMpc.drift_active`) and
keeps its plan inside it (the policy also grows the set while its plan sits on the edge). A fixed radius fails in two
ways, both measured: where the relief that can localise the filter lies beyond the radius, the vehicle rides the set's
edge over flat ground, and where the relief is inside but farther than the blur of the plan's field, the plan cannot see
it. This module sizes both from the map, once per flight, on a lattice around the target.

**Localising terrain.** With ``C_b(n, e)`` the covariance of the slopes smoothed by ``b`` (the field's
finest level, :func:`companion.information_field.smoothed_moments`), the 2 × 2 matrix
``E[∇h ∇hᵀ] - E[∇h] E[∇h]ᵀ``, ``n`` altimeter readings there of variance ``σ_alt²`` give the linearised
horizontal information ``J = (n / σ_alt²) C_b``: the reading is ``-d - h(p)`` with the height ``d``
unknown too, and the horizontal block of the inverse of ``[[E ∇h∇hᵀ, E ∇h], [E ∇hᵀ, 1]]`` is ``C_b⁻¹``
(a constant slope says nothing of where along it the vehicle is). The policy takes the readings of
one MPC horizon, ``n = f_alt T Δ_stage`` (:func:`companion.policy` ``_seek_set``). A node *localises*
when that alone meets the arrival bound ``2 sqrt(tr J⁻¹) ≤ L``:

.. math::

   \operatorname{tr} C_b^{-1} = \frac{C_{nn} + C_{ee}}{C_{nn} C_{ee} - C_{ne}^2} \;\le\; \frac{n L^2}{4 σ_{alt}^2}.

(Measured on lake-ridge-west at 2 km cells, where area means make the relief a smooth ramp: the
second moments called a slope 1.8 km from the target localising, and the vehicle circled over it for
1300 s at a 2σ of 270-360 m; the covariance puts the nearest localising terrain 5.9 km out.)

(``L`` = 50 m, ``σ_alt`` = 2 m, 10 Hz, a 50 s horizon: ``tr C⁻¹ ≤ 7.8·10⁴``, e.g. slopes varying by
0.5 % in every direction; a ridge whose slopes all point one way never localises, however steep. The bound is
linearised and optimistic: the particle filter needs more than it says, which is why the set is
only where the search is allowed, not a promise of a fix.)

**Seek radius.** ``R_seek = max(R_0, d_loc + 3 b)``, ``d_loc`` the distance from the target to the nearest
localising node within ``R_max`` (``policy.fisher-drift.seek_radius_m`` and ``seek_radius_max_m``): the set holds
localising terrain at least one blur deep beyond the guide's erosion (below). None within ``R_max``: ``R_seek = R_0``,
with a warning.

**Guide.** While the filter seeks inside the seek set, the plan's field is blurred by the cloud's
own spread, so over flat ground it is flat and shows no way to the relief. A field blurred wider
would show it, but it also credits the flat ground near relief with the relief's information
(measured: blurred by 1 km, it credited a vehicle hovering over flat ground or one slope with
information in both axes, and it hovered there, detour seed 6 for 600 s while its 2σ grew from 60 m
to 170 m). Instead the plan is guided to ``q(x̂)``, the localising node inside the seek set nearest
to the estimate (a Euclidean distance transform of the lattice, with the nearest node's index), until
the estimate is within one lattice spacing of it; on the relief the field's own detail steers. The
guide's nodes are the localising nodes at least one blur inside the localising terrain (the mask
eroded by one blur; the mask itself where nothing is left), so the guide brings the vehicle onto the
relief, not to its edge (measured on lake-front at 600 m cells: guided to within 200 m of an edge node,
the vehicle hovered over the water there for 800 s).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_erosion, distance_transform_edt

from dualnav.companion.information_field import smoothed_moments

__all__ = ["localising_trace_bound", "localising_mask", "SeekSet"]

log = logging.getLogger(__name__)

#: Lattice nodes per blur standard deviation of the localising-terrain map.
NODES_PER_BLUR = 2
#: Depth of localising terrain the seek set takes in beyond its nearest node, in blurs.
SEEK_DEPTH_BLURS = 3.0


def localising_trace_bound(sigma_alt_m: float, readings: float, bound_2sigma_m: float) -> float:
    """``n L² / (4 σ_alt²)``: the largest ``tr C⁻¹`` (m⁰, slopes are dimensionless) at which ``n`` readings
    of variance ``σ_alt²`` bring the linearised posterior to ``2 sqrt(tr J⁻¹) ≤ L``."""
    if sigma_alt_m <= 0 or readings <= 0 or bound_2sigma_m <= 0:
        raise ValueError("sigma_alt_m, readings and bound_2sigma_m must be > 0")
    return float(readings) * float(bound_2sigma_m) ** 2 / (4.0 * float(sigma_alt_m) ** 2)


def localising_mask(moments: np.ndarray, trace_bound: float) -> np.ndarray:
    """``tr C⁻¹ ≤ trace_bound`` per node of smoothed moments ``(5, ...)`` (``h_n, h_e, h_n², h_n h_e, h_e²``),
    ``C = M - m mᵀ`` the slopes' covariance (``m = (E h_n, E h_e)``): the altimeter reads ``-d - h(p)``, and
    with the height ``d`` unknown the horizontal block of ``[[M, m], [mᵀ, 1]]⁻¹`` is ``C⁻¹``; a constant
    slope (``C = 0``) tells only ``d + ∇h·p``. Written as ``C_nn + C_ee ≤ bound · det C`` so that flat and
    constant-slope nodes (``det C = 0``) are simply False."""
    mean_n, mean_e = moments[0], moments[1]
    a, b, c = moments[2] - mean_n * mean_n, moments[3] - mean_n * mean_e, moments[4] - mean_e * mean_e
    det = a * c - b * b
    return (det > 0) & (a + c <= trace_bound * det)


@dataclass(frozen=True)
class SeekSet:
    """The seek radius and the distance to localising terrain, on a lattice around the target.

    radius_m: ``R_seek``; localising_distance_m: ``d_loc`` (inf: none within the search radius);
    origin_ne, spacing_m: the lattice; distance_m: ``(rows, cols)`` distance from each node to the
    nearest guide node (a localising node inside the seek set, one blur inside the localising terrain;
    inf everywhere when there is none); nearest: ``(2, rows, cols)`` that node's lattice index;
    blur_m: the blur of the moments.
    """

    radius_m: float
    localising_distance_m: float
    origin_ne: tuple[float, float]
    spacing_m: float
    distance_m: np.ndarray
    nearest: np.ndarray
    blur_m: float

    @classmethod
    def around(cls, terrain, target_ne, base_radius_m: float, max_radius_m: float, blur_m: float,
               trace_bound: float) -> SeekSet:
        """Map the localising nodes within ``max_radius_m`` of ``target_ne`` (lattice spacing ``blur_m / 2``,
        anchored at the map origin) and size the seek set (module docstring)."""
        spacing = float(blur_m) / NODES_PER_BLUR
        centre = np.asarray(target_ne, dtype=float)
        first = np.floor((centre - max_radius_m) / spacing).astype(int)
        count = int(np.ceil(2.0 * max_radius_m / spacing)) + 1
        moments = smoothed_moments(terrain, blur_m, spacing, (int(first[0]), int(first[1])), (count, count))
        north = (first[0] + np.arange(count)) * spacing
        east = (first[1] + np.arange(count)) * spacing
        n0, n1, e0, e1 = terrain.extent
        on_map = ((north[:, None] >= n0) & (north[:, None] <= n1)) & ((east[None, :] >= e0) & (east[None, :] <= e1))
        from_target = np.hypot(north[:, None] - centre[0], east[None, :] - centre[1])
        localising = localising_mask(moments, trace_bound) & on_map & (from_target <= max_radius_m)
        if localising.any():
            d_loc = float(from_target[localising].min())
            radius = max(float(base_radius_m), d_loc + SEEK_DEPTH_BLURS * float(blur_m))
            inside = localising & (from_target <= radius)
            interior = binary_erosion(inside, iterations=NODES_PER_BLUR)
            guides = interior if interior.any() else inside
            distance, nearest = distance_transform_edt(~guides, return_indices=True)
            distance = distance * spacing
        else:
            d_loc, radius = np.inf, float(base_radius_m)
            distance = np.full(localising.shape, np.inf)
            nearest = np.zeros((2, *localising.shape), dtype=int)
        return cls(radius, d_loc, (float(north[0]), float(east[0])), spacing, distance, nearest, float(blur_m))

    def _node(self, ne) -> tuple[np.ndarray, tuple[int, int]]:
        """The point and the index of the lattice node nearest to ``ne`` (clamped to the lattice)."""
        p = np.asarray(ne, dtype=float)[:2]
        rows, cols = self.distance_m.shape
        index = np.clip(np.round((p - np.asarray(self.origin_ne)) / self.spacing_m).astype(int), 0,
                        [rows - 1, cols - 1])
        return p, (int(index[0]), int(index[1]))

    def distance_to_localising_m(self, ne) -> float:
        """Distance (m) from the point ``ne`` to the nearest guide node (the lattice's nearest node; beyond
        the lattice, that node's value plus the distance to it)."""
        p, (i, j) = self._node(ne)
        node = np.asarray(self.origin_ne) + np.array([i, j]) * self.spacing_m
        return float(self.distance_m[i, j] + np.hypot(*(p - node)))

    def guide_ne(self, ne) -> np.ndarray | None:
        """The guide node nearest to ``ne`` (north, east), or None where the guide is off: no localising
        terrain, or ``ne`` within one lattice spacing of a guide node."""
        if not np.isfinite(self.localising_distance_m) or self.distance_to_localising_m(ne) <= self.spacing_m:
            return None
        _, (i, j) = self._node(ne)
        return np.asarray(self.origin_ne) + self.nearest[:, i, j] * self.spacing_m

    def describe(self) -> str:
        """One line for the log."""
        if not np.isfinite(self.localising_distance_m):
            return f"seek radius {self.radius_m:.0f} m: no localising terrain found near the target"
        return (f"seek radius {self.radius_m:.0f} m (nearest localising terrain {self.localising_distance_m:.0f} m "
                f"from the target)")
