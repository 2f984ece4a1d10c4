"""Time one particle-filter cycle on a real map, ours against the ``particles`` library's bootstrap filter.

A vehicle flies straight and level over the map's centre at 10 m/s (noise-free truth, ``u = 0``) with a
10 Hz radar altimeter (sigma 2 m) and, for the as-flown configuration, a 10 Hz velocity sensor
(sigma 0.1 m/s). Every filter starts from the default prior (300 m horizontal, 20 m
vertical, 1 m/s, independent Gaussians) centred on the truth, and every filter of one particle count
N gets the *same* readings (one seeded draw per N). A cycle is one 0.1 s step; its time is the
wall-clock time of the call(s) that do it, measured with ``time.perf_counter`` around each step
(median and 90th percentile over the timed steps, after untimed warm-up steps); ``updates/s`` is
``N / median``. The filters of one N run *interleaved*: cycle k of each of them in turn (the order
reversed every other cycle) before cycle k + 1, so that a change of background load hits all of
them alike. The thread CPU time of each step is recorded too (``cpu ms``), which is what moves
least when other processes share the core.

The three filters, exactly:

``ours-bootstrap`` (like for like with ``particles``):
    the textbook filter of ``companion/bootstrap_filter.py`` on its compiled kernels (``kernels="numba"``, the
    default, compiled before the timing starts; ``ours-bootstrap-numpy`` is the same filter on its numpy
    reference path),
    ``BootstrapFilter(PlantModel(), AltimeterModel(map, 2), N, prior, rng, resample_threshold=0.5,
    resampling="systematic")``, and one ``update_altitude(t, y, u=0)`` per step, no velocity readings,
    then its weighted mean *and full 6 x 6 covariance*. The steps below are the numpy path's; the compiled
    one does the same arithmetic in one blocked pass (prediction, spline, log weights), then the
    normalisation with the moments, and draws its normals by its own ziggurat from the same generator's
    raw words. Each step: draw the 6-D process noise
    (``numpy.random.Generator``, PCG64), ``x <- A x + B u + L xi`` (ZOH transition and process noise of
    ``companion/plant_model.py``); ``TerrainMap.elevation`` on the N particles (bicubic spline,
    vectorised); ``log w += -1/2 ((y + d + h(n, e))/sigma)^2`` (``-inf`` off the map,
    ``companion/observation_models.py``); normalise in log space; ESS; systematic resampling when
    ``ESS < N/2``. (Until 2026-12-22 this row was the flown ``ParticleFilter`` with its additions
    switched off, which still assimilated the first reading in closed form.)
``particles-bootstrap`` (``particles`` 0.4, N. Chopin's SMC library, what a user might pick):
    a ``particles.state_space_models.StateSpaceModel`` with ``PX0`` = the law of the prior after
    the first 0.1 s prediction (exact Gaussian push-forward, so that its time 0 is our first
    reading), ``PX(t, xp) = MvNormal(loc=xp A^T + B u, cov=Q(0.1))`` (the same A, B, Q matrices),
    ``PY(t, xp, x) = Normal(loc=-d - TerrainMap.elevation(n, e), scale=2)`` (the same map object, the
    same vectorised call), run by ``particles.SMC(fk=Bootstrap(ssm, data=readings), N=N,
    resampling="systematic", ESSrmin=0.5)``, one ``next(smc)`` per step: resample if
    ``ESS < N/2``, move, reweight (NaN log-weights off the map become ``-inf``, as ours). Its
    random numbers come from numpy's global legacy ``RandomState`` (``scipy.stats.norm.rvs``;
    the library takes no ``Generator``), seeded with ``numpy.random.seed``. Run twice: bare (its
    default summaries only: ESS, resampling flag, log-likelihood) and with the ``Moments``
    collector (weighted mean and per-component variance every step, the nearest it has to our
    always-computed summary, still less work than our full covariance). Its ``numba``-compiled
    resampler is compiled before timing starts.
``ours-as-flown`` (for information; not comparable with ``particles``):
    the flown ``ParticleFilter`` on its default compiled kernels (``kernels="numba"``,
    ``companion/filter_kernels.py``), compiled before the timing starts; ``ours-as-flown-numpy`` is the
    same filter on its numpy reference path (``kernels="numpy"``), for the kernels' speed-up.
    Both: the mission defaults (``missions/schema.py`` ``FilterSpec``): ``marginalise_down=True``,
    ``regularise=True``, ``jitter_cap=16``, systematic resampling at
    ``ESS < N/2``, and per step ``update_altitude(t, ...)`` then ``update_velocity(t, ...)`` (same
    time stamp, as ``sim/flight.py`` sends them; the second prediction is a no-op).

The ratio ``ours / particles`` is of the medians, per N, for the bootstrap configuration (< 1:
ours is faster; ``speed-up`` is its inverse); the CPU-time ratio is printed beside it.

Not timed, and printed as "parts" for scale: ``TerrainMap.elevation`` on the final cloud, and the
6 x N standard normal draw of one prediction with each side's generator. Both sides do these two
in every cycle, on the same map, so ``particles' cycle / (terrain + our noise draw)`` bounds the
speed-up any implementation of this algorithm on top of this map call and numpy's normals could reach
(``ours-bootstrap-numpy``; the compiled path evaluates the spline and draws its normals itself, so it can
pass the bound).

One core: the BLAS/OpenMP thread counts are set to 1 *before numpy is imported* (``OMP_NUM_THREADS``,
``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS``, ``VECLIB_MAXIMUM_THREADS``, ``NUMEXPR_NUM_THREADS``,
``NUMBA_NUM_THREADS``) and the process is pinned to one CPU with ``os.sched_setaffinity`` where the
platform has it (``--cpu``; default the allowed CPU least busy over one second, from ``/proc/stat``).
The output says which, and the 1-minute load average at the start and the end (other processes on
the same core inflate every figure).

Needs ``pip install -e .[bench]`` for the comparison (``particles``); without it, or with
``--no-particles``, only our filter is timed.

Usage::

    python benchmarks/bench_particle_filter.py                       # N = 1e3 .. 1e6, jacksboro
    python benchmarks/bench_particle_filter.py --json out.json
    python benchmarks/bench_particle_filter.py --n 5000 100000 --steps 200 --map detour
"""

