"""Solve time of the MPC policies over a recorded flight's posteriors (median, p95, max per setting).

States: the companion's own particle filter (``dualnav.companion.estimator.build_filter``, the mission's prior,
particle counts and settings) is run offline along a recorded flight's ``truth.csv`` (one row per
control period: true state and the acceleration in force), with altimeter and velocity readings
simulated at the mission's 10 Hz from the truth (interpolated between rows by the plant model, the
residual to the next row spread linearly) and the mission's sensor noise. The :class:`Posterior` at
every control tick, up to the first one whose estimate is inside the target set ``C`` (where every
policy applies ``α(x̂)`` without solving), is a state; ``--stride k`` keeps every k-th. The filter is
seeded, so the states are the same on every run; they are cached in an ``.npz`` (``--states``).
Replaying the filter gives whole clouds (the MPC draws its scenarios from the particles) at every
period, which the flight's own ``particles/`` snapshots (every 30 s) and ``estimates.csv`` (moments
only) do not.

Timing: each policy is built once per setting with :func:`companion.policy.make_policy` from
``missions.load_mission(MAP).with_overrides(policy__n_scenarios=N_s, policy__horizon=T)`` (build time
reported separately), then ``policy.step(posterior)`` is timed over the states in flight order (so the
warm start works as in flight). The process is pinned to one core and every BLAS/OpenMP pool to one
thread, like the companion. ``lq`` has no scenarios: it runs over ``T`` only. A step that fails
(``success`` False) or is late (over the mission's ``solve_deadline_s``) is a failure, as in the
service. Iterations are the solver's, averaged over the steps that solved.

Variants (``--variants``): :data:`mpc_solver_variants.SOLVER_VARIANTS` of ``fisher-drift`` at one
setting (default ``N_s = 20, T = 10``; ``NAME+codegen``: the same with ``codegen_dir``, compiled once
into ``--codegen-dir``), each timed over the same states with the same random draws (the policy's
stream is seeded by the mission), and each one's ``u0`` compared with the reference variant's (the
first listed) at every state: the largest and median ``|Δu0|``, how often it exceeds 1e-3 m/s² over
all states and over those where both solved. Twice: along each variant's own warm-start chain (as
flown, the timed pass), and with every solve started from the reference's warm start at that state
(the same problem instance, so the objective values compare too: of the states where the two differ,
how often the variant's cost is lower or higher). The problem is nonconvex: along a chain, even a
rounding-level change (an SX graph of the same expressions) ends in another local minimum at a
quarter of the states, so the same-start pass is the one that tells whether two solvers solve the
same problem the same way.

Usage::

    dualnav-sim fly jacksboro --policy fisher-drift --out /tmp/mpcbench/flight --no-plots
    python benchmarks/bench_mpc.py --flight /tmp/mpcbench/flight --json mpc.json
    python benchmarks/bench_mpc.py --flight /tmp/mpcbench/flight --policies fisher-drift \\
        --n-scenarios 20 --horizons 10
    python benchmarks/bench_mpc.py --flight /tmp/mpcbench/flight --variants ipopt-lbfgs-mx-wrapped \\
        ipopt-lbfgs-mx ipopt-lbfgs-mx-extended ipopt-lbfgs-mx-extended+codegen ipopt-exact-mx sqp-qrqp-sx

Before timing, the script waits (60 s at a time, at most ``--max-wait``) for the 1-minute load average
to drop to ``--max-load``; each row records the load when it started (our own previous row counts
about 1.0 in it).
"""

from __future__ import annotations

import os

# One thread everywhere, before numpy and CasADi load their BLAS (the companion runs on one core).
for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
              "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from dualnav.companion.particle_filter import Posterior  # noqa: E402
from dualnav.companion.plant_model import PlantModel  # noqa: E402
from dualnav.companion.policy import make_policy  # noqa: E402
from dualnav.companion.estimator import build_filter  # noqa: E402
from dualnav.companion.service import build_feedback  # noqa: E402
from dualnav.missions import load_mission  # noqa: E402
from dualnav.terrain import load_map  # noqa: E402
from mpc_solver_variants import FLOWN_VARIANT, SOLVER_VARIANTS, variant_class  # noqa: E402

logger = logging.getLogger("bench_mpc")

POLICY_NAMES = ("lq", "fisher-distance", "fisher-drift")
#: ``|Δu0|`` above which two solutions count as different, m/s².
U0_TOLERANCE = 1e-3
SENSOR_PERIOD_S = 0.1


