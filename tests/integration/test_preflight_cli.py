"""Checked before flight: every bad input below is one ERROR line, no traceback, exit status 2, and nothing flies.

Real ``dualnav-sim`` and ``dualnav-companion`` processes; each fails within seconds (before the companion is
spawned or the link opened), so these are cheap.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from test_sitl_flight import free_udp_port, mission_file, run_sim


def run_companion(*args, timeout=60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dualnav.companion.cli", *map(str, args)], capture_output=True,
                           text=True,
                          timeout=timeout)


def assert_one_line_exit_2(proc: subprocess.CompletedProcess, expected: str) -> str:
    errors = [line for line in proc.stderr.splitlines() if "ERROR" in line]
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert len(errors) == 1 and expected in errors[0], proc.stderr[-3000:]
    return errors[0]


BILLION = {"n_particles = 5000": "n_particles = 1000000000"}


@pytest.mark.parametrize("options, expected", [
    (["--set", "start.position_ned_m=[1170.0, 3770.0, -100.0]"],
     "start.position_ned_m = [1170, 3770, -100] is 200.0 m below the terrain (elevation 300.0 m there"),
    (["--set", "start.position_ned_m=[-500.0, 3770.0, -600.0]"],
     "start.position_ned_m = [-500, 3770, -600] is off the map (detour covers north 0..8000 m, east 0..8000 m)"),
    (["--set", "target.position_ned_m=[1400000.0, 4000.0, -600.0]"], "target.position_ned_m = [1.4e+06, 4000, -600] "
                                                                      "is off the map"),
    (["--set", "start.sample_from_prior=true", "--set", "prior.position_ned_m=[9000.0, 4000.0, -600.0]"],
     "prior.position_ned_m (the start's mean, start.sample_from_prior = true) = [9000, 4000, -600] is off the map"),
    (["--port", "99999"], "--port 99999: port 99999 is not in 0..65535"),
    (["--gcs", "udpout:127.0.0.1:99999"], "--gcs udpout:127.0.0.1:99999: port 99999 is not in 1..65535"),
    (["--gcs", "udpout:no such host:14550"], "'no such host' is not a host name or IPv4 address"),
    (["--gcs", "tcp:127.0.0.1:5760"], "unknown kind of link 'tcp:'"),
])
def test_bad_flight_plans_and_link_options_are_one_line_and_nothing_flies(tmp_path, options, expected):
    out = tmp_path / "x"
    proc = run_sim("fly", "detour", "--out", out, "--no-plots", *options)
    assert_one_line_exit_2(proc, expected)
    assert not (out / "summary.json").exists() and not (out / "truth.csv").exists()


def test_a_billion_particles_is_refused_before_the_companion_is_spawned(tmp_path):
    out = tmp_path / "x"
    proc = run_sim("fly", mission_file(tmp_path, **BILLION), "--out", out, "--no-plots")
    line = assert_one_line_exit_2(proc, "filter.n_particles = 1000000000 needs about 373 GiB for the filter")
    assert "GiB available" in line
    assert not (out / "companion.stderr").exists()


def test_an_output_folder_that_is_a_file_is_one_line(tmp_path):
    (tmp_path / "out").write_text("not a folder")
    assert_one_line_exit_2(run_sim("fly", "detour", "--out", tmp_path / "out", "--no-plots"),
                           f"--out {tmp_path / 'out'}: is a file, not a folder")
    assert_one_line_exit_2(run_sim("fly", "detour", "--out", tmp_path / "out" / "sub", "--no-plots"),
                           "cannot create the folder")


@pytest.mark.parametrize("what", ["map", "signing key"])
def test_a_directory_where_a_file_is_expected_says_so(tmp_path, what):
    folder = tmp_path / ("dem.npz" if what == "map" else "key")
    folder.mkdir()
    if what == "map":
        mission = mission_file(tmp_path, **{'name = "detour"\n\n[start]': f'file = "{folder}"\n\n[start]'})
        proc = run_sim("fly", mission, "--out", tmp_path / "x", "--no-plots")
    else:
        proc = run_sim("fly", "detour", "--out", tmp_path / "x", "--no-plots", "--signing-key-file", folder)
    assert_one_line_exit_2(proc, f"{folder}: is a directory, not a {what} file")


def test_a_mission_file_that_is_a_directory_says_so(tmp_path):
    assert_one_line_exit_2(run_sim("fly", tmp_path, "--out", tmp_path / "x"), "is a directory, not a mission file")


@pytest.mark.parametrize("options, expected", [
    (["--connect", "udpout:127.0.0.1:99999"], "--connect udpout:127.0.0.1:99999: port 99999 is not in 1..65535"),
    (["--connect", "udpout:127.0.0.1"], "expected udpout:HOST:PORT"),
    (["--connect", "/dev/ttyNOPE9,57600"], "--connect /dev/ttyNOPE9,57600: no such serial device /dev/ttyNOPE9"),
    (["--connect", "/dev/ttyS0:57600"], "give the baud rate after a comma, /dev/ttyS0,57600"),
])
def test_bad_companion_connections_are_one_line(options, expected):
    assert_one_line_exit_2(run_companion("--mission", "detour", *options), expected)


def test_the_companion_refuses_a_billion_particles_before_it_allocates(tmp_path):
    proc = run_companion("--mission", mission_file(tmp_path, **BILLION), "--connect",
                         f"udpout:127.0.0.1:{free_udp_port()}", "--log-dir", tmp_path / "logs")
    assert_one_line_exit_2(proc, "filter.n_particles = 1000000000 needs about 373 GiB for the filter")
    assert "needs about 373 GiB" in (tmp_path / "logs" / "companion.log").read_text()  # the log keeps it


def test_the_companion_log_dir_that_is_a_file_is_one_line(tmp_path):
    (tmp_path / "logs").write_text("x")
    proc = run_companion("--mission", "detour", "--connect", "udpout:127.0.0.1:14600", "--log-dir", tmp_path / "logs")
    assert_one_line_exit_2(proc, "--log-dir")


def test_a_campaign_with_its_target_off_the_map_flies_nothing(tmp_path):
    out = tmp_path / "campaign"
    proc = subprocess.run([sys.executable, "-m", "dualnav.campaign.cli", "detour", "--runs", "1", "--policies", "alpha",
                           "--out", str(out), "--set", "target.position_ned_m=[1400000.0, 4000.0, -600.0]"],
                          capture_output=True, text=True, timeout=120)
    assert_one_line_exit_2(proc, "target.position_ned_m = [1.4e+06, 4000, -600] is off the map")
    assert not out.exists()
