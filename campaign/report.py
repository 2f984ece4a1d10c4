"""What a campaign says: per-policy figures of merit (``campaign.json``) from the flight folders.

Every figure comes from what the flights wrote (``summary.json``, ``truth.csv``, ``estimates.csv``,
``diagnostics.csv``), never from a process's memory, so a report can be rebuilt from the folder alone.

Runs of different lengths: a flight ends when its estimate enters the target set ``C`` (or at the time
limit). On the common time grid the estimation error of an ended flight is *carried forward* from its
last estimate (the vehicle would hold there under ``α``), so every RMSE point averages over all
completed runs of the policy; ``in_flight`` counts the flights still flying at each time. For the
posterior Cramér-Rao bound an ended flight holds its last position, at rest. Two bounds are given:
along the policy's *mean* true trajectory (what the issue asked for; misleading when runs detour to
either side, since their mean then crosses the plateau) and Tichavský's recursion with the measurement
information averaged over the runs' own true trajectories (a lower bound on the RMSE over the runs:
the one to compare the RMSE with).
"""

from __future__ import annotations

import csv
import json
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dualnav.campaign.flights import FlightTask, is_complete
from dualnav.companion.fisher import initial_information, pcrb_along_trajectory
from dualnav.companion.plant_model import PlantModel
from dualnav.missions import Mission
from dualnav.sim.flight_report import read_truth_csv

__all__ = ["FlightRecord", "read_flight", "carry_forward", "rmse_over_runs", "quantiles", "mean_trajectory",
           "pcrb_of_trajectory", "held_trajectory", "errors_on_grid", "policy_figures", "build_report",
           "markdown_table", "RMSE_TIMES_S"]

#: Times (s) at which ``campaign.json`` reports the horizontal RMSE.
RMSE_TIMES_S = (30, 60, 120, 300, 600, 900)


@dataclass(frozen=True)
class FlightRecord:
    """One completed flight read back from its folder."""

    task: FlightTask
    summary: dict
    truth_t: np.ndarray  # (K,)
    truth_state: np.ndarray  # (K, 6)
    est_t: np.ndarray  # (M,)
    est_ne: np.ndarray  # (M, 2)
    solve_ms: np.ndarray  # solve times of the steps where an MPC ran (modes mpc and fallback)


def _read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        return header, [row for row in reader if row]


def read_flight(task: FlightTask) -> FlightRecord:
    """Read a complete flight's folder (``summary.json``, ``truth.csv``, ``estimates.csv``, ``diagnostics.csv``)."""
    folder = task.out_dir
    summary = json.loads((folder / "summary.json").read_text())
    truth = read_truth_csv(folder / "truth.csv")
    header, rows = _read_csv(folder / "estimates.csv")
    est = np.array(rows, dtype=float).reshape(-1, len(header))
    _, diag = _read_csv(folder / "diagnostics.csv")
    by_time: dict[str, dict[str, float]] = {}
    for t, name, value in diag:
        by_time.setdefault(t, {})[name] = float(value)
    solve = np.array([d["solve_ms"] for d in by_time.values() if d.get("mode") in (2.0, 3.0) and "solve_ms" in d])
    state = np.column_stack([truth[k] for k in ("north_m", "east_m", "down_m", "vn_m_s", "ve_m_s", "vd_m_s")])
    return FlightRecord(task, summary, truth["t_s"], state, est[:, 0], est[:, 1:3], solve)