# ----------------------------------------------------------------------------------------------
# Recorded states
# ----------------------------------------------------------------------------------------------


def read_truth(path: Path) -> dict[str, np.ndarray]:
    """``truth.csv`` as float columns (``t_s``, the state, the acceleration in force)."""
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        raise ValueError(f"{path}: no rows")
    return {key: np.array([float(row[key]) for row in rows]) for key in rows[0]}


def record_states(mission, terrain, truth: dict[str, np.ndarray], seed: int) -> list[Posterior]:
    """Run the companion's filter along the truth with simulated 10 Hz readings; one posterior per
    control tick until the estimate enters ``C`` (that tick excluded)."""
    model = PlantModel.from_spec(mission.plant)
    feedback = build_feedback(mission)
    rng = np.random.default_rng(seed)
    rng_alt, rng_vel = np.random.default_rng(seed + 1), np.random.default_rng(seed + 2)
    pf = build_filter(mission, terrain, rng)
    sigma_alt, sigma_vel = mission.sensors.altimeter_sigma_m, mission.sensors.velocity_sigma_m_s
    vel_cov = sigma_vel**2 * np.eye(3)
    period = mission.plant.control_period_s
    substeps = int(round(period / SENSOR_PERIOD_S))
    states = np.column_stack([truth[k] for k in ("north_m", "east_m", "down_m", "vn_m_s", "ve_m_s", "vd_m_s")])
    controls = np.column_stack([truth[k] for k in ("un_m_s2", "ue_m_s2", "ud_m_s2")])
    times = truth["t_s"]
    recorded: list[Posterior] = []
    u_in_force = np.zeros(3)
    for k in range(len(times)):
        last = k == len(times) - 1
        for j in range(1 if last else substeps):
            tau = j * SENSOR_PERIOD_S
            if j == 0:
                x = states[k]
            else:  # plant-model interpolation; the residual to the next row spread linearly
                residual = states[k + 1] - model.predict_mean(states[k], controls[k], period)
                x = model.predict_mean(states[k], controls[k], tau) + (tau / period) * residual
            t = times[k] + tau
            height = -x[2] - float(terrain.elevation(x[0], x[1]))
            pf.update_altitude(t, height + sigma_alt * rng_alt.standard_normal(), u_in_force)
            posterior = pf.update_velocity(t, x[3:] + sigma_vel * rng_vel.standard_normal(3), vel_cov, u_in_force)
            if j == 0:
                if feedback.in_target_set(posterior.mean):
                    return recorded
                recorded.append(posterior)
                u_in_force = controls[k]
    return recorded


def save_states(path: Path, states: list[Posterior], source: dict) -> None:
    """The posteriors as they are (the filter's mean and covariance kept: with the down position
    marginalised, the covariance is not the cloud's own), with where they came from."""
    arrays = {"time_s": np.array([p.time_s for p in states]), "mean": np.array([p.mean for p in states]),
              "cov": np.array([p.cov for p in states]), "ess": np.array([p.ess for p in states]),
              "resampled": np.array([p.resampled for p in states]), "source": np.array(json.dumps(source))}
    for i, p in enumerate(states):
        arrays[f"particles_{i}"] = np.asarray(p.particles)
        arrays[f"weights_{i}"] = np.asarray(p.weights)
    np.savez(path, **arrays)


def load_states(path: Path) -> tuple[list[Posterior], dict]:
    with np.load(path) as data:
        states = [Posterior(time_s=float(t), mean=data["mean"][i], cov=data["cov"][i], ess=float(data["ess"][i]),
                            n_particles=data[f"weights_{i}"].size, resampled=bool(data["resampled"][i]),
                            particles=data[f"particles_{i}"], weights=data[f"weights_{i}"])
                  for i, t in enumerate(data["time_s"])]
        return states, json.loads(str(data["source"]))


def states_for(arguments, mission, terrain) -> tuple[list[Posterior], dict]:
    """The recorded posteriors: from the cache if it is there, else replayed from the flight and cached."""
    path = arguments.states
    if path is not None and path.exists():
        states, source = load_states(path)
        logger.info("%d states from %s (flight %s)", len(states), path, source.get("flight"))
        return states, source
    if arguments.flight is None:
        raise SystemExit("bench_mpc: give --flight DIR (a flight's folder with truth.csv) or an existing --states file")
    truth = read_truth(arguments.flight / "truth.csv")
    started = time.perf_counter()
    states = record_states(mission, terrain, truth, arguments.seed)
    source = {"flight": str(arguments.flight), "mission": mission.name, "seed": arguments.seed,
              "truth_rows": int(truth["t_s"].size), "replay_s": round(time.perf_counter() - started, 1)}
    logger.info("replayed the filter along %s: %d states in %.0f s", arguments.flight, len(states), source["replay_s"])
    if path is not None:
        save_states(path, states, source)
        logger.info("cached the states in %s", path)
    return states, source


