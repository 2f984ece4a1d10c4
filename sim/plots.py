"""PNG plots of a flight: the trajectory over the shaded terrain, and the errors against time.

matplotlib with the non-interactive Agg backend (no screen needed). Axes are east (x) and north (y)
in the map's local metres, so the picture reads like a map.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import patheffects
from matplotlib.colors import LightSource

from dualnav.sim.flight_report import ErrorSeries

__all__ = ["plot_trajectory", "plot_errors", "draw_terrain", "pick_snapshots"]


def draw_terrain(ax, terrain, window=None, pixels: int = 400) -> None:
    """Hill-shaded elevation (``LightSource`` from the north-west) with a colour bar of metres.

    The surface drawn is the map's own interpolant (what the altimeter sees) sampled on a
    ``pixels × pixels`` raster over ``window`` (default: the whole map), so a coarse DEM shows the
    smooth surface that is flown, not blocks, and any window is filled to its edges."""
    n0, n1, e0, e1 = terrain.extent if window is None else window
    n, e = np.linspace(n0, n1, pixels), np.linspace(e0, e1, pixels)
    grid_n, grid_e = np.meshgrid(n, e, indexing="ij")
    z = terrain.elevation(grid_n.ravel(), grid_e.ravel()).reshape(grid_n.shape)
    light = LightSource(azdeg=315, altdeg=45)
    dn, de = n[1] - n[0], e[1] - e[0]
    shaded = light.shade(z[::-1], cmap=plt.cm.gist_earth, vert_exag=2.0, dx=de, dy=dn, blend_mode="soft",
                         vmin=float(np.min(z)), vmax=float(np.max(z)))
    ax.imshow(shaded, extent=(e[0], e[-1], n[0], n[-1]), origin="upper", interpolation="bilinear")
    mappable = plt.cm.ScalarMappable(cmap=plt.cm.gist_earth,
                                     norm=plt.Normalize(float(np.min(z)), float(np.max(z))))
    plt.colorbar(mappable, ax=ax, shrink=0.8, label="terrain elevation (m)")


def pick_snapshots(snapshots: list, count: int = 5) -> list:
    """Up to ``count`` snapshots evenly spread in time (always the first and the last)."""
    if len(snapshots) <= count:
        return list(snapshots)
    idx = np.unique(np.round(np.linspace(0, len(snapshots) - 1, count)).astype(int))
    return [snapshots[i] for i in idx]


def _window(terrain, points: list[np.ndarray], margin_m: float = 500.0):
    """A square window (north_min, north_max, east_min, east_max) around the points, inside the map."""
    pts = np.vstack([p.reshape(-1, 2) for p in points if p.size])
    n0, n1, e0, e1 = terrain.extent
    lo = pts.min(axis=0) - margin_m
    hi = pts.max(axis=0) + margin_m
    centre, half = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo))
    lo = np.maximum(centre - half, [n0, e0])
    hi = np.minimum(centre + half, [n1, e1])
    return lo[0], hi[0], lo[1], hi[1]


def plot_trajectory(path, terrain, truth_ne: np.ndarray, estimate_ne: np.ndarray, snapshots: list,
                    target_ne, prior_ne=None, title: str = "", ax=None, legend_inside: bool = False,
                    waypoints_ne=None) -> None:
    """Truth and estimated paths, particle clouds at a few times, start and target over the terrain, and
    the mission's waypoints (``waypoints_ne`` (W, 2), numbered from 0) when it has them.

    truth_ne (K, 2), estimate_ne (M, 2); snapshots: ``[(t_s, particles (n, 6)), ...]``.
    ``path=None`` with an ``ax`` draws into that axis (for side-by-side figures; ``legend_inside``
    puts the legend in the axis's lower-left corner instead of beside it).
    """
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(11, 7.5), dpi=110)
    chosen = pick_snapshots(snapshots)
    clouds = [p[:, :2] for _, p in chosen]
    target_ne = np.asarray(target_ne, dtype=float)[:2]
    window = _window(terrain, [truth_ne, estimate_ne, target_ne[None, :], *clouds,
                               *([] if waypoints_ne is None or not len(waypoints_ne)
                                 else [np.asarray(waypoints_ne)[:, :2]])])
    draw_terrain(ax, terrain, window)
    colours = plt.cm.plasma(np.linspace(0.1, 0.9, max(len(chosen), 1)))
    for (t, particles), colour in zip(chosen, colours):
        ax.scatter(particles[:, 1], particles[:, 0], s=2, color=colour, alpha=0.35, linewidths=0,
                   label=f"particles t={t:.0f} s")
    if len(truth_ne):
        ax.plot(truth_ne[:, 1], truth_ne[:, 0], "-", color="white", lw=2.2, label="true path",
                path_effects=[patheffects.Stroke(linewidth=4, foreground="black"), patheffects.Normal()])
        ax.plot(truth_ne[:1, 1], truth_ne[:1, 0], "o", color="white", mec="k", ms=8, label="true start")
    if len(estimate_ne):
        ax.plot(estimate_ne[:, 1], estimate_ne[:, 0], "--", color="red", lw=1.6, label="estimated path")
    if prior_ne is not None:
        ax.plot(prior_ne[1], prior_ne[0], "s", color="orange", mec="k", ms=8, label="prior mean")
    ax.plot(target_ne[1], target_ne[0], "*", color="yellow", mec="k", ms=18, label="target")
    if waypoints_ne is not None and len(waypoints_ne):
        waypoints_ne = np.asarray(waypoints_ne, dtype=float)
        ax.plot(waypoints_ne[:, 1], waypoints_ne[:, 0], "D:", color="cyan", mec="k", ms=8, lw=1.2,
                label="mission items")
        for k, (north, east) in enumerate(waypoints_ne):
            ax.annotate(str(k), (east, north), textcoords="offset points", xytext=(6, 6), color="white", fontsize=9,
                        path_effects=[patheffects.Stroke(linewidth=2, foreground="black"), patheffects.Normal()])
    ax.set_xlim(window[2], window[3])
    ax.set_ylim(window[0], window[1])
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title)
    if legend_inside:
        legend = ax.legend(loc="lower left", fontsize=7, framealpha=0.85)
    else:
        legend = ax.legend(loc="upper left", bbox_to_anchor=(1.25, 1.0), fontsize=8, framealpha=0.9)
    for handle in legend.legend_handles:
        if hasattr(handle, "set_sizes"):  # particle clouds: visible dots in the legend
            handle.set_sizes([25])
            handle.set_alpha(1.0)
    if own:
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)


def plot_errors(path, series: ErrorSeries, title: str = "") -> None:
    """True horizontal estimation error and the filter's own 2-sigma bound against time."""
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
    if len(series.t_s):
        ax.fill_between(series.t_s, 0, series.sigma2_m, color="tab:blue", alpha=0.2,
                        label="filter 2σ bound, 2√(P_nn+P_ee)")
        ax.plot(series.t_s, series.sigma2_m, color="tab:blue", lw=1)
        ax.plot(series.t_s, series.error_m, color="tab:red", lw=1.6, label="true horizontal error ‖p̂−p‖")
        ax.annotate(f"final {series.error_m[-1]:.1f} m", (series.t_s[-1], series.error_m[-1]),
                    textcoords="offset points", xytext=(-80, 12), fontsize=8)
        top = float(max(np.max(series.error_m), np.max(series.sigma2_m)))
        ax.set_ylim(0, top * 1.1 + 1)
        ax.set_yscale("symlog", linthresh=10.0)
    ax.set_xlabel("sim time (s)")
    ax.set_ylabel("horizontal error (m)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
