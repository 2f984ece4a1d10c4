"""The particle filter's memory estimate and its check against what this machine has available."""

import dataclasses

import pytest

from dualnav.missions import MissionError, load_mission
from dualnav.missions.filter_memory import (FILTER_BYTES_PER_PARTICLE, GIB, available_memory_bytes, check_filter_memory,
                                            filter_memory_bytes, parse_mem_available, peak_particle_count)

MEMINFO = """MemTotal:       32791300 kB
MemFree:         1016540 kB
MemAvailable:   21076228 kB
Buffers:          203000 kB
"""


def filter_spec(n_particles: int, n_acquisition: int = 10):
    return dataclasses.replace(load_mission("detour").filter, n_particles=n_particles,
                               n_particles_acquisition=n_acquisition)


def test_mem_available_is_read_from_meminfo_in_bytes():
    assert parse_mem_available(MEMINFO) == 21076228 * 1024
    assert parse_mem_available("MemTotal: 5 kB\n") is None
    assert parse_mem_available("MemAvailable: lots\n") is None


def test_available_memory_falls_back_to_sysconf_then_none(tmp_path, monkeypatch):
    missing = tmp_path / "meminfo"
    monkeypatch.setattr("os.sysconf", lambda name: {"SC_AVPHYS_PAGES": 1000, "SC_PAGE_SIZE": 4096}[name])
    assert available_memory_bytes(missing) == 4096000

    def unsupported(name):
        raise ValueError(name)

    monkeypatch.setattr("os.sysconf", unsupported)
    assert available_memory_bytes(missing) is None
    missing.write_text(MEMINFO)
    assert available_memory_bytes(missing) == 21076228 * 1024


def test_available_memory_here_is_positive():
    available = available_memory_bytes()
    assert available is None or available > 0


def test_the_peak_count_is_the_acquisition_phase_when_it_is_larger():
    assert peak_particle_count(filter_spec(5000, 50000)) == ("filter.n_particles_acquisition", 50000)
    assert peak_particle_count(filter_spec(80000, 50000)) == ("filter.n_particles", 80000)
    assert filter_memory_bytes(1000) == 1000 * FILTER_BYTES_PER_PARTICLE


def test_a_billion_particles_is_one_line_with_the_numbers():
    with pytest.raises(MissionError) as info:
        check_filter_memory(filter_spec(1_000_000_000), int(20.1 * GIB), "m.toml")
    message = str(info.value)
    assert message == ("m.toml: filter.n_particles = 1000000000 needs about 373 GiB for the filter "
                       f"({FILTER_BYTES_PER_PARTICLE} B per particle); this machine has 20.1 GiB available")


def test_what_fits_passes_and_unknown_memory_is_not_checked():
    check_filter_memory(filter_spec(5000, 50000), 1 * GIB)
    check_filter_memory(filter_spec(1_000_000_000), None)
    with pytest.raises(MissionError, match="filter.n_particles_acquisition = 50000 needs about 0.0186 GiB"):
        check_filter_memory(filter_spec(5000, 50000), 10 * 2**20)


def test_the_default_missions_fit_in_a_gigabyte():
    for name in ("detour", "jacksboro"):
        spec = load_mission(name).filter
        needed = filter_memory_bytes(peak_particle_count(spec)[1])
        assert 0 < needed < 1 * GIB, name
        assert check_filter_memory(spec, 1 * GIB) is None
        with pytest.raises(MissionError, match="needs about"):  # and the check does bite just below the need
            check_filter_memory(spec, needed - 1)
