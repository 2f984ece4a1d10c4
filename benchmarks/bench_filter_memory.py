"""Peak resident memory of the particle filter per particle: the calibration of ``companion/memory_budget.py``.

Each particle count N runs in a fresh process (``python benchmarks/bench_filter_memory.py --child N``):
imports, the detour map, a 10-particle filter cycled once (so that the map's and numpy's own buffers
are in place), then the peak resident set is reset (``/proc/self/clear_refs``, Linux) and the mission's
filter (``dualnav.companion.estimator.build_filter`` on the built-in ``detour`` mission, ``n_particles`` =
``n_particles_acquisition`` = N) is built and cycled 60 times at 10 Hz as the companion does
(``update_altitude`` then ``update_velocity`` at the same time stamp, the prior and the truth over the
steepest relief of the map, so that it resamples and regularises), with the newest posterior kept alive as
the service keeps it.
The figure is ``VmHWM`` (peak RSS) after the cycles minus the RSS at the reset; bytes per particle
is the slope between two counts, ``(peak(N2) - peak(N1)) / (N2 - N1)``.

Usage::

    python benchmarks/bench_filter_memory.py                       # N = 20 000 and 200 000
    python benchmarks/bench_filter_memory.py --counts 20000 200000 2000000
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

#: Prior mean (and truth) over the steepest relief of the detour map (slope 0.8), so that the filter resamples
#: and regularises on most cycles as it does while localising; over the plateau it never resamples.
RELIEF_NED_M = (5270.0, 5980.0, -600.0)


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def measure(n_particles: int, cycles: int = 60) -> dict:
    """Peak RSS growth (bytes) of building and cycling the mission's filter with ``n_particles``."""
    import numpy as np

    from dualnav.companion.estimator import build_filter
    from dualnav.missions import load_mission
    from dualnav.terrain import load_map

    mission = load_mission("detour").with_overrides(prior__position_ned_m=RELIEF_NED_M)
    terrain = load_map(mission.resolve_map_path())
    truth = mission.prior.mean
    height = float(-truth[2] - terrain.elevation(np.array([truth[0]]), np.array([truth[1]]))[0])
    v_cov = np.eye(3) * mission.sensors.velocity_sigma_m_s ** 2

    def cycle(pf, steps: int) -> object:
        posterior = None
        for k in range(1, steps + 1):
            t = 0.1 * k
            posterior = pf.update_altitude(t, height, np.zeros(3))
            posterior = pf.update_velocity(t, truth[3:], v_cov, np.zeros(3))
        return posterior

    small = mission.with_overrides(filter__n_particles=10, filter__n_particles_acquisition=10)
    cycle(build_filter(small, terrain, np.random.default_rng(0)), 3)
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset VmHWM to the current RSS
    base_kib = _status_kib("VmRSS")
    big = mission.with_overrides(filter__n_particles=n_particles, filter__n_particles_acquisition=n_particles)
    pf = build_filter(big, terrain, np.random.default_rng(1))
    posterior = cycle(pf, cycles)
    peak_kib = _status_kib("VmHWM")
    return {"n_particles": n_particles, "peak_growth_bytes": (peak_kib - base_kib) * 1024,
            "resamples": pf.n_resamples, "ess": posterior.ess}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--counts", type=int, nargs="+", default=[20000, 200000])
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child is not None:
        print(json.dumps(measure(args.child)))
        return 0
    rows = []
    for n in args.counts:
        out = subprocess.run([sys.executable, __file__, "--child", str(n)], capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        row = rows[-1]
        print(f"N = {n:>9}: peak RSS growth {row['peak_growth_bytes'] / 2**20:8.1f} MiB "
              f"({row['peak_growth_bytes'] / n:6.1f} B/particle, {row['resamples']} resamplings)")
    for a, b in zip(rows, rows[1:]):
        slope = (b["peak_growth_bytes"] - a["peak_growth_bytes"]) / (b["n_particles"] - a["n_particles"])
        print(f"slope {a['n_particles']} -> {b['n_particles']}: {slope:.1f} B/particle")
    return 0


if __name__ == "__main__":
    sys.exit(main())