from __future__ import annotations

import os
import sys

_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
                     "NUMEXPR_NUM_THREADS", "NUMBA_NUM_THREADS")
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
from cpu_pinning import pin_to_cpu  # noqa: E402

from dualnav.companion.bootstrap_filter import BootstrapFilter  # noqa: E402
from dualnav.companion.filter_kernels import warm_up  # noqa: E402
from dualnav.companion.observation_models import AltimeterModel  # noqa: E402
from dualnav.companion.particle_filter import ParticleFilter  # noqa: E402
from dualnav.companion.plant_model import PlantModel  # noqa: E402
from dualnav.terrain import load_map  # noqa: E402

logger = logging.getLogger("bench_particle_filter")

SENSOR_PERIOD_S = 0.1
SIGMA_ALT_M = 2.0
SIGMA_VEL_M_S = 0.1
HEIGHT_ABOVE_TERRAIN_M = 500.0
GROUND_SPEED_M_S = 10.0
PRIOR_STD = np.array([300.0, 300.0, 20.0, 1.0, 1.0, 1.0])
DEFAULT_N = [1_000, 10_000, 100_000, 1_000_000]
LARGE_N = 1_000_000
"""From this N on, the number of timed steps is ``max(10, steps // 5)`` (a step takes up to seconds)."""
TARGET_N, TARGET_SPEED_UP = 100_000, 5.0
#: Issue 14's targets at N = 1e5, ms per update (single-threaded): the textbook filter and the flown one.
TARGET_MS = {"ours-bootstrap": 4.0, "ours-as-flown": 6.0}


