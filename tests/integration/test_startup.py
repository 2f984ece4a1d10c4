"""Start-up on full-size maps and what the sim says while it waits: real ``dualnav-sim fly`` subprocesses over
UDP on 127.0.0.1."""

from __future__ import annotations

import json
import os
import threading

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from test_sitl_flight import free_udp_port, mission_file, run_sim  # noqa: E402


@pytest.mark.parametrize("size, spacing, rss_limit_mb", [
    (1201, 90.0, 1000.0),  # an SRTM-3 tile: 108 km square
    (3601, 30.0, 2500.0),  # an SRTM-1 tile: 108 km square at 30 m (17 s here, a 104 MB file)
])
def test_a_full_size_map_starts_within_the_connect_timeout_and_flies(tmp_path, size, spacing, rss_limit_mb):
    from dualnav.terrain import synthetic_map

    map_file = tmp_path / f"synthetic-{size}.npz"
    synthetic_map(np.random.default_rng(size), size_m=(size - 1) * spacing, spacing_m=spacing,
                  correlation_length_m=400.0).save_npz(map_file)
    mission = mission_file(tmp_path, map_file=map_file, **{"connect_timeout_s = 60.0": "connect_timeout_s = 30.0"})
    out = tmp_path / "flight"
    proc = run_sim("fly", mission, "--policy", "fisher-drift", "--time-limit", "8", "--out", out, "--no-plots")
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["end_reason"] == "time_limit" and summary["control_steps"] >= 8
    assert summary["fallbacks"] == 0
    assert summary["peak_rss_mb"]["companion"] < rss_limit_mb and summary["peak_rss_mb"]["sim"] < rss_limit_mb
    assert f"companion: building fisher-drift for a {size}x{size} map" in proc.stderr
    assert "companion ready after" in proc.stderr  # within the mission's 30 s connect timeout, or it fails


def fake_booting_companion(port: int, stop: threading.Event, text: str) -> None:
    """Heart-beats MAV_STATE_BOOT and repeats ``text``, never becoming ready (a companion stuck building)."""
    link = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=191)
    mav = mavutil.mavlink
    while not stop.is_set():
        link.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_BOOT)
        link.mav.statustext_send(mav.MAV_SEVERITY_INFO, text.encode())
        stop.wait(0.3)
    link.close()


def test_a_companion_still_building_at_the_timeout_is_named_with_what_it_said(tmp_path):
    mission = mission_file(tmp_path, **{"connect_timeout_s = 60.0": "connect_timeout_s = 3.0"})
    port = free_udp_port()
    stop = threading.Event()
    companion = threading.Thread(target=fake_booting_companion,
                                 args=(port, stop, "building fisher-drift for a 3601x3601 map"))
    companion.start()
    try:
        proc = run_sim("fly", mission, "--out", tmp_path / "stuck", "--external-companion", "--port", port,
                       "--no-plots", timeout=60)
    finally:
        stop.set()
        companion.join()
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1, proc.stderr[-2000:]
    assert "still starting up after 3 s (link.connect_timeout_s)" in errors[0]
    assert "'building fisher-drift for a 3601x3601 map'" in errors[0]
    assert "companion heard after" in proc.stderr and "starting up (MAV_STATE_BOOT)" in proc.stderr