# ----------------------------------------------------------------------------------------------
# Timing
# ----------------------------------------------------------------------------------------------


class _RecordingSolver:
    """Stands in for a policy's CasADi solver: forwards every call and keeps the last objective value."""

    def __init__(self, solver):
        self.solver = solver
        self.last_cost = float("nan")

    def __call__(self, **arguments):
        self.last_cost = float("nan")
        solution = self.solver(**arguments)
        self.last_cost = float(solution["f"])
        return solution

    def stats(self):
        return self.solver.stats()


def build_policy(name: str, mission, feedback, terrain, variant: str | None = None, codegen_dir: Path | None = None):
    """``make_policy`` as the companion calls it; ``variant`` builds ``FisherDriftMpc`` with a solver variant of
    :mod:`mpc_solver_variants`, ``NAME+codegen`` the same with the NLP compiled to C (cached in ``codegen_dir``).
    The factory stays the one source of the mission-to-constructor mapping."""
    if variant is None:
        return make_policy(name, mission, feedback, terrain)
    import dualnav.companion.mpc_fisher as mpc_fisher

    original = mpc_fisher.FisherDriftMpc
    solver_variant, _, suffix = variant.partition("+")
    mpc_fisher.FisherDriftMpc = variant_class(original, solver_variant, codegen_dir if suffix == "codegen" else None)
    try:
        return make_policy(name, mission, feedback, terrain)
    finally:
        mpc_fisher.FisherDriftMpc = original


def run_steps(policy, states: list[Posterior], deadline_s: float, reference: dict | None = None) -> dict:
    """``policy.step`` over the states in order; with ``reference`` (a run of another policy object built
    from the same mission, so the same random draws), every solve starts from the reference's warm
    start at that state instead of its own."""
    recorder = None
    if hasattr(policy, "_solver") and not isinstance(policy._solver, _RecordingSolver):
        recorder = policy._solver = _RecordingSolver(policy._solver)
    times, success, late, iterations, modes, controls, costs, warm, causes = [], [], [], [], [], [], [], [], []
    cpu_times = []
    for k, posterior in enumerate(states):
        if reference is not None:
            policy._warm = None if reference["warm"][k] is None else reference["warm"][k].copy()
        warm.append(None if getattr(policy, "_warm", None) is None else np.array(policy._warm))
        started, cpu_started = time.perf_counter(), time.process_time()
        result = policy.step(posterior)
        times.append(time.perf_counter() - started)
        cpu_times.append(time.process_time() - cpu_started)
        causes.append(getattr(result, "cause", "") or "")
        success.append(bool(result.success))
        late.append(result.solve_time_s > deadline_s)
        iterations.append(int(result.iterations))
        modes.append(result.mode)
        controls.append(np.asarray(result.u_ned, dtype=float))
        costs.append(recorder.last_cost if recorder is not None and result.mode in ("mpc", "fallback") else np.nan)
    return {"time_s": np.array(times), "success": np.array(success), "late": np.array(late),
            "iterations": np.array(iterations), "mode": modes, "u0": np.array(controls), "cost": np.array(costs),
            "warm": warm, "cause": causes, "cpu_time_s": np.array(cpu_times)}


def summarise(run: dict) -> dict:
    """Median, p95, max (ms) over the steps that solved, wall and CPU time (``process_time``, less sensitive to
    a shared machine); failure rate (not successful, or late), the share that ended at Ipopt's iteration
    limit (``cause == "iteration_limit"``) and mean iterations over them."""
    solved = np.array([mode in ("mpc", "fallback") for mode in run["mode"]])
    ms = 1e3 * run["time_s"][solved]
    failed = (~run["success"] | run["late"])[solved]
    if ms.size == 0:
        return {"steps": 0}
    cpu_ms = 1e3 * run["cpu_time_s"][solved]
    iteration_limit = np.array([cause == "iteration_limit" for cause in run["cause"]])[solved]
    return {"steps": int(ms.size), "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "max_ms": float(ms.max()), "mean_ms": float(ms.mean()), "failure_rate": float(failed.mean()),
            "cpu_median_ms": float(np.median(cpu_ms)), "cpu_p95_ms": float(np.percentile(cpu_ms, 95)),
            "iteration_limit_rate": float(iteration_limit.mean()),
            "late_rate": float(run["late"][solved].mean()),
            "mean_iterations": float(run["iterations"][solved].mean()),
            "inside_target_steps": int((~solved).sum())}