def parse_arguments(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--map", default="jacksboro", help="terrain map name or file for terrain.load_map (default: jacksboro)"
    )
    parser.add_argument("--n", type=int, nargs="+", default=DEFAULT_N,
                        help="particle counts (default: 1000 10000 100000 1000000)")
    parser.add_argument("--million", action="store_true", help="also run N = 1 000 000 if not in --n")
    parser.add_argument("--steps", type=int, default=100,
                        help=f"timed steps per particle count (default: 100; max(10, steps // 5) from N = {LARGE_N})")
    parser.add_argument("--warmup", type=int, default=5, help="untimed steps before timing (default: 5, at least 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the filters and the sensor noise")
    parser.add_argument("--cpu", type=int,
                        help="CPU to pin to (default: the allowed CPU least busy over the first second)")
    parser.add_argument("--no-particles", action="store_true", help="skip the particles library's filter")
    parser.add_argument("--no-as-flown", action="store_true", help="skip the as-flown configuration")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures to this JSON file")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    arguments = parser.parse_args(argv)
    if arguments.steps < 1 or arguments.warmup < 1 or min(arguments.n) < 1:
        parser.error("--steps and --warmup must be >= 1 and every --n >= 1")
    return arguments


# ----------------------------------------------------------------------------------------------
# One core
# ----------------------------------------------------------------------------------------------


def pin_to_one_cpu(cpu: int | None) -> str:
    """Pin this process to one CPU where the platform allows it; a sentence saying what was done."""
    threads = "BLAS/OpenMP threads = 1 (" + ", ".join(f"{v}=1" for v in _THREAD_VARIABLES[:3]) + ", ...)"
    if _NUMPY_WAS_LOADED:
        threads += " [numpy was imported before this module: the thread settings may not apply]"
    blas = _blas_threads()
    if blas is not None:
        threads += f"; threadpoolctl sees {blas}"
    return f"{threads}; {pin_to_cpu(cpu)}"


def _blas_threads() -> str | None:
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return None
    pools = threadpool_info()
    return ", ".join(f"{p['internal_api']} {p['num_threads']} thread(s)" for p in pools) or "no thread pool"


def load_average() -> float | None:
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None


# ----------------------------------------------------------------------------------------------
# The flight and its readings (shared by every filter of one N)
# ----------------------------------------------------------------------------------------------


def make_flight(terrain, model: PlantModel, n_steps: int, seed: int) -> dict:
    """Truth at steps 0..n_steps (0: the prior's time), altimeter and velocity readings at steps 1..n_steps."""
    rng_sensor = np.random.default_rng(seed + 1)
    north_min, north_max, east_min, east_max = terrain.extent
    north0 = 0.5 * (north_min + north_max)
    east0 = 0.5 * (east_min + east_max)
    velocity = GROUND_SPEED_M_S * np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0])
    down = -(float(terrain.elevation(north0, east0)) + HEIGHT_ABOVE_TERRAIN_M)
    truth = [np.array([north0, east0, down, *velocity])]
    altimeter, velocity_readings = [], []
    hover = np.zeros(3)
    for _ in range(n_steps):
        state = model.predict_mean(truth[-1], hover, SENSOR_PERIOD_S)
        truth.append(state)
        altimeter.append(-state[2] - float(terrain.elevation(state[0], state[1]))
                         + SIGMA_ALT_M * rng_sensor.standard_normal())
        velocity_readings.append(state[3:] + SIGMA_VEL_M_S * rng_sensor.standard_normal(3))
    return {"truth": truth, "altimeter": altimeter, "velocity": velocity_readings, "u": hover}


def _summary(label: str, n_particles: int, step_ms, cpu_ms, resampled, mean, truth, extra: dict) -> dict:
    step_ms = np.asarray(step_ms)
    cpu_ms = np.asarray(cpu_ms)
    resampled = np.asarray(resampled, dtype=bool)
    median = float(np.median(step_ms))
    return {
        "filter": label,
        "n_particles": n_particles,
        "steps": int(step_ms.size),
        "median_ms": median,
        "p90_ms": float(np.percentile(step_ms, 90)),
        "median_cpu_ms": float(np.median(cpu_ms)),
        "updates_per_s": n_particles / (median / 1e3),
        "resample_fraction": float(resampled.mean()),
        "median_resampling_step_ms": float(np.median(step_ms[resampled])) if resampled.any() else None,
        "final_horizontal_error_m": float(np.hypot(*(np.asarray(mean)[:2] - truth[:2]))),
        **extra,
    }


