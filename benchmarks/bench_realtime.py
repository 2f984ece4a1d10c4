"""Real time: does the companion keep up, and what share of a core does it take?

Two measurements, each a set of real flights (``dualnav-sim fly``: the sim and its companion as two
processes over UDP on 127.0.0.1), read back from their ``summary.json``:

- **Acquisition against speed.** The first ``--acquisition-s`` (60) seconds of ``jacksboro`` (the filter
  acquiring with 50 000 particles from a 300 m prior) flown at each ``--factors`` real-time factor
  (``--realtime F``), for each ``--seeds``. In real time the vehicle does not wait for the companion: a
  companion that cannot keep up sees readings late, batches them, and its estimate falls behind. The figure
  is the horizontal estimation error at the end (the truth's position against the companion's estimate,
  ``final_horizontal_error_m``), with the filter's 2σ, and the error's ratio to the ``1×`` flight's of the
  same seed (issue 14's target: at ``10×`` within 2× of ``1×``).
- **CPU share at 1×.** The first ``--cpu-s`` (150) seconds of the default mission (``detour``,
  ``fisher-drift``) at ``--realtime 1``: the companion's CPU time per control period as a share of one
  core (``companion_cpu_pct``: median, p95, max; target median and p95 at most 15 % here) and both
  processes' peak resident memory (target: companion at most 400 MB).

The figures depend on the machine and on what else runs on it: the load average at the start of each
flight is recorded beside it.

Usage::

    python benchmarks/bench_realtime.py                               # 1x, 3x, 5x, 10x; seeds 3, 4; 150 s at 1x
    python benchmarks/bench_realtime.py --factors 1 10 --seeds 3 --cpu-s 60 --json realtime.json
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

logger = logging.getLogger("bench_realtime")


def parse_arguments(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--factors", type=float, nargs="+", default=[1.0, 3.0, 5.0, 10.0],
                        help="real-time factors of the acquisition flights (default: 1 3 5 10)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[3, 4], help="jacksboro seeds (default: 3 4)")
    parser.add_argument("--acquisition-s", type=float, default=60.0,
                        help="sim time of each acquisition flight, s (default 60)")
    parser.add_argument("--cpu-s", type=float, default=150.0,
                        help="sim time of the CPU-share flight at 1x, s (default 150; 0: skip it)")
    parser.add_argument("--json", type=Path, help="write the figures to this JSON file")
    return parser.parse_args(argv)


def fly(mission: str, out: Path, realtime: float, time_limit_s: float, seed: int | None = None,
        policy: str | None = None) -> dict:
    """One real-time flight (``dualnav-sim fly``); its summary, with the load average at its start."""
    command = [sys.executable, "-m", "dualnav.sim.cli", "fly", mission, "--realtime", f"{realtime:g}",
               "--time-limit", f"{time_limit_s:g}", "--out", str(out), "--no-plots"]
    if seed is not None:
        command += ["--seed", str(seed)]
    if policy is not None:
        command += ["--policy", policy]
    load = os.getloadavg()[0]
    proc = subprocess.run(command, capture_output=True, text=True)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise SystemExit(f"{mission} at {realtime:g}x failed (exit {proc.returncode}): {last}")
    summary = json.loads((out / "summary.json").read_text())
    summary["load_average_at_start"] = round(load, 2)
    return summary


def acquisition_row(summary: dict, factor: float) -> dict:
    """The acquisition figures of one flight."""
    counts = summary.get("companion_counts") or {}
    return {"seed": summary["seed"], "factor": factor, "error_m": summary["final_horizontal_error_m"],
            "filter_2sigma_m": summary["final_filter_2sigma_m"], "cpu_pct": summary.get("companion_cpu_pct"),
            "stale_measurements": counts.get("stale_measurements"), "fallbacks": summary["fallbacks"],
            "load_average_at_start": summary["load_average_at_start"]}


def with_ratios(rows: list[dict]) -> list[dict]:
    """Each row's error over the 1x flight's of the same seed (None without a 1x flight)."""
    base = {row["seed"]: row["error_m"] for row in rows if row["factor"] == 1.0}
    for row in rows:
        reference = base.get(row["seed"])
        row["error_over_1x"] = (round(row["error_m"] / reference, 2)
                                if reference is not None and reference > 0 and row["error_m"] is not None else None)
    return rows


def print_tables(result: dict) -> None:
    rows = result["acquisition"]
    if rows:
        print(f"jacksboro, first {result['acquisition_s']:g} s (acquisition with 50 000 particles), "
              "by real-time factor")
        print(f"{'seed':>5}{'factor':>8}{'error m':>10}{'2σ m':>9}{'/ 1x':>7}{'cpu% med':>10}{'p95':>7}"
              f"{'stale':>7}{'load':>6}")
        def number(value) -> float:  # None (no estimate at the end: the companion never caught up) as nan
            return float("nan") if value is None else float(value)

        for row in rows:
            ratio = "" if row["error_over_1x"] is None else f"{row['error_over_1x']:.2f}"
            cpu = row["cpu_pct"] or {}
            print(f"{row['seed']:>5}{row['factor']:>7g}x{number(row['error_m']):>10.1f}"
                  f"{number(row['filter_2sigma_m']):>9.1f}"
                  f"{ratio:>7}{cpu.get('median', float('nan')):>10.1f}{cpu.get('p95', float('nan')):>7.1f}"
                  f"{row['stale_measurements'] or 0:>7}{row['load_average_at_start']:>6.2f}")
        for factor in sorted({row["factor"] for row in rows}):
            ratios = [row["error_over_1x"] for row in rows if row["factor"] == factor
                      and row["error_over_1x"] is not None]
            if ratios and factor != 1.0:
                print(f"  {factor:g}x: error / 1x error median {statistics.median(ratios):.2f} "
                      f"(max {max(ratios):.2f}) over {len(ratios)} seeds")
        print()
    cpu = result.get("cpu_share")
    if cpu:
        share = cpu["companion_cpu_pct"]
        print(f"detour, fisher-drift, --realtime 1, first {cpu['sim_time_s']:g} s: companion CPU share per control "
              f"period median {share['median']:.1f} %, p95 {share['p95']:.1f} %, max {share['max']:.1f} % of one core "
              f"over {share['periods']} periods (load {cpu['load_average_at_start']:.2f} at the start)")
        print(f"peak resident memory: companion {cpu['peak_rss_mb']['companion']:.0f} MB, "
              f"sim {cpu['peak_rss_mb']['sim']:.0f} MB")


def main(argv=None) -> int:
    args = parse_arguments(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    result: dict = {"acquisition_s": args.acquisition_s, "acquisition": [], "cpu_share": None,
                    "python": platform.python_version(), "machine": platform.machine()}
    flights = [(seed, factor) for seed in args.seeds for factor in args.factors]
    with tempfile.TemporaryDirectory(prefix="bench-realtime-") as tmp:
        for k, (seed, factor) in enumerate(flights, 1):
            logger.info("[%d/%d] jacksboro seed %d at %gx for %g s ...", k, len(flights), seed, factor,
                        args.acquisition_s)
            started = time.monotonic()
            summary = fly("jacksboro", Path(tmp) / f"jacksboro-s{seed}-x{factor:g}", factor, args.acquisition_s,
                          seed=seed)
            row = acquisition_row(summary, factor)
            result["acquisition"].append(row)
            logger.info("      error %s m (2σ %s m) in %.0f s", row["error_m"], row["filter_2sigma_m"],
                        time.monotonic() - started)
        with_ratios(result["acquisition"])
        if args.cpu_s > 0:
            logger.info("detour, fisher-drift at 1x for %g s ...", args.cpu_s)
            summary = fly("detour", Path(tmp) / "detour-x1", 1.0, args.cpu_s, policy="fisher-drift")
            result["cpu_share"] = {"sim_time_s": summary["sim_time_s"],
                                   "companion_cpu_pct": summary["companion_cpu_pct"],
                                   "peak_rss_mb": summary["peak_rss_mb"],
                                   "solve_time_ms": summary["solve_time_ms"],
                                   "load_average_at_start": summary["load_average_at_start"]}
    print_tables(result)
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