def agreement(run: dict, reference: dict) -> dict:
    """``u0`` of a run against the reference's, state by state: all states, and those where both solved."""
    delta = np.linalg.norm(run["u0"] - reference["u0"], axis=1)
    both = run["success"] & reference["success"] & ~run["late"] & ~reference["late"]
    out = {"max_du0": float(delta.max()), "median_du0": float(np.median(delta)),
           "frac_du0_over_tol": float(np.mean(delta > U0_TOLERANCE)), "both_solved": int(both.sum()),
           "frac_du0_over_tol_both_solved": float(np.mean(delta[both] > U0_TOLERANCE)) if both.any() else None}
    cost_gap = run["cost"] - reference["cost"]
    differ = both & (delta > U0_TOLERANCE) & np.isfinite(cost_gap)
    if differ.any():  # only meaningful when both solved the same instance (same warm start)
        out["differing_lower_cost"] = int((cost_gap[differ] < 0).sum())
        out["differing_higher_cost"] = int((cost_gap[differ] > 0).sum())
        out["median_relative_cost_gap"] = float(np.median(cost_gap[differ] / np.abs(reference["cost"][differ])))
    return out


def load_average() -> float:
    return float(Path("/proc/loadavg").read_text().split()[0])


def wait_for_quiet(limit: float, max_wait_s: float) -> float:
    """Wait (60 s at a time, at most ``max_wait_s``) until the 1-minute load average is at most ``limit``."""
    waited = 0.0
    load = load_average()
    while load > limit and waited < max_wait_s:
        logger.info("1-min load %.2f > %.2f: waiting 60 s (%.0f s so far)", load, limit, waited)
        time.sleep(60.0)
        waited += 60.0
        load = load_average()
    if load > limit:
        logger.warning("1-min load still %.2f after %.0f s: timing anyway", load, waited)
    return load


# ----------------------------------------------------------------------------------------------
# Output
# ----------------------------------------------------------------------------------------------


def format_grid(rows: list[dict], map_name: str, n_states: int) -> str:
    lines = [f"MPC policy.step over {n_states} recorded posteriors, map {map_name!r}, one core, one thread",
             f"{'policy':<16} {'N_s':>4} {'T':>3} {'build s':>8} {'steps':>6} {'median ms':>10} {'p95 ms':>8} "
             f"{'max ms':>8} {'cpu med':>8} {'cpu p95':>8} {'fail %':>7} {'itlim %':>7} {'late %':>7} {'iters':>6} "
             f"{'load':>5}"]
    for row in rows:
        n_s = "-" if row["n_scenarios"] is None else str(row["n_scenarios"])
        lines.append(f"{row['policy']:<16} {n_s:>4} {row['horizon']:>3} {row['build_s']:>8.1f} {row['steps']:>6} "
                     f"{row['median_ms']:>10.1f} {row['p95_ms']:>8.1f} {row['max_ms']:>8.1f} "
                     f"{row['cpu_median_ms']:>8.1f} {row['cpu_p95_ms']:>8.1f} "
                     f"{100 * row['failure_rate']:>7.1f} {100 * row['iteration_limit_rate']:>7.1f} "
                     f"{100 * row['late_rate']:>7.1f} "
                     f"{row['mean_iterations']:>6.1f} {row['load_before']:>5.2f}")
    return "\n".join(lines) + "\n"


