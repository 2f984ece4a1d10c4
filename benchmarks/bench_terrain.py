"""Time the terrain interpolant on many points and check it against scipy's exact bicubic spline.

For each map, ``--points`` (default 10⁶) points drawn uniformly in its closed extent (seeded) are
evaluated with

- ``TerrainMap.elevation(north, east)``: the value ``h``;
- ``TerrainMap.elevation_and_gradient(north, east)``: ``h``, ``dh/dnorth``, ``dh/deast`` in one
  call (the API has no gradient-only call: this *is* the gradient's time);

each timed ``--repeats`` times with ``time.perf_counter`` (median and minimum reported; thread CPU
time too), in one process pinned to one CPU with the BLAS/OpenMP thread counts set to 1 before
numpy is imported.

Agreement. ``terrain/terrain_map.py`` implements the tensor-product cubic B-spline interpolating
every grid value with not-a-knot ends, i.e. the surface of
``scipy.interpolate.RectBivariateSpline(north_m, east_m, elevation_m, kx=3, ky=3, s=0)``. So the
reference is that spline (FITPACK's ``regrid`` with ``s = 0`` builds its own knots and coefficients,
``.ev`` evaluates them; float64), for the value and for both first derivatives: the difference
measures our coefficient solve and our evaluation together. As a second check, of the evaluation
alone, the same points go through ``scipy.interpolate.NdBSpline`` built from *our* knots and
coefficients (de Boor's recursion, float64). And the interpolation condition itself: the largest
``|h(x_i, y_j) - elevation_m[i, j]|`` over every grid node. Differences are the largest absolute
ones over the points, in metres (value) and m/m (gradient); the tables also show the maps' relief
and largest slope for scale, and the reference evaluations' own times for information.

Usage::

    python benchmarks/bench_terrain.py                        # jacksboro and detour, 10⁶ points
    python benchmarks/bench_terrain.py --points 100000 --repeats 11 --json terrain.json
"""

from __future__ import annotations

import os
import sys

_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
                     "NUMEXPR_NUM_THREADS")
_NUMPY_WAS_LOADED = "numpy" in sys.modules
for _variable in _THREAD_VARIABLES:
    os.environ[_variable] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
from cpu_pinning import pin_to_cpu  # noqa: E402
from scipy.interpolate import NdBSpline, RectBivariateSpline  # noqa: E402

from dualnav.terrain import load_map  # noqa: E402

logger = logging.getLogger("bench_terrain")


def parse_arguments(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--maps", nargs="+", default=["jacksboro", "detour"],
                        help="terrain map names or files for terrain.load_map (default: jacksboro detour)")
    parser.add_argument("--points", type=int, default=1_000_000, help="points per map (default: 1000000)")
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats per call (default: 7)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the points")
    parser.add_argument("--cpu", type=int,
                        help="CPU to pin to (default: the allowed CPU least busy over the first second)")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures to this JSON file")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    arguments = parser.parse_args(argv)
    if arguments.points < 1 or arguments.repeats < 1:
        parser.error("--points and --repeats must be >= 1")
    return arguments


def pin_to_one_cpu(cpu: int | None) -> str:
    """Pin this process to one CPU where the platform allows it; a sentence saying what was done."""
    threads = "BLAS/OpenMP threads = 1"
    if _NUMPY_WAS_LOADED:
        threads += " [numpy was imported before this module: the thread settings may not apply]"
    return f"{threads}; {pin_to_cpu(cpu)}"


def load_average() -> float | None:
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None


def time_call(function, repeats: int) -> dict:
    """Run ``function()`` ``repeats`` times (after one untimed call); wall and thread-CPU times in ms."""
    function()
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.thread_time()
        function()
        wall.append(time.perf_counter() - start)
        cpu.append(time.thread_time() - start_cpu)
    return {"median_ms": 1e3 * float(np.median(wall)), "min_ms": 1e3 * float(np.min(wall)),
            "median_cpu_ms": 1e3 * float(np.median(cpu))}