# ----------------------------------------------------------------------------------------------
# The filters, each stepped by the same timing loop
# ----------------------------------------------------------------------------------------------


class OurFilter:
    """``BootstrapFilter`` or the flown ``ParticleFilter``; ``step(k)`` is one cycle (see the module docstring)."""

    def __init__(self, terrain, model: PlantModel, flight: dict, n_particles: int, seed: int, as_flown: bool,
                 kernels: str = "numba", threads: int = 1):
        self.label = ("ours-as-flown" if as_flown else "ours-bootstrap") + ("" if kernels == "numba" else f"-{kernels}")
        self.label += "" if threads == 1 else f"-{threads}-threads"
        self.terrain, self.flight, self.n_particles = terrain, flight, n_particles
        self.seed, self.as_flown = seed, as_flown
        rng = np.random.default_rng(seed)
        if as_flown:
            self.pf = ParticleFilter(model, terrain, n_particles, flight["truth"][0], PRIOR_STD, rng,
                                     sigma_alt_m=SIGMA_ALT_M, marginalise_down=True, kernels=kernels,
                                     threads=threads)
        else:
            self.pf = BootstrapFilter(model, AltimeterModel(terrain, SIGMA_ALT_M), n_particles, flight["truth"][0],
                                      PRIOR_STD, rng, resample_threshold=0.5, resampling="systematic", kernels=kernels)
        self.velocity_cov = SIGMA_VEL_M_S**2 * np.eye(3)
        self.velocity_ms: list[float] = []
        self.posterior = None

    def step(self, k: int) -> bool:
        """Cycle ``k`` (reading ``k``, time ``(k + 1) · 0.1 s``); returns whether it resampled."""
        t = (k + 1) * SENSOR_PERIOD_S
        u = self.flight["u"]
        if not self.as_flown:  # the textbook filter: the update, then its summary (the flown one always summarises)
            resamples = self.pf.n_resamples
            self.pf.update_altitude(t, self.flight["altimeter"][k], u)
            self.posterior = (self.pf.mean, self.pf.cov)
            return self.pf.n_resamples > resamples
        self.posterior = self.pf.update_altitude(t, self.flight["altimeter"][k], u)
        resampled = self.posterior.resampled
        if self.as_flown:
            start = time.perf_counter()
            self.posterior = self.pf.update_velocity(t, self.flight["velocity"][k], self.velocity_cov, u)
            self.velocity_ms.append(1e3 * (time.perf_counter() - start))
        return resampled

    def mean(self) -> np.ndarray:
        return self.posterior.mean if self.as_flown else self.posterior[0]

    def parts(self, repeats: int, warmup: int) -> dict:
        particles = self.pf.particles
        noise = np.empty((6, self.n_particles))
        draw = np.random.default_rng(self.seed).standard_normal
        parts = {
            "median_terrain_lookup_ms": _median_ms(lambda: self.terrain.elevation(particles[:, 0], particles[:, 1]),
                                                   repeats),
            "median_noise_draw_ms": _median_ms(lambda: draw(out=noise), repeats),
            "n_degenerate_updates": self.pf.n_degenerate_updates,
        }
        if self.as_flown:
            parts["median_velocity_update_ms"] = float(np.median(self.velocity_ms[warmup:]))
        return parts


def particles_version() -> str | None:
    try:
        import particles
    except ImportError:
        return None
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("particles")
    except PackageNotFoundError:
        return getattr(particles, "__version__", "unknown")