def format_variants(rows: list[dict], n_s: int, horizon: int, reference: str) -> str:
    lines = [f"fisher-drift solver variants at N_s = {n_s}, T = {horizon}; u0 against {reference!r} "
             f"(|du0| in m/s^2, 'over' = share of states with |du0| > {U0_TOLERANCE:g})",
             f"{'variant':<24} {'build s':>8} {'median ms':>10} {'p95 ms':>8} {'max ms':>8} {'fail %':>7} "
             f"{'iters':>6} | {'own warm start':^33} | {'reference warm start':^44}",
             f"{'':<24} {'':>8} {'':>10} {'':>8} {'':>8} {'':>7} {'':>6} | {'max':>8} {'median':>8} {'over %':>7} "
             f"{'both %':>7} | {'max':>8} {'median':>8} {'over %':>7} {'both %':>7} {'lower':>5} {'higher':>6}"]
    for row in rows:
        own, same = row["agreement_own_warm_start"], row.get("agreement_reference_warm_start") or {}

        def pct(value):
            return "-" if value is None else f"{100 * value:.1f}"

        lines.append(
            f"{row['variant']:<24} {row['build_s']:>8.1f} {row['median_ms']:>10.1f} {row['p95_ms']:>8.1f} "
            f"{row['max_ms']:>8.1f} {100 * row['failure_rate']:>7.1f} {row['mean_iterations']:>6.1f} | "
            f"{own['max_du0']:>8.2g} {own['median_du0']:>8.2g} {pct(own['frac_du0_over_tol']):>7} "
            f"{pct(own['frac_du0_over_tol_both_solved']):>7} | "
            + (f"{same['max_du0']:>8.2g} {same['median_du0']:>8.2g} {pct(same['frac_du0_over_tol']):>7} "
               f"{pct(same['frac_du0_over_tol_both_solved']):>7} {same.get('differing_lower_cost', 0):>5} "
               f"{same.get('differing_higher_cost', 0):>6}" if same else f"{'-':>8}"))
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------


