"""The flown particle filter on 1 thread against ``filter.threads = K``: median ms per 0.1 s cycle, interleaved.

The filters, readings and timing are those of ``bench_particle_filter.py`` (the ``ours-as-flown`` row: the
mission's filter defaults, an altimeter and a velocity reading per cycle on ``jacksboro``), once with the
default single thread and once per thread count asked for, all with the same seed: the clouds are the same bit
for bit (``companion/kernel_threads.py``), so the rows differ only in time, which this checks at the end of every
N (a final estimate that differs is an error). The process may use every allowed CPU (not pinned to one: the
point is the second core); the BLAS pools are set to one thread before numpy is imported, as there.

What is threaded: the fused prediction + terrain lookup + log weights, the normalisation with the moments, the
velocity update and the resampling's gather and jitter. What is not: the normals (one ziggurat stream), the
systematic ancestors and the Python between the kernels; so the speed-up is below K (Amdahl).

Usage::

    python benchmarks/bench_filter_threads.py                   # N = 1e4, 1e5, 1e6; 1 and 2 threads
    python benchmarks/bench_filter_threads.py --threads 2 4 --n 100000 --json threads.json
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

from bench_particle_filter import OurFilter, load_average, make_flight, run_interleaved  # sets the BLAS pools to 1

import numpy as np  # noqa: E402  (after the pools were set)

from dualnav.companion.filter_kernels import warm_up  # noqa: E402
from dualnav.companion.plant_model import PlantModel  # noqa: E402
from dualnav.terrain import load_map  # noqa: E402

logger = logging.getLogger("bench_filter_threads")


def parse_arguments(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--map", default="jacksboro", help="terrain map (default: jacksboro)")
    parser.add_argument("--n", type=int, nargs="+", default=[10_000, 100_000, 1_000_000], help="particle counts")
    parser.add_argument("--threads", type=int, nargs="+", default=[2], help="thread counts beside 1 (default: 2)")
    parser.add_argument("--steps", type=int, default=60, help="timed steps per N (default 60; 12 from N = 1e6)")
    parser.add_argument("--warmup", type=int, default=5, help="untimed steps first (default 5)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures to this JSON file")
    arguments = parser.parse_args(argv)
    if arguments.steps < 1 or arguments.warmup < 1 or min(arguments.n) < 1 or min(arguments.threads) < 2:
        parser.error("--steps, --warmup, --n must be >= 1 and every --threads >= 2")
    return arguments


def main(argv: list[str] | None = None) -> int:
    arguments = parse_arguments(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    started = time.perf_counter()
    load_start = load_average()
    terrain = load_map(arguments.map)
    model = PlantModel()
    logger.info("filter kernels compiled or loaded in %.2f s", warm_up(terrain))
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    rows = []
    for n in arguments.n:
        steps = arguments.steps if n < 1_000_000 else max(10, arguments.steps // 5)
        flight = make_flight(terrain, model, arguments.warmup + steps, arguments.seed)
        filters = [OurFilter(terrain, model, flight, n, arguments.seed, as_flown=True, threads=k)
                   for k in (1, *arguments.threads)]
        logger.info("N = %d: %d warm-up + %d timed steps, threads %s", n, arguments.warmup, steps,
                    [f.pf.threads for f in filters])
        these = run_interleaved(filters, flight, arguments.warmup)
        means = [f.mean() for f in filters]
        if any(not np.array_equal(m, means[0]) for m in means[1:]):
            raise SystemExit(f"N = {n}: the threaded filters' estimates differ from the single thread's")
        base = these[0]["median_ms"]
        for f, row in zip(filters, these):
            row["threads"] = f.pf.threads
            row["speed_up"] = base / row["median_ms"]
            rows.append(row)
        for f in filters:
            f.pf.close()
    load_end = load_average()
    lines = [f"the flown particle filter on {arguments.map!r}, one 0.1 s cycle, CPUs allowed {cpus}, "
             f"1-min load {load_start:.2f} at start, {load_end:.2f} at end",
             f"{'N':>8} {'threads':>7} {'median ms':>10} {'p90 ms':>9} {'cpu ms':>9} {'speed-up':>9}"]
    for row in rows:
        lines.append(f"{row['n_particles']:>8} {row['threads']:>7} {row['median_ms']:>10.3f} {row['p90_ms']:>9.3f} "
                     f"{row['median_cpu_ms']:>9.3f} {row['speed_up']:>9.2f}")
    lines.append("(cpu ms: the calling thread's CPU time only; the same estimates on every row, checked)")
    sys.stdout.write("\n".join(lines) + "\n")
    if arguments.json is not None:
        arguments.json.write_text(json.dumps({
            "benchmark": "particle_filter_threads", "map": arguments.map, "cpus_allowed": cpus, "seed": arguments.seed,
            "load_average_1min": {"start": load_start, "end": load_end}, "python": platform.python_version(),
            "machine": platform.machine(), "results": rows, "wall_s": round(time.perf_counter() - started, 1),
        }, indent=2) + "\n")
        logger.info("wrote %s", arguments.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