def make_particles_model(terrain, model: PlantModel, flight: dict):
    """The same plant and altimeter as a ``particles.state_space_models.StateSpaceModel`` (see the module docstring)."""
    from particles import distributions as dists
    from particles import state_space_models as ssms

    transition, control = model.transition(SENSOR_PERIOD_S)
    drift = control @ flight["u"]
    process_cov = model.process_noise_cov(SENSOR_PERIOD_S)
    # Time 0 of the particles run is our first reading: X_0 is the prior after one prediction.
    x0_mean = transition @ flight["truth"][0] + drift
    x0_cov = transition @ np.diag(PRIOR_STD**2) @ transition.T + process_cov

    class TerrainAidedNavigation(ssms.StateSpaceModel):
        """X_t = A X_{t-1} + B u + xi, xi ~ N(0, Q); Y_t ~ N(-d_t - h(n_t, e_t), sigma²)."""

        def PX0(self):
            return dists.MvNormal(loc=x0_mean, cov=x0_cov)

        def PX(self, t, xp):
            return dists.MvNormal(loc=xp @ transition.T + drift, cov=process_cov)

        def PY(self, t, xp, x):
            return dists.Normal(loc=-x[:, 2] - terrain.elevation(x[:, 0], x[:, 1]), scale=SIGMA_ALT_M)

    return TerrainAidedNavigation()


class ParticlesFilter:
    """``particles.SMC(fk=Bootstrap(...))``; ``step(k)`` is one ``next(smc)`` (see the module docstring)."""

    def __init__(self, terrain, model: PlantModel, flight: dict, n_particles: int, moments: bool):
        import particles
        from particles import collectors
        from particles import resampling as rs
        from particles import state_space_models as ssms

        rs.systematic(np.full(8, 0.125), 8)  # compile the numba resampler outside the timing
        self.label = "particles-bootstrap+moments" if moments else "particles-bootstrap"
        self.n_particles, self.moments = n_particles, moments
        ssm = make_particles_model(terrain, model, flight)
        self.smc = particles.SMC(fk=ssms.Bootstrap(ssm=ssm, data=flight["altimeter"]), N=n_particles,
                                 resampling="systematic", ESSrmin=0.5,
                                 collect=[collectors.Moments()] if moments else None)

    def step(self, k: int) -> bool:
        next(self.smc)
        return bool(self.smc.rs_flag)

    def mean(self) -> np.ndarray:
        return self.smc.W @ self.smc.X

    def parts(self, repeats: int, warmup: int) -> dict:
        if self.moments:
            return {}
        from scipy import stats  # its prediction noise: scipy.stats.norm.rvs on the global legacy RandomState

        return {"median_noise_draw_ms": _median_ms(lambda: stats.norm.rvs(size=(self.n_particles, 6)), repeats)}


def run_interleaved(filters: list, flight: dict, warmup: int) -> list[dict]:
    """Step every filter through the same readings, one cycle of each in turn (the order alternating
    from cycle to cycle), so that all of them see the same background load; time each call."""
    n_steps = len(flight["altimeter"])
    records = {id(f): ([], [], []) for f in filters}
    for k in range(n_steps):
        for f in (filters if k % 2 == 0 else filters[::-1]):
            start, start_cpu = time.perf_counter(), time.thread_time()
            resampled = f.step(k)
            end, end_cpu = time.perf_counter(), time.thread_time()
            if k >= warmup:
                wall, cpu, flags = records[id(f)]
                wall.append(1e3 * (end - start))
                cpu.append(1e3 * (end_cpu - start_cpu))
                flags.append(resampled)
    rows = []
    for f in filters:
        wall, cpu, flags = records[id(f)]
        extra = f.parts(min(len(wall), 20), warmup)
        rows.append(_summary(f.label, f.n_particles, wall, cpu, flags, f.mean(), flight["truth"][-1], extra))
    return rows


def _median_ms(function, repeats: int) -> float:
    times = []
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


# ----------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------