def parse_arguments(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--flight", type=Path, help="a recorded flight's folder (truth.csv), e.g. from dualnav-sim fly")
    parser.add_argument("--states", type=Path,
                        help="cache of the replayed posteriors (.npz; default FLIGHT/mpc_states.npz)")
    parser.add_argument("--mission", default="jacksboro", help="mission of the flight (default: jacksboro)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the replayed filter and readings (default: 0)")
    parser.add_argument("--stride", type=int, default=1, help="keep every k-th recorded state (default: 1, all)")
    parser.add_argument("--policies", nargs="+", default=list(POLICY_NAMES), choices=POLICY_NAMES)
    parser.add_argument("--n-scenarios", type=int, nargs="+", default=[10, 20, 50], help="N_s grid (default: 10 20 50)")
    parser.add_argument("--horizons", type=int, nargs="+", default=[5, 10, 15], help="T grid (default: 5 10 15)")
    parser.add_argument("--variants", nargs="*", default=None,
                        help="compare these mpc_solver_variants.SOLVER_VARIANTS of fisher-drift (the first is the "
                             "reference; no names: all); the policy grid is skipped unless --grid is given too")
    parser.add_argument("--grid", action="store_true", help="run the policy grid as well as --variants")
    parser.add_argument("--variant-setting", type=int, nargs=2, default=[20, 10], metavar=("N_S", "T"),
                        help="setting of the variant comparison (default: 20 10)")
    parser.add_argument("--no-same-start", action="store_true",
                        help="skip the second variant pass that starts every solve from the reference's warm start")
    parser.add_argument("--codegen-dir", type=Path, default=Path.home() / ".cache" / "dualnav" / "mpc-codegen",
                        help="cache of the compiled NLPs of the NAME+codegen variants")
    parser.add_argument("--cpu", type=int, default=None, help="core to pin to (default: the last allowed one)")
    parser.add_argument("--max-load", type=float, default=1.0,
                        help="before timing, wait while the 1-min load average is above this (default 1.0)")
    parser.add_argument("--max-wait", type=float, default=1200.0, help="longest wait for --max-load, s (default 1200)")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures to this JSON file")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    arguments = parser.parse_args(argv)
    if arguments.stride < 1:
        parser.error("--stride must be >= 1")
    if arguments.states is None and arguments.flight is not None:
        arguments.states = arguments.flight / "mpc_states.npz"
    return arguments


def main(argv: list[str] | None = None) -> int:
    arguments = parse_arguments(argv)
    logging.basicConfig(level=arguments.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[-1] if arguments.cpu is None else arguments.cpu
    os.sched_setaffinity(0, {cpu})
    base_mission = load_mission(arguments.mission)
    terrain = load_map(base_mission.resolve_map_path())
    feedback = build_feedback(base_mission)
    states, source = states_for(arguments, base_mission, terrain)
    states = states[::arguments.stride]
    deadline_s = base_mission.policy.solve_deadline_s
    report = {"benchmark": "mpc_policy_step", "mission": arguments.mission, "states": len(states),
              "stride": arguments.stride, "state_source": source, "cpu": cpu, "threads": 1,
              "n_drift_samples": base_mission.policy.fisher_drift.n_drift_samples, "solve_deadline_s": deadline_s,
              "casadi": __import__("casadi").__version__, "numpy": np.__version__,
              "python": platform.python_version(), "machine": platform.machine()}
    # Once, before any timing: our own runs raise the load average too, so it is not re-checked per block
    # (each row records the load when it started).
    started = time.perf_counter()
    report["load_at_start"] = wait_for_quiet(arguments.max_load, arguments.max_wait)
    report["waited_for_load_s"] = round(time.perf_counter() - started, 1)
    report["default_solver_variant"] = FLOWN_VARIANT
    if arguments.variants is None or arguments.grid:
        rows = []
        plan = []
        for name in arguments.policies:
            if name == "lq":
                plan += [(name, None, horizon) for horizon in arguments.horizons]
            else:
                plan += [(name, n_s, horizon) for n_s in arguments.n_scenarios for horizon in arguments.horizons]
        for name, n_s, horizon in plan:
            mission = base_mission.with_overrides(policy__n_scenarios=n_s, policy__horizon=horizon)
            started = time.perf_counter()
            policy = build_policy(name, mission, feedback, terrain)
            build_s = time.perf_counter() - started
            load = load_average()
            run = run_steps(policy, states, deadline_s)
            row = {"policy": name, "n_scenarios": n_s, "horizon": horizon, "build_s": build_s,
                   "load_before": load, "load_after": load_average(), **summarise(run)}
            logger.info("%s N_s=%s T=%d: median %.1f ms, p95 %.1f ms, max %.1f ms, %.1f %% failed, %.1f %% at the "
                        "iteration limit (load %.2f)", name, n_s, horizon, row["median_ms"], row["p95_ms"],
                        row["max_ms"], 100 * row["failure_rate"], 100 * row["iteration_limit_rate"], load)
            rows.append(row)
            del policy
        sys.stdout.write(format_grid(rows, arguments.mission, len(states)))
        report["grid"] = rows
    if arguments.variants is not None:
        names = arguments.variants or list(SOLVER_VARIANTS)
        unknown = [name for name in names if name.partition("+")[0] not in SOLVER_VARIANTS
                   or name.partition("+")[2] not in ("", "codegen")]
        if unknown:
            raise SystemExit(f"bench_mpc: unknown variants {unknown} (known: {', '.join(SOLVER_VARIANTS)})")
        n_s, horizon = arguments.variant_setting
        mission = base_mission.with_overrides(policy__n_scenarios=n_s, policy__horizon=horizon)
        rows, reference_run = [], None
        for name in names:
            started = time.perf_counter()
            policy = build_policy("fisher-drift", mission, feedback, terrain, variant=name,
                                  codegen_dir=arguments.codegen_dir)
            build_s = time.perf_counter() - started
            load = load_average()
            run = run_steps(policy, states, deadline_s)
            row = {"variant": name, "n_scenarios": n_s, "horizon": horizon, "build_s": build_s, "load_before": load,
                   "load_after": load_average(), **summarise(run)}
            if reference_run is None:
                reference_run = run
            row["agreement_own_warm_start"] = agreement(run, reference_run)
            if not arguments.no_same_start and run is not reference_run:
                # A second object of the same variant, so that the random draws start again from the mission seed.
                again = build_policy("fisher-drift", mission, feedback, terrain, variant=name,
                                     codegen_dir=arguments.codegen_dir)
                same = run_steps(again, states, deadline_s, reference=reference_run)
                row["agreement_reference_warm_start"] = agreement(same, reference_run)
                row["reference_warm_start_timing"] = summarise(same)
                del again
            logger.info("%s: median %.1f ms, p95 %.1f ms, %.1f %% failed; u0 over tolerance %.1f %% (load %.2f)",
                        name, row["median_ms"], row["p95_ms"], 100 * row["failure_rate"],
                        100 * row["agreement_own_warm_start"]["frac_du0_over_tol"], load)
            rows.append(row)
            del policy
        sys.stdout.write(format_variants(rows, n_s, horizon, names[0]))
        report["variants"] = rows
    if arguments.json is not None:
        arguments.json.write_text(json.dumps(report, indent=2, default=float) + "\n")
        logger.info("wrote %s", arguments.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
