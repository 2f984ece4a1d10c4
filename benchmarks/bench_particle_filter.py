"""Time one particle-filter cycle on a real map: predict + altimeter update (+ resampling when triggered).

A vehicle flies straight and level over the map's centre at 10 m/s with a 10 Hz radar altimeter
(sigma 2 m); the filter starts from the DESIGN section 10 prior (300 m horizontal, 20 m vertical,
1 m/s) centred on the truth. Each timed step is one ``ParticleFilter.update_altitude`` call over
0.1 s: the prediction of every particle, the terrain lookup, the log-weight update, the ESS test
and, when it fires, systematic resampling with regularisation. The table gives the median and the
90th percentile over the steps, the fraction of steps that resampled, the median of those steps,
and the median time of the terrain lookup alone (``TerrainMap.elevation`` on N points) for scale.

Usage::

    python benchmarks/bench_particle_filter.py                       # N = 5000 and 100000, jacksboro
    python benchmarks/bench_particle_filter.py --million --json out.json
    python benchmarks/bench_particle_filter.py --map detour --steps 200
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
from pathlib import Path

import numpy as np

from companion.particle_filter import ParticleFilter
from companion.plant_model import PlantModel
from terrain import load_map

logger = logging.getLogger("bench_particle_filter")

SENSOR_PERIOD_S = 0.1
SIGMA_ALT_M = 2.0
HEIGHT_ABOVE_TERRAIN_M = 500.0
GROUND_SPEED_M_S = 10.0
PRIOR_STD = np.array([300.0, 300.0, 20.0, 1.0, 1.0, 1.0])


def parse_arguments(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--map", default="jacksboro", help="terrain map name or file for terrain.load_map (default: jacksboro)"
    )
    parser.add_argument(
        "--n", type=int, nargs="+", default=[5000, 100_000], help="particle counts (default: 5000 100000)"
    )
    parser.add_argument("--million", action="store_true", help="also run N = 1 000 000 (with fewer steps)")
    parser.add_argument("--steps", type=int, default=100, help="timed steps per particle count (default: 100)")
    parser.add_argument("--warmup", type=int, default=5, help="untimed steps before timing (default: 5)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the filter and the sensor noise")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures to this JSON file")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    arguments = parser.parse_args(argv)
    if arguments.steps < 1 or arguments.warmup < 0 or min(arguments.n) < 1:
        parser.error("--steps must be >= 1, --warmup >= 0 and every --n >= 1")
    return arguments


def benchmark_one(terrain, n_particles: int, steps: int, warmup: int, seed: int) -> dict:
    """Run ``warmup + steps`` altimeter cycles with N particles; timings in milliseconds."""
    rng_sensor = np.random.default_rng(seed + 1)
    north_min, north_max, east_min, east_max = terrain.extent
    north0 = 0.5 * (north_min + north_max)
    east0 = 0.5 * (east_min + east_max)
    velocity = GROUND_SPEED_M_S * np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0])
    ground0 = float(terrain.elevation(north0, east0))
    down = -(ground0 + HEIGHT_ABOVE_TERRAIN_M)
    truth = np.array([north0, east0, down, *velocity])
    model = PlantModel()
    rng = np.random.default_rng(seed)
    pf = ParticleFilter(model, terrain, n_particles, truth, PRIOR_STD, rng, sigma_alt_m=SIGMA_ALT_M,
                        marginalise_down=True)  # as flown (filter.marginalise_down)
    hover = np.zeros(3)
    step_ms, resampled = [], []
    time_s = 0.0
    for step in range(warmup + steps):
        time_s += SENSOR_PERIOD_S
        truth = model.predict_mean(truth, hover, SENSOR_PERIOD_S)
        reading = -truth[2] - float(terrain.elevation(truth[0], truth[1])) + SIGMA_ALT_M * rng_sensor.standard_normal()
        start = time.perf_counter()
        posterior = pf.update_altitude(time_s, reading, hover)
        elapsed = time.perf_counter() - start
        if step >= warmup:
            step_ms.append(1e3 * elapsed)
            resampled.append(posterior.resampled)
    lookup_ms = []
    particles = pf.particles
    for _ in range(min(steps, 20)):
        start = time.perf_counter()
        terrain.elevation(particles[:, 0], particles[:, 1])
        lookup_ms.append(1e3 * (time.perf_counter() - start))
    step_ms = np.array(step_ms)
    resampled = np.array(resampled)
    error_m = float(np.hypot(*(posterior.mean[:2] - truth[:2])))
    return {
        "n_particles": n_particles,
        "steps": steps,
        "median_ms": float(np.median(step_ms)),
        "p90_ms": float(np.percentile(step_ms, 90)),
        "resample_fraction": float(resampled.mean()),
        "median_resampling_step_ms": float(np.median(step_ms[resampled])) if resampled.any() else None,
        "median_terrain_lookup_ms": float(np.median(lookup_ms)),
        "final_horizontal_error_m": error_m,
        "n_degenerate_updates": pf.n_degenerate_updates,
    }


def format_table(rows: list[dict], map_name: str) -> str:
    header = (
        f"particle filter, predict + altitude update (+ resample) per 0.1 s step, map {map_name!r}\n"
        f"{'N':>9} {'steps':>6} {'median ms':>10} {'p90 ms':>8} {'resampled':>10} {'median ms':>10} "
        f"{'terrain ms':>11}\n"
        f"{'':>9} {'':>6} {'':>10} {'':>8} {'fraction':>10} {'(resampled)':>10} {'(lookup)':>11}\n"
    )
    lines = []
    for row in rows:
        resampling = row["median_resampling_step_ms"]
        lines.append(
            f"{row['n_particles']:>9} {row['steps']:>6} {row['median_ms']:>10.2f} {row['p90_ms']:>8.2f} "
            f"{row['resample_fraction']:>10.2f} {'-' if resampling is None else f'{resampling:.2f}':>10} "
            f"{row['median_terrain_lookup_ms']:>11.2f}"
        )
    return header + "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    arguments = parse_arguments(argv)
    logging.basicConfig(level=arguments.log_level, format="%(levelname)s %(name)s: %(message)s")
    terrain = load_map(arguments.map)
    plan = [(n, arguments.steps) for n in arguments.n]
    if arguments.million:
        plan.append((1_000_000, max(10, arguments.steps // 5)))
    rows = []
    for n_particles, steps in plan:
        logger.info("N = %d: %d warm-up + %d timed steps", n_particles, arguments.warmup, steps)
        row = benchmark_one(terrain, n_particles, steps, arguments.warmup, arguments.seed)
        logger.info(
            "N = %d: final horizontal error %.1f m, %d degenerate updates",
            n_particles,
            row["final_horizontal_error_m"],
            row["n_degenerate_updates"],
        )
        rows.append(row)
    sys.stdout.write(format_table(rows, arguments.map))
    if arguments.json is not None:
        report = {
            "benchmark": "particle_filter_predict_update_altitude",
            "map": arguments.map,
            "sensor_period_s": SENSOR_PERIOD_S,
            "warmup_steps": arguments.warmup,
            "seed": arguments.seed,
            "numpy": np.__version__,
            "python": platform.python_version(),
            "machine": platform.machine(),
            "results": rows,
        }
        arguments.json.write_text(json.dumps(report, indent=2) + "\n")
        logger.info("wrote %s", arguments.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
