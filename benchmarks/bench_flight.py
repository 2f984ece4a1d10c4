"""Whole loop: one lockstep flight, how much faster than real time, where the wall time goes, memory.

Flies the default mission (``detour``) with ``fisher-drift`` (or ``--policy``) in lockstep as a user
would (``dualnav-sim fly``: the sim and its companion as two processes over UDP on 127.0.0.1), then
reads the flight's ``summary.json``:

- real-time factor = sim time / wall time of the loop (connection and MPC build excluded, as the
  flight's ``wall_time_s`` is);
- the sim's time by part of its loop (``profile_s.sim``): telemetry (sensors and MAVLink out),
  waiting for the companion in lockstep, MAVLink in, autopilot and logs, JSBSim;
- the companion's (``profile_s.companion``): waiting for traffic, MAVLink in, the filter and message
  handling, the policy's solves, the checkpoint;
- peak resident memory of each process (``getrusage`` ``ru_maxrss``).

Usage::

    python benchmarks/bench_flight.py                     # detour, fisher-drift, the mission's seed
    python benchmarks/bench_flight.py --policy lq --seed 3 --json flight.json
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

logger = logging.getLogger("bench_flight")


def parse_arguments(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mission", default="detour", help="mission name or file (default: detour)")
    parser.add_argument("--policy", default="fisher-drift", help="policy (default: fisher-drift)")
    parser.add_argument("--seed", type=int, help="mission seed (default: the mission's)")
    parser.add_argument("--time-limit", type=float, help="override the mission's time limit, s")
    parser.add_argument("--out", type=Path, help="keep the flight folder here (default: a temporary folder)")
    parser.add_argument("--json", type=Path, help="write the figures to this JSON file")
    return parser.parse_args(argv)


def fly(args, out: Path) -> dict:
    command = [sys.executable, "-m", "dualnav.sim.cli", "fly", args.mission, "--policy", args.policy, "--out", str(out),
               "--no-plots"]
    if args.seed is not None:
        command += ["--seed", str(args.seed)]
    if args.time_limit is not None:
        command += ["--time-limit", str(args.time_limit)]
    started = time.monotonic()
    proc = subprocess.run(command, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"the flight failed (exit {proc.returncode}): {proc.stderr.strip().splitlines()[-1]}")
    summary = json.loads((out / "summary.json").read_text())
    summary["command_wall_s"] = round(time.monotonic() - started, 2)
    return summary


def figures(summary: dict) -> dict:
    """The benchmark's figures from a flight's summary."""
    sim = summary["profile_s"]["sim"]
    comp = summary["profile_s"]["companion"] or {}
    wall = summary["wall_time_s"]
    return {
        "mission": summary["mission"], "policy": summary["policy"], "seed": summary["seed"],
        "end_reason": summary["end_reason"], "sim_time_s": summary["sim_time_s"], "loop_wall_s": wall,
        "command_wall_s": summary["command_wall_s"], "realtime_factor": summary["realtime_factor"],
        "control_steps": summary["control_steps"], "solve_time_ms": summary["solve_time_ms"],
        "sim_profile_s": sim, "sim_profile_fraction": {k: round(v / wall, 3) for k, v in sim.items()},
        "companion_profile_s": {k: v for k, v in comp.items() if k != "peak_rss_mb"},
        "peak_rss_mb": summary["peak_rss_mb"],
        "python": platform.python_version(), "machine": platform.machine(),
    }


def print_table(f: dict) -> None:
    print(f"{f['mission']} / {f['policy']} / seed {f['seed']}: {f['sim_time_s']:.0f} s of sim time in "
          f"{f['loop_wall_s']:.1f} s of wall time: {f['realtime_factor']:.1f}x real time "
          f"({f['end_reason']}; the whole command, with start-up and plots off, {f['command_wall_s']:.1f} s)")
    print(f"MPC solve: median {f['solve_time_ms']['median']:.1f} ms, p95 {f['solve_time_ms']['p95']:.1f} ms, "
          f"max {f['solve_time_ms']['max']:.1f} ms over {f['control_steps']} steps")
    print()
    print(f"{'sim process':<28}{'s':>9}{'share':>8}")
    for key, value in f["sim_profile_s"].items():
        print(f"  {key:<26}{value:>9.2f}{100 * f['sim_profile_fraction'][key]:>7.1f}%")
    print()
    comp = f["companion_profile_s"]
    total = sum(comp.get(k, 0.0) for k in ("wait", "mavlink_in", "handling"))
    print(f"{'companion process':<28}{'s':>9}{'share':>8}")
    for key in ("wait", "mavlink_in", "filter_and_messages", "policy", "checkpoint"):
        if key in comp:
            print(f"  {key:<26}{comp[key]:>9.2f}{100 * comp[key] / max(total, 1e-9):>7.1f}%")
    print()
    print(f"peak resident memory: sim {f['peak_rss_mb']['sim']:.0f} MB, "
          f"companion {f['peak_rss_mb']['companion']:.0f} MB")


def main(argv=None) -> int:
    args = parse_arguments(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logger.info("flying %s with %s in lockstep ...", args.mission, args.policy)
    if args.out is not None:
        summary = fly(args, args.out)
    else:
        with tempfile.TemporaryDirectory(prefix="bench-flight-") as tmp:
            summary = fly(args, Path(tmp))
    f = figures(summary)
    print_table(f)
    if args.json is not None:
        args.json.write_text(json.dumps(f, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