def format_tables(rows: list[dict], ratios: list[dict], map_name: str, setup: str, loads: tuple) -> str:
    out = [
        f"particle filter, one 0.1 s cycle (predict + altimeter update (+ velocity update as flown) "
        f"(+ resampling when triggered)), map {map_name!r}",
        setup,
        f"1-min load average: {_fmt(loads[0], '.2f')} at start, {_fmt(loads[1], '.2f')} at end",
        f"{'filter':<28} {'N':>8} {'steps':>5} {'median ms':>10} {'p90 ms':>9} {'cpu ms':>9} {'updates/s':>10} "
        f"{'resampled':>9} {'ms when':>9} {'error m':>8}",
        f"{'':<28} {'':>8} {'':>5} {'':>10} {'':>9} {'(median)':>9} {'':>10} {'fraction':>9} "
        f"{'resampled':>9} {'(final)':>8}",
    ]
    for row in rows:
        out.append(
            f"{row['filter']:<28} {row['n_particles']:>8} {row['steps']:>5} {row['median_ms']:>10.3f} "
            f"{row['p90_ms']:>9.3f} {row['median_cpu_ms']:>9.3f} {row['updates_per_s']:>10.3g} "
            f"{row['resample_fraction']:>9.2f} {_fmt(row['median_resampling_step_ms'], '.3f'):>9} "
            f"{row['final_horizontal_error_m']:>8.1f}"
        )
    out.append("parts, alone (median ms): terrain = TerrainMap.elevation on the N particles; noise = the 6 x N "
               "standard normal draw of one prediction (ours: Generator(PCG64); particles: scipy.stats.norm.rvs)")
    for row in rows:
        parts = []
        if "median_terrain_lookup_ms" in row:
            parts.append(f"terrain {row['median_terrain_lookup_ms']:.3f}")
        if "median_noise_draw_ms" in row:
            parts.append(f"noise {row['median_noise_draw_ms']:.3f}")
        if "median_velocity_update_ms" in row:
            parts.append(f"velocity update {row['median_velocity_update_ms']:.3f} of the cycle")
        if "n_degenerate_updates" in row:
            parts.append(f"{row['n_degenerate_updates']} degenerate updates")
        if parts:
            out.append(f"  {row['filter']:<28} N={row['n_particles']:<8} " + ", ".join(parts))
    if ratios:
        out += ["", "ours-bootstrap / particles-bootstrap (median time ratio; speed-up = 1 / ratio)",
                f"{'N':>8} {'ratio (bare)':>13} {'speed-up':>9} {'ratio (+moments)':>17} {'speed-up':>9} "
                f"{'cpu ratio (bare)':>17} {'cpu (+moments)':>15} {'bound':>6}"]
        for r in ratios:
            out.append(f"{r['n_particles']:>8} {_fmt(r['ratio_bare'], '.3f'):>13} {_fmt(r['speed_up_bare'], '.1f'):>9} "
                       f"{_fmt(r['ratio_moments'], '.3f'):>17} {_fmt(r['speed_up_moments'], '.1f'):>9} "
                       f"{_fmt(r['cpu_ratio_bare'], '.3f'):>17} {_fmt(r['cpu_ratio_moments'], '.3f'):>15} "
                       f"{_fmt(r['speed_up_bound_bare'], '.1f'):>6}")
        out.append("bound: particles' (bare) cycle / (terrain lookup + our noise draw), the largest speed-up "
                   "possible while both evaluate the same map and draw 6 x N normals per cycle")
    out += ["", _targets(rows, ratios)]
    return "\n".join(out) + "\n"


def _targets(rows: list[dict], ratios: list[dict]) -> str:
    lines = ["targets:"]
    for label, target in TARGET_MS.items():
        row = next((r for r in rows if r["filter"] == label and r["n_particles"] == TARGET_N), None)
        if row is not None:
            verdict = "met" if row["median_ms"] <= target else "NOT met"
            lines.append(f"  {label} N={TARGET_N}: {row['median_ms']:.2f} ms median wall, "
                         f"{row['median_cpu_ms']:.2f} ms CPU (target <= {target:g} ms): {verdict}")
    for r in ratios:
        if r["speed_up_bare"] is not None:
            verdict = "met" if r["speed_up_bare"] >= TARGET_SPEED_UP else "NOT met"
            lines.append(f"  N={r['n_particles']}: {r['speed_up_bare']:.1f}x faster than particles (bare), "
                         f"{_fmt(r['speed_up_moments'], '.1f')}x (+moments) "
                         f"(target >= {TARGET_SPEED_UP:g}x): {verdict}")
    if len(lines) == 1:
        lines.append(f"  (not evaluated: they need N = {TARGET_N} and the particles comparison)")
    return "\n".join(lines)


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _ratio(ours: dict, theirs: dict, key: str = "median_ms") -> float:
    return ours[key] / theirs[key]