def benchmark_map(name: str, n_points: int, repeats: int, seed: int) -> dict:
    terrain = load_map(name)
    rng = np.random.default_rng(seed)
    n0, n1, e0, e1 = terrain.extent
    north = rng.uniform(n0, n1, n_points)
    east = rng.uniform(e0, e1, n_points)

    timings = {
        "elevation": time_call(lambda: terrain.elevation(north, east), repeats),
        "elevation_and_gradient": time_call(lambda: terrain.elevation_and_gradient(north, east), repeats),
    }
    h, dh_dn, dh_de = terrain.elevation_and_gradient(north, east)
    h_only = terrain.elevation(north, east)

    # Reference 1: scipy's interpolating bicubic spline on the same grid (not-a-knot, s = 0).
    reference = RectBivariateSpline(terrain.north_m, terrain.east_m, terrain.elevation_m, kx=3, ky=3, s=0)
    timings["scipy_RectBivariateSpline_ev_value"] = time_call(lambda: reference.ev(north, east), repeats)
    ref_h = reference.ev(north, east)
    ref_dn = reference.ev(north, east, dx=1)
    ref_de = reference.ev(north, east, dy=1)

    # Reference 2: our knots and coefficients evaluated by scipy's de Boor (NdBSpline).
    knots = terrain.bspline_knots
    same_spline = NdBSpline(knots, np.asarray(terrain.bspline_coefficients), 3)
    points = np.column_stack([north, east])
    timings["scipy_NdBSpline_value"] = time_call(lambda: same_spline(points), max(1, min(repeats, 3)))
    nd_h = same_spline(points)
    nd_dn = same_spline(points, nu=(1, 0))
    nd_de = same_spline(points, nu=(0, 1))

    # The interpolation condition at every grid node.
    grid_n, grid_e = np.meshgrid(terrain.north_m, terrain.east_m, indexing="ij")
    node_error = float(np.max(np.abs(terrain.elevation(grid_n, grid_e) - terrain.elevation_m)))

    def max_abs(a, b) -> float:
        return float(np.max(np.abs(a - b)))

    slope = np.hypot(ref_dn, ref_de)
    return {
        "map": name,
        "grid": list(terrain.elevation_m.shape),
        "spacing_m": list(terrain.spacing_m),
        "points": n_points,
        "relief_m": float(np.ptp(terrain.elevation_m)),
        "max_slope_m_per_m": float(np.max(slope)),
        "timings": timings,
        "ns_per_point": {key: 1e6 * value["median_ms"] / n_points for key, value in timings.items()},
        "elevation_calls_agree": bool(np.array_equal(h, h_only)),
        "vs_RectBivariateSpline": {"value_m": max_abs(h, ref_h), "dh_dnorth": max_abs(dh_dn, ref_dn),
                                   "dh_deast": max_abs(dh_de, ref_de)},
        "vs_NdBSpline_same_coefficients": {"value_m": max_abs(h, nd_h), "dh_dnorth": max_abs(dh_dn, nd_dn),
                                           "dh_deast": max_abs(dh_de, nd_de)},
        "max_grid_node_error_m": node_error,
        "nan_count": int(np.count_nonzero(~np.isfinite(h))),
    }


def format_tables(rows: list[dict], setup: str, loads: tuple) -> str:
    out = [
        "terrain interpolant: time on random points in the map (median of repeats, one call each)",
        setup,
        f"1-min load average: {_fmt(loads[0])} at start, {_fmt(loads[1])} at end",
        f"{'map':<10} {'points':>8} {'call':<36} {'median ms':>10} {'min ms':>9} {'cpu ms':>9} {'ns/point':>9}",
    ]
    labels = {"elevation": "TerrainMap.elevation",
              "elevation_and_gradient": "TerrainMap.elevation_and_gradient",
              "scipy_RectBivariateSpline_ev_value": "(scipy RectBivariateSpline.ev, value)",
              "scipy_NdBSpline_value": "(scipy NdBSpline, value)"}
    for row in rows:
        for key, timing in row["timings"].items():
            out.append(f"{row['map']:<10} {row['points']:>8} {labels[key]:<36} {timing['median_ms']:>10.2f} "
                       f"{timing['min_ms']:>9.2f} {timing['median_cpu_ms']:>9.2f} {row['ns_per_point'][key]:>9.1f}")
    out += ["", "agreement, max |ours - reference| over the points (value m, gradient m/m)",
            f"{'map':<10} {'reference':<44} {'value m':>10} {'dh/dn':>10} {'dh/de':>10}"]
    for row in rows:
        for key, label in (("vs_RectBivariateSpline", "RectBivariateSpline(kx=ky=3, s=0) on the grid"),
                           ("vs_NdBSpline_same_coefficients", "NdBSpline, our knots and coefficients")):
            d = row[key]
            out.append(f"{row['map']:<10} {label:<44} {d['value_m']:>10.2e} {d['dh_dnorth']:>10.2e} "
                       f"{d['dh_deast']:>10.2e}")
    out.append("")
    for row in rows:
        out.append(f"{row['map']}: grid {row['grid'][0]} x {row['grid'][1]}, spacing {row['spacing_m'][0]:.2f} x "
                   f"{row['spacing_m'][1]:.2f} m, relief {row['relief_m']:.1f} m, max slope "
                   f"{row['max_slope_m_per_m']:.3f} m/m; max |h(node) - grid value| "
                   f"{row['max_grid_node_error_m']:.2e} m; "
                   f"elevation == elevation_and_gradient value: {row['elevation_calls_agree']}; "
                   f"NaN {row['nan_count']}")
    return "\n".join(out) + "\n"


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.2f}"


def main(argv: list[str] | None = None) -> int:
    arguments = parse_arguments(argv)
    logging.basicConfig(level=arguments.log_level, format="%(levelname)s %(name)s: %(message)s")
    setup = pin_to_one_cpu(arguments.cpu)
    load_start = load_average()
    rows = []
    for name in arguments.maps:
        logger.info("%s: %d points, %d repeats", name, arguments.points, arguments.repeats)
        rows.append(benchmark_map(name, arguments.points, arguments.repeats, arguments.seed))
    load_end = load_average()
    sys.stdout.write(format_tables(rows, setup, (load_start, load_end)))
    if arguments.json is not None:
        report = {
            "benchmark": "terrain_interpolant",
            "seed": arguments.seed,
            "repeats": arguments.repeats,
            "one_core": setup,
            "load_average_1min": {"start": load_start, "end": load_end},
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "python": platform.python_version(),
            "machine": platform.machine(),
            "results": rows,
        }
        arguments.json.write_text(json.dumps(report, indent=2) + "\n")
        logger.info("wrote %s", arguments.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
