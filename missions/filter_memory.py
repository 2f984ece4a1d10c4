"""Does the companion's particle filter fit in this machine's memory? Checked before anything flies.

The filter (``companion/particle_filter.py``) keeps its cloud state-major, (6, N) float64, and per
particle it holds: the cloud (48 B), the prediction noise scratch (48 B), two moment workspaces
(96 B), weights and log weights (16 B), about 208 B in all; a cycle adds its temporaries (the
predicted cloud beside the old one, which the published posterior still holds, 48 B; the log
likelihood, the candidate and normalised weights, the terrain heights, a few ``(N,)`` arrays of 8 B;
a resampling the ancestors and the resampled cloud, 56 B, and the jitter draws, 16 B).

Measured (``benchmarks/bench_filter_memory.py``: the detour mission's filter built and cycled 60
times at 10 Hz over relief, so that it resamples and regularises, peak RSS growth per process,
2026-12-22 on this 2-core machine): 2.9 MiB at N = 20 000, 71.7 MiB at 200 000, 702.1 MiB at
2 000 000; the slope is 400.8 B/particle from 20 000 to 200 000 and 367.2 B/particle from 200 000
to 2 000 000. :data:`FILTER_BYTES_PER_PARTICLE` is the larger slope, rounded up: 400 B. Cross-check on
the whole companion in a flight (``dualnav-sim fly detour --policy alpha --time-limit 5`` with
``n_particles = n_particles_acquisition = N``, its checkpoints and snapshots included; ``peak_rss_mb``
of ``summary.json``): 94.7 MiB at N = 1000, 423.0 MiB at 1 000 000, so 345 B/particle.

The filter starts with ``max(filter.n_particles, filter.n_particles_acquisition)`` particles (the
acquisition phase) and is cut down to ``filter.n_particles`` later, so the larger count is the peak.
The companion's fixed cost (Python, CasADi, the map and the MPC, a few hundred MiB) is not included.
"""

from __future__ import annotations

import os
from pathlib import Path

from dualnav.missions.errors import MissionError
from dualnav.missions.schema import FilterSpec

FILTER_BYTES_PER_PARTICLE = 400
"""Peak resident bytes of the particle filter per particle (module docstring: measured 367-401 B)."""

GIB = 2**30


def peak_particle_count(spec: FilterSpec) -> tuple[str, int]:
    """The filter's largest particle count and the mission key that sets it.

    ``("filter.n_particles_acquisition", n)`` while acquiring with more particles than
    ``filter.n_particles``, else ``("filter.n_particles", n)``.
    """
    if spec.n_particles_acquisition > spec.n_particles:
        return "filter.n_particles_acquisition", int(spec.n_particles_acquisition)
    return "filter.n_particles", int(spec.n_particles)


def filter_memory_bytes(n_particles: int) -> int:
    """Estimated peak resident memory of a filter of ``n_particles``: ``N x`` :data:`FILTER_BYTES_PER_PARTICLE`."""
    return int(n_particles) * FILTER_BYTES_PER_PARTICLE


def parse_mem_available(meminfo_text: str) -> int | None:
    """``MemAvailable`` of a ``/proc/meminfo`` text, in bytes (None if the line is missing or malformed)."""
    for line in meminfo_text.splitlines():
        name, _, rest = line.partition(":")
        if name.strip() == "MemAvailable":
            fields = rest.split()
            if len(fields) == 2 and fields[1] == "kB" and fields[0].isdigit():
                return int(fields[0]) * 1024
            return None
    return None


def available_memory_bytes(meminfo: Path = Path("/proc/meminfo")) -> int | None:
    """Memory available to a new process, bytes: ``MemAvailable`` from ``/proc/meminfo`` (Linux), else the
    free physical pages (``os.sysconf`` ``SC_AVPHYS_PAGES`` x ``SC_PAGE_SIZE``), else None (unknown)."""
    try:
        available = parse_mem_available(meminfo.read_text())
    except OSError:
        available = None
    if available is not None:
        return available
    try:
        pages, page_size = os.sysconf("SC_AVPHYS_PAGES"), os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None
    return pages * page_size if pages > 0 and page_size > 0 else None


def check_filter_memory(spec: FilterSpec, available_bytes: int | None, source: str = "mission") -> None:
    """Raise :class:`MissionError` if the filter's peak particle count needs more memory than ``available_bytes``.

    ``available_bytes`` None (unknown on this platform) skips the check. The message names the key,
    its value, the estimate and what is available, e.g. ``filter.n_particles = 1000000000 needs about
    373 GiB for the filter; this machine has 20.1 GiB available``.
    """
    if available_bytes is None:
        return
    key, count = peak_particle_count(spec)
    needed = filter_memory_bytes(count)
    if needed > available_bytes:
        raise MissionError(
            f"{source}: {key} = {count} needs about {_gib(needed)} GiB for the filter "
            f"({FILTER_BYTES_PER_PARTICLE} B per particle); this machine has {available_bytes / GIB:.1f} GiB available")


def _gib(n_bytes: int) -> str:
    """Bytes as GiB, to 3 significant figures (``"373"``, ``"1.49"``)."""
    return f"{n_bytes / GIB:.3g}"
