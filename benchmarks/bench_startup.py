"""Start-up time and memory against map size: ``dualnav-sim fly`` on synthetic maps of 200², 1201², 3601² nodes.

For each map size (synthetic relief, :func:`terrain.synthetic_map`, written once to a temporary folder as
``.npz``, the format :func:`terrain.load_map` reads) and each policy, the ``detour`` mission is flown on
that map with a short time limit (``--time-limit``, sim seconds) in lockstep, as a user would: the sim
and the companion as two processes over UDP on 127.0.0.1. Reported:

- *first setpoint*: wall time from launching ``dualnav-sim fly`` to the companion's first
  SET_POSITION_TARGET_LOCAL_NED (``companion.tlog`` is stamped with wall-clock time);
- *companion ready*: from launch to the companion's log line ``companion up`` (map loaded, filter and
  solver built);
- peak resident memory of the sim and of the companion (``summary.json``'s ``peak_rss_mb``:
  ``getrusage`` of the sim and of its largest finished child).

The map spacing is chosen so that 1201² is an SRTM-3 tile (90 m, 108 km square) and 3601² an SRTM-1
tile (30 m); 200² uses 90 m. The vehicle flies the detour mission's coordinates (within 8 km of the
map origin), so the map's size is all that changes.

Usage::

    python benchmarks/bench_startup.py                           # every size and policy
    python benchmarks/bench_startup.py --sizes 200 1201 --policies fisher-drift --json startup.json
    python benchmarks/bench_startup.py --one-thread      # one BLAS thread per process
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import numpy as np

logger = logging.getLogger("bench_startup")

POLICIES = ("alpha", "lq", "fisher-drift", "fisher-distance")
#: Thread-pool sizes ``--one-thread`` sets to 1 (numpy's BLAS: the not-a-knot solve of a 3601² map took 0.9-1.4 s
#: on one thread and 3.5-30 s on two on this shared 2-core machine).
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
#: map nodes per side -> spacing (m): SRTM-3 (90 m) up to a 1201² tile, SRTM-1 (30 m) for 3601².
SPACING_M = {200: 90.0, 1201: 90.0, 3601: 30.0}


def write_map(size: int, folder: Path) -> Path:
    """A ``size × size`` synthetic map (relief std 40 m, correlation length 400 m) as ``.npz``."""
    from dualnav.terrain import synthetic_map

    spacing = SPACING_M.get(size, 90.0)
    path = folder / f"synthetic-{size}.npz"
    if not path.exists():
        started = time.perf_counter()
        terrain = synthetic_map(np.random.default_rng(size), size_m=(size - 1) * spacing, spacing_m=spacing,
                                correlation_length_m=400.0, name=f"synthetic-{size}")
        terrain.save_npz(path)
        logger.info("map %d x %d (%.0f m) written in %.1f s", size, size, spacing, time.perf_counter() - started)
    return path


def write_mission(map_path: Path, folder: Path) -> Path:
    """The detour mission on ``map_path``."""
    from dualnav.missions import dump_mission, load_mission

    text = dump_mission(load_mission("detour"))
    old = 'name = "detour"\n\n[start]'
    if old not in text:
        raise SystemExit("bench_startup: the detour mission's [map] section is not where expected")
    path = folder / f"mission-{map_path.stem}.toml"
    path.write_text(text.replace(old, f'file = "{map_path}"\n\n[start]'))
    return path


def first_setpoint_wall_s(tlog: Path) -> float | None:
    """Wall-clock stamp of the first setpoint in a companion's tlog (None if it sent none)."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog))
    while True:
        message = log.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")
        if message is None:
            return None
        return float(message._timestamp)


def companion_up_wall_s(log_path: Path) -> float | None:
    """Wall-clock time of the companion's ``companion up`` log line (its log's ``asctime``, local time)."""
    for line in log_path.read_text(errors="replace").splitlines():
        if "companion up" in line:
            return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
    return None


def fly(mission: Path, policy: str, out: Path, time_limit_s: float, one_thread: bool = False) -> dict:
    command = [sys.executable, "-m", "dualnav.sim.cli", "fly", str(mission), "--policy", policy, "--out", str(out),
               "--no-plots", "--time-limit", str(time_limit_s)]
    environment = dict(os.environ, **(dict.fromkeys(THREAD_VARIABLES, "1") if one_thread else {}))
    launched = time.time()
    proc = subprocess.run(command, capture_output=True, text=True, env=environment)
    row = {"policy": policy, "exit": proc.returncode}
    if proc.returncode != 0:
        row["error"] = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "?"
        return row
    summary = json.loads((out / "summary.json").read_text())
    setpoint = first_setpoint_wall_s(out / "companion.tlog")
    ready = companion_up_wall_s(out / "companion.log")
    row.update({"first_setpoint_s": None if setpoint is None else round(setpoint - launched, 2),
                "companion_ready_s": None if ready is None else round(ready - launched, 2),
                "rss_sim_mb": summary["peak_rss_mb"]["sim"], "rss_companion_mb": summary["peak_rss_mb"]["companion"],
                "command_wall_s": round(time.time() - launched, 2)})
    return row


def format_table(rows: list[dict]) -> str:
    lines = ["| map | policy | first setpoint (s) | companion ready (s) | peak RSS companion (MB) "
             "| peak RSS sim (MB) |",
             "|---|---|---|---|---|---|"]
    for row in rows:
        if row.get("exit"):
            lines.append(f"| {row['map']} | {row['policy']} | failed: {row.get('error', '')} | | | |")
            continue
        lines.append(f"| {row['map']} | `{row['policy']}` | {row['first_setpoint_s']} | {row['companion_ready_s']} | "
                     f"{row['rss_companion_mb']:.0f} | {row['rss_sim_mb']:.0f} |")
    return "\n".join(lines) + "\n"


def parse_arguments(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[200, 1201, 3601], help="map nodes per side")
    parser.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    parser.add_argument("--time-limit", type=float, default=5.0, help="sim seconds flown per run (default 5)")
    parser.add_argument("--maps", type=Path, help="keep the maps here (default: a temporary folder)")
    parser.add_argument("--one-thread", action="store_true",
                        help="one BLAS/OpenMP thread in both processes (as bench_mpc runs the companion)")
    parser.add_argument("--json", type=Path, help="write the rows to this JSON file")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_arguments(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_startup_") as scratch:
        maps = args.maps or Path(scratch)
        maps.mkdir(parents=True, exist_ok=True)
        for size in args.sizes:
            mission = write_mission(write_map(size, maps), Path(scratch))
            for policy in args.policies:
                row = {"map": f"{size}² ({SPACING_M.get(size, 90.0):.0f} m)",
                       **fly(mission, policy, Path(scratch) / f"{size}-{policy}", args.time_limit, args.one_thread)}
                logger.info("%s", row)
                rows.append(row)
    sys.stdout.write(format_table(rows))
    if args.json is not None:
        args.json.write_text(json.dumps({"benchmark": "startup", "rows": rows, "time_limit_s": args.time_limit,
                                         "one_thread": args.one_thread,
                                         "python": platform.python_version(), "machine": platform.machine()},
                                        indent=2) + "\n")
    return 0 if all(not row.get("exit") for row in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