def main(argv: list[str] | None = None) -> int:
    arguments = parse_arguments(argv)
    logging.basicConfig(level=arguments.log_level, format="%(levelname)s %(name)s: %(message)s")
    setup = pin_to_one_cpu(arguments.cpu)
    load_start = load_average()
    terrain = load_map(arguments.map)
    model = PlantModel()
    logger.info("filter kernels compiled or loaded in %.2f s", warm_up(terrain))
    counts = list(arguments.n)
    if arguments.million and LARGE_N not in counts:
        counts.append(LARGE_N)
    version = None if arguments.no_particles else particles_version()
    if not arguments.no_particles and version is None:
        logger.warning("the particles library is not installed (pip install -e .[bench]): comparison skipped")
    rows, ratios = [], []
    for n_particles in counts:
        steps = arguments.steps if n_particles < LARGE_N else max(10, arguments.steps // 5)
        flight = make_flight(terrain, model, arguments.warmup + steps, arguments.seed)
        logger.info("N = %d: %d warm-up + %d timed steps", n_particles, arguments.warmup, steps)
        filters = [OurFilter(terrain, model, flight, n_particles, arguments.seed, as_flown=False),
                   OurFilter(terrain, model, flight, n_particles, arguments.seed, as_flown=False, kernels="numpy")]
        if version is not None:
            np.random.seed(arguments.seed)  # the particles library's only random source
            filters += [ParticlesFilter(terrain, model, flight, n_particles, moments=False),
                        ParticlesFilter(terrain, model, flight, n_particles, moments=True)]
        if not arguments.no_as_flown:
            filters += [OurFilter(terrain, model, flight, n_particles, arguments.seed, as_flown=True),
                        OurFilter(terrain, model, flight, n_particles, arguments.seed, as_flown=True, kernels="numpy")]
        these = run_interleaved(filters, flight, arguments.warmup)
        rows += these
        by_label = {row["filter"]: row for row in these}
        if version is not None:
            ours, bare, moments = (by_label[k] for k in ("ours-bootstrap", "particles-bootstrap",
                                                          "particles-bootstrap+moments"))
            ratio_bare, ratio_moments = _ratio(ours, bare), _ratio(ours, moments)
            ratios.append({"n_particles": n_particles, "ratio_bare": ratio_bare, "speed_up_bare": 1.0 / ratio_bare,
                           "ratio_moments": ratio_moments, "speed_up_moments": 1.0 / ratio_moments,
                           "cpu_ratio_bare": _ratio(ours, bare, "median_cpu_ms"),
                           "cpu_ratio_moments": _ratio(ours, moments, "median_cpu_ms"),
                           "speed_up_bound_bare": bare["median_ms"] / (ours["median_terrain_lookup_ms"]
                                                                       + ours["median_noise_draw_ms"])})
        for row in these:
            logger.info("  %s: median %.3f ms, final horizontal error %.1f m", row["filter"], row["median_ms"],
                        row["final_horizontal_error_m"])
    load_end = load_average()
    sys.stdout.write(format_tables(rows, ratios, arguments.map, setup, (load_start, load_end)))
    if arguments.json is not None:
        report = {
            "benchmark": "particle_filter_cycle",
            "map": arguments.map,
            "sensor_period_s": SENSOR_PERIOD_S,
            "sigma_alt_m": SIGMA_ALT_M,
            "sigma_vel_m_s": SIGMA_VEL_M_S,
            "warmup_steps": arguments.warmup,
            "seed": arguments.seed,
            "one_core": setup,
            "load_average_1min": {"start": load_start, "end": load_end},
            "numpy": np.__version__,
            "particles": version,
            "python": platform.python_version(),
            "machine": platform.machine(),
            "processor": platform.processor(),
            "results": rows,
            "ratios_ours_over_particles": ratios,
            "targets": {"n_particles": TARGET_N, "max_ms": TARGET_MS, "min_speed_up": TARGET_SPEED_UP},
        }
        arguments.json.write_text(json.dumps(report, indent=2) + "\n")
        logger.info("wrote %s", arguments.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