def carry_forward(t_s: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Step-sample ``values`` (K, ...) taken at increasing times ``t_s`` (K,) onto ``grid`` (G,).

    ``out[g] = values[k]`` with ``k`` the last sample with ``t_s[k] <= grid[g]`` (1 ms tolerance); NaN
    before the first sample; the last value after the last sample (an ended flight holds its value).
    """
    t_s = np.asarray(t_s, dtype=float)
    values = np.asarray(values, dtype=float)
    index = np.searchsorted(t_s, np.asarray(grid, dtype=float) + 1e-3, side="right") - 1
    out = np.full((len(grid),) + values.shape[1:], np.nan)
    valid = index >= 0
    out[valid] = values[index[valid]]
    return out


def rmse_over_runs(errors: np.ndarray) -> np.ndarray:
    """``RMSE(t) = sqrt(mean_j e_j(t)²)`` over the runs (rows of ``errors`` (R, G)) that have a value at ``t``."""
    errors = np.asarray(errors, dtype=float)
    squared = np.where(np.isfinite(errors), errors**2, 0.0)
    count = np.isfinite(errors).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, np.sqrt(squared.sum(axis=0) / np.maximum(count, 1)), np.nan)


def quantiles(values, qs=(50, 90)) -> dict[str, float | None]:
    """``{"median": ..., "p90": ...}`` of the finite values (None when there are none)."""
    values = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    names = {50: "median"}
    return {names.get(q, f"p{q}"): (round(float(np.percentile(values, q)), 3) if values.size else None) for q in qs}


def held_trajectory(record: FlightRecord, grid: np.ndarray) -> np.ndarray:
    """A flight's true state (G, 6) on the grid; after its end it holds its last position at rest."""
    states = carry_forward(record.truth_t, record.truth_state, grid)
    states[grid > record.truth_t[-1] + 1e-3, 3:] = 0.0
    return states


def mean_trajectory(records: list[FlightRecord], grid: np.ndarray) -> np.ndarray:
    """Mean true state (G, 6) over the flights (each held after its end, :func:`held_trajectory`)."""
    return np.nanmean(np.array([held_trajectory(rec, grid) for rec in records]), axis=0)


def _bound_or_none(states: np.ndarray, mission: Mission, terrain) -> np.ndarray | None:
    try:
        return pcrb_of_trajectory(states, mission, terrain)
    except ValueError:  # the trajectory left the map: no bound
        return None


def _at_times(series: np.ndarray | None, grid: np.ndarray) -> dict[str, float | None]:
    """``{"30": value, ...}`` of a series on ``grid`` at :data:`RMSE_TIMES_S` (None where missing)."""
    out: dict[str, float | None] = {}
    for t in RMSE_TIMES_S:
        idx = np.flatnonzero(np.isclose(grid, t))
        if series is not None and idx.size and np.isfinite(series[idx[0]]):
            out[str(t)] = round(float(series[idx[0]]), 3)
        else:
            out[str(t)] = None
    return out


def pcrb_of_trajectory(states: np.ndarray, mission: Mission, terrain) -> np.ndarray:
    """Horizontal posterior Cramér-Rao bound (m) along ``states`` (G, 6), or over the runs' trajectories
    (R, G, 6) with the information averaged over them, on a 1-control-period grid.

    ``J_0 = diag(prior std)⁻²`` and, per period, ``J⁺ = (Q + A J⁻¹ Aᵀ)⁻¹ + n_alt Hᵀ R⁻¹ H`` with the
    plant's ``A``, ``Q`` over one control period and the information of the ``n_alt`` altimeter and
    velocity readings of a period counted at the period's state (``R / n`` as the reading covariance).
    """
    plant = mission.plant
    model = PlantModel.from_spec(plant)
    period = plant.control_period_s
    transition, _ = model.transition(period)
    process_cov = model.process_noise_cov(period)
    sensors = mission.sensors
    readings = max(1, int(round(sensors.altimeter_rate_hz * period)))
    r = np.diag([sensors.altimeter_sigma_m**2] + [sensors.velocity_sigma_m_s**2] * 3) / readings
    prior_cov = np.diag(np.square(mission.prior.std))
    return pcrb_along_trajectory(states, terrain, transition, process_cov, r, initial_information(prior_cov))


def errors_on_grid(records: list[FlightRecord], grid: np.ndarray) -> np.ndarray:
    """Each flight's horizontal estimation error on the grid, carried forward after its end: (R, G)."""
    return np.array([carry_forward(rec.est_t, _errors(rec), grid) for rec in records]).reshape(len(records), len(grid))


def policy_figures(records: list[FlightRecord], failed: list[dict], runs: int, grid: np.ndarray,
                   rmse: np.ndarray) -> dict:
    """The ``campaign.json`` entry of one policy (``rmse`` (G,): its RMSE over the runs on ``grid``)."""
    summaries = [rec.summary for rec in records]
    steps = sum(s.get("control_steps", 0) for s in summaries)
    fallbacks = sum(s.get("fallbacks", 0) for s in summaries)
    solve = np.concatenate([rec.solve_ms for rec in records]) if records else np.zeros(0)
    at = _at_times(rmse, grid)
    return {
        "runs": runs,
        "completed": len(records),
        "failed": len(failed),
        "failed_flights": failed,
        "reached_target": sum(bool(s["reached_target"]) for s in summaries),
        "localised_at_end": sum(bool(s.get("localised_at_end")) for s in summaries),
        "end_reasons": dict(sorted(Counter(s["end_reason"] for s in summaries).items())),
        "crashes": sum(bool(s["crashed"]) for s in summaries),
        "final_error_m": quantiles([s["final_horizontal_error_m"] for s in summaries]),
        "final_error_under_50_m": sum(1 for s in summaries if s["final_horizontal_error_m"] is not None
                                      and s["final_horizontal_error_m"] < 50.0),
        "miss_distance_m": quantiles([s["final_miss_distance_m"] for s in summaries]),
        "time_to_target_s": quantiles([s["time_to_target_s"] for s in summaries]),
        "time_to_localised_s": quantiles([s.get("time_to_localised_s") for s in summaries]),
        "horizontal_rmse_m_at_s": at,
        "control_steps": steps,
        "fallbacks": fallbacks,
        "fallback_fraction": round(fallbacks / steps, 5) if steps else None,
        "fallback_causes": dict(sorted(sum((Counter(s.get("fallback_causes") or {}) for s in summaries),
                                           Counter()).items())),
        "solver_failures": sum(s.get("solver_failures", 0) for s in summaries),
        "solve_time_ms": ({"median": round(float(np.median(solve)), 3),
                           "p95": round(float(np.percentile(solve, 95)), 3),
                           "max": round(float(np.max(solve)), 3)} if solve.size else None),
        "failsafes": sum(s.get("failsafes", 0) for s in summaries),
        "wall_time_s": quantiles([s["wall_time_s"] for s in summaries]),
    }


def _errors(rec: FlightRecord) -> np.ndarray:
    """Horizontal estimation error at each estimate time (truth at the same tick)."""
    truth_ne = carry_forward(rec.truth_t, rec.truth_state[:, :2], rec.est_t)
    return np.linalg.norm(rec.est_ne - truth_ne, axis=1)


def build_report(mission: Mission, terrain, tasks: list[FlightTask], runs: int, policies: list[str],
                 command: str = "") -> tuple[dict, dict]:
    """``(campaign.json content, series for the plots)`` from the flight folders of ``tasks``.

    The series: ``{"grid_s": (G,), policy: {"rmse": (G,), "pcrb": (G,), "in_flight": (G,),
    "final_errors": [...], "records": [...]}}``.
    """
    records: dict[str, list[FlightRecord]] = {p: [] for p in policies}
    failed: dict[str, list[dict]] = {p: [] for p in policies}
    for task in tasks:
        if is_complete(task):
            records[task.policy].append(read_flight(task))
            continue
        reason = "not flown"
        try:
            reason = json.loads((task.out_dir / "failed.json").read_text()).get("reason", reason)
        except (OSError, ValueError):
            pass
        failed[task.policy].append({"run": task.run, "seed": task.seed, "reason": reason})
    longest = max((rec.truth_t[-1] for recs in records.values() for rec in recs), default=mission.time_limit_s)
    period = mission.plant.control_period_s
    grid = np.arange(0.0, longest + 0.5 * period, period)
    report: dict[str, Any] = {
        "mission": mission.name,
        "map": mission.map.spec,
        "runs": runs,
        "policies": policies,
        "seeds": [mission.seed + j for j in range(runs)],
        "true_start": "drawn from the prior with each run's seed (common random numbers across policies)",
        "runs_of_different_lengths": "the estimation error of an ended flight is carried forward from its "
                                     "last estimate; RMSE at t averages over all completed runs",
        "command": command,
        "per_policy": {},
        "flights": [],
    }
    series: dict = {"grid_s": grid}
    for policy in policies:
        recs = records[policy]
        rmse = rmse_over_runs(errors_on_grid(recs, grid)) if recs else np.full(len(grid), np.nan)
        report["per_policy"][policy] = policy_figures(recs, failed[policy], runs, grid, rmse)
        in_flight = np.array([(grid <= rec.truth_t[-1] + 1e-3) for rec in recs]).reshape(len(recs), -1).sum(axis=0)
        entry = {"rmse": rmse, "in_flight": in_flight,
                 "final_errors": [rec.summary["final_horizontal_error_m"] for rec in recs], "records": recs,
                 "pcrb": None, "pcrb_runs": None}
        if recs:
            entry["pcrb"] = _bound_or_none(mean_trajectory(recs, grid), mission, terrain)
            entry["pcrb_runs"] = _bound_or_none(np.array([held_trajectory(rec, grid) for rec in recs]),
                                                mission, terrain)
        report["per_policy"][policy]["pcrb_m_at_s"] = {
            name: _at_times(entry[key], grid)
            for name, key in (("mean_trajectory", "pcrb"), ("over_the_runs", "pcrb_runs"))}
        series[policy] = entry
        for rec in recs:
            s = rec.summary
            report["flights"].append({k: s.get(k) for k in (
                "policy", "seed", "end_reason", "reached_target", "localised_at_end", "crashed", "sim_time_s",
                "wall_time_s", "time_to_target_s", "time_to_localised_s", "final_horizontal_error_m",
                "final_filter_2sigma_m", "final_miss_distance_m", "fallbacks",
                "control_steps")} | {"run": rec.task.run})
    return report, series


def markdown_table(report: dict) -> str:
    """The per-policy table of ``campaign.json`` as GitHub Markdown (for docs/results.md and ``campaign.md``)."""
    def cell(value, spec: str) -> str:
        return "–" if value is None else format(value, spec)

    times = [t for t in ("60", "300", "600") if any(e["horizontal_rmse_m_at_s"].get(t) is not None
                                                    for e in report["per_policy"].values())]
    header = ["policy", "flights", "arrived (in C, localised)", "crashes", "final error median (m)", "p90 (m)",
              "under 50 m", "miss distance median (m)", "time to C median (s)", "time to localised median (s)"] + [
              f"RMSE at {t} s (m)" for t in times] + ["fallbacks to α", "solve median (ms)", "solve p95 (ms)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for policy, e in report["per_policy"].items():
        solve = e["solve_time_ms"] or {}
        fraction = e["fallback_fraction"]
        row = [f"`{policy}`", f"{e['completed']}/{e['runs']}", str(e["reached_target"]), str(e["crashes"]),
               cell(e["final_error_m"]["median"], ".1f"), cell(e["final_error_m"]["p90"], ".1f"),
               str(e.get("final_error_under_50_m", "–")), cell(e["miss_distance_m"]["median"], ".0f"),
               cell(e["time_to_target_s"]["median"], ".0f"),
               cell((e.get("time_to_localised_s") or {}).get("median"), ".0f")]
        row += [cell(e["horizontal_rmse_m_at_s"].get(t), ".1f") for t in times]
        causes = ", ".join(f"{k} {v}" for k, v in (e.get("fallback_causes") or {}).items())
        row += [f"{e['fallbacks']} ({cell(None if fraction is None else 100 * fraction, '.2f')} %)"
                + (f": {causes}" if causes else ""),
                cell(solve.get("median"), ".1f"), cell(solve.get("p95"), ".1f")]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"
