"""The campaign's PNGs: RMSE against time with the Cramér-Rao bounds (the paper's Figure 2), one run's
trajectories side by side (Figure 1, with the ``lq`` flight of the same run), and final errors."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from dualnav.sim.flight_report import read_particle_snapshots
from dualnav.sim.plots import plot_trajectory

__all__ = ["POLICY_COLOURS", "plot_rmse", "plot_final_errors", "plot_run_trajectories", "pick_showcase_run"]

#: The paper's colours: lq blue, fisher-drift red, fisher-distance green (alpha grey).
POLICY_COLOURS = {"lq": "tab:blue", "fisher-drift": "tab:red", "fisher-distance": "tab:green", "alpha": "0.4"}


def plot_rmse(path, series: dict, policies: list[str], title: str = "") -> None:
    """Horizontal RMSE over the runs against time (solid), the posterior Cramér-Rao bound with the
    information averaged over the runs' true trajectories (dashed) and along the policy's mean true
    trajectory (dotted); below, the number of flights still flying."""
    grid = series["grid_s"]
    fig, (ax, ax_n) = plt.subplots(2, 1, figsize=(10, 7.5), dpi=110, sharex=True, layout="constrained",
                                   gridspec_kw={"height_ratios": [3.2, 1]})
    for policy in policies:
        entry = series[policy]
        colour = POLICY_COLOURS.get(policy, None)
        runs = len(entry["records"])
        if not runs:
            continue
        ax.plot(grid, entry["rmse"], color=colour, lw=1.8, label=f"{policy} RMSE ({runs} runs)")
        if entry.get("pcrb_runs") is not None:
            ax.plot(grid, entry["pcrb_runs"], color=colour, lw=1.1, ls="--",
                    label=f"{policy} PCRB over the runs' trajectories")
        if entry["pcrb"] is not None:
            ax.plot(grid, entry["pcrb"], color=colour, lw=0.9, ls=":", label=f"{policy} PCRB of the mean trajectory")
        ax_n.step(grid, entry["in_flight"], where="post", color=colour, lw=1.4, label=policy)
    ax.set_yscale("log")
    ax.set_ylabel("horizontal RMSE (m)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=3, framealpha=0.9)
    ax.set_title(title or "horizontal RMSE over the Monte Carlo runs")
    ax.text(0.01, 0.02, "an ended flight's error is carried forward from its last estimate",
            transform=ax.transAxes, fontsize=7, color="0.3")
    ax_n.set_ylabel("flights flying")
    ax_n.set_xlabel("sim time (s)")
    ax_n.grid(True, alpha=0.3)
    fig.savefig(path)
    plt.close(fig)


def plot_final_errors(path, series: dict, policies: list[str], title: str = "") -> None:
    """Final true horizontal errors per policy: a box plot with every run as a dot (log scale)."""
    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=110)
    data = [np.asarray([v for v in series[p]["final_errors"] if v is not None], dtype=float) for p in policies]
    positions = np.arange(1, len(policies) + 1)
    shown = [(pos, d) for pos, d in zip(positions, data) if d.size]
    if shown:
        ax.boxplot([d for _, d in shown], positions=[pos for pos, _ in shown], widths=0.5, showfliers=False,
                   medianprops={"color": "black"})
    rng = np.random.default_rng(0)  # dot jitter only: not a simulation draw
    for pos, policy, d in zip(positions, policies, data):
        if d.size:
            ax.scatter(pos + rng.uniform(-0.15, 0.15, d.size), d, s=16, color=POLICY_COLOURS.get(policy), alpha=0.8,
                       zorder=3)
            ax.annotate(f"median {np.median(d):.1f} m", (pos, np.max(d)), textcoords="offset points",
                        xytext=(0, 8), ha="center", fontsize=8)
    ax.set_xticks(positions)
    ax.set_xticklabels(policies)
    ax.set_yscale("log")
    ax.set_ylabel("final horizontal estimation error (m)")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.set_title(title or "final estimation error per policy")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def pick_showcase_run(series: dict, policy: str = "fisher-drift", other: str = "lq") -> int | None:
    """The run shown in ``trajectory.png``: the first run both policies completed whose ``policy``
    flight reached the target (the median-error one among them, so the picture is typical)."""
    recs = {rec.task.run: rec for rec in series.get(policy, {}).get("records", [])}
    others = {rec.task.run for rec in series.get(other, {}).get("records", [])} if other in series else set(recs)
    common = [run for run in sorted(recs) if run in others]
    if not common:
        return None
    reached = [run for run in common if recs[run].summary["reached_target"]] or common
    reached.sort(key=lambda run: recs[run].summary["final_horizontal_error_m"] or 0.0)
    return reached[len(reached) // 2]


def plot_run_trajectories(path, terrain, mission, series: dict, run: int, policies: list[str]) -> None:
    """One run flown by each of ``policies`` (same true start and noise), side by side over the terrain."""
    records = [(p, next(rec for rec in series[p]["records"] if rec.task.run == run)) for p in policies]
    fig, axes = plt.subplots(1, len(records), figsize=(8.5 * len(records), 7.5), dpi=100, squeeze=False)
    for ax, (policy, rec) in zip(axes[0], records):
        truth_ne = rec.truth_state[:, :2]
        snapshots = read_particle_snapshots(rec.task.out_dir / "particles")
        s = rec.summary
        title = (f"{policy}, run {run} (seed {rec.task.seed}): final error {s['final_horizontal_error_m']:.0f} m, "
                 f"{'reached C' if s['reached_target'] else s['end_reason']} at {s['sim_time_s']:.0f} s")
        plot_trajectory(None, terrain, truth_ne, rec.est_ne, snapshots, mission.target.position_ned_m,
                        prior_ne=np.array(mission.prior.position_ned_m[:2]), title=title, ax=ax,
                        legend_inside=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
