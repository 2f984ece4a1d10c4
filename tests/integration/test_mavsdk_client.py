"""MAVSDK, a client nobody here wrote, watches and flies a real flight from the vehicle's GCS output.

The flight is a ``dualnav-sim fly`` subprocess in real time (the sim and the companion as separate
processes over UDP on 127.0.0.1); MAVSDK (the ``mavsdk`` package, its native library, in a process of
its own: ``mavsdk_watch.py``) listens on ``--gcs udpout:127.0.0.1:PORT`` as a ground station and reads
what it would from a PX4: the flight mode through Offboard → Hold (the companion is killed for good:
setpoint loss, then companion lost) → Land (``link.land_after_s`` shortened), the armed state, the
position and velocity (the companion's estimate, fed to the vehicle as ODOMETRY), the distance sensor
and the health flags.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from test_sitl_flight import free_udp_port

WATCHER = Path(__file__).with_name("mavsdk_watch.py")
PILOT = Path(__file__).with_name("mavsdk_pilot.py")


def test_mavsdk_reads_modes_arming_position_distance_and_health(tmp_path):
    port = free_udp_port()
    samples_path = tmp_path / "mavsdk.json"
    watcher = subprocess.Popen([sys.executable, str(WATCHER), str(port), "60", str(samples_path)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    flight = subprocess.run(
        [sys.executable, "-m", "dualnav.sim.cli", "fly", "detour", "--policy", "alpha", "--realtime", "2",
         "--time-limit", "40",
         "--gcs", f"udpout:127.0.0.1:{port}", "--kill-companion-at", "12", "--fault", "companion_restart=false",
         "--set", "link.land_after_s=8.0", "--no-plots", "--out", str(tmp_path / "flight")],
        capture_output=True, text=True, timeout=300)
    try:
        log, _ = watcher.communicate(timeout=60)
    finally:
        if watcher.poll() is None:
            watcher.kill()
    assert flight.returncode in (0, 1), flight.stderr[-3000:]
    assert watcher.returncode == 0, log[-3000:]
    result = json.loads(samples_path.read_text())
    assert result["found"], "MAVSDK found no autopilot on the GCS output"
    samples = result["samples"]
    modes = [s["mode"] for s in samples]
    # The order of PX4's modes: Offboard while the companion flies, Hold after it is killed, then Land (and
    # Hold before the companion asked for Offboard, if MAVSDK was listening by then).
    seen = [m for i, m in enumerate(modes) if (i == 0 or m != modes[i - 1]) and m != "UNKNOWN"]
    assert seen[-3:] == ["OFFBOARD", "HOLD", "LAND"] and seen[:-3] in ([], ["HOLD"]), seen
    # MAVSDK's state before its first messages is "disarmed, no position": look from a second on.
    settled = [s for s in samples if s["t"] >= samples[0]["t"] + 1.0]
    offboard = [s for s in settled if s["mode"] == "OFFBOARD"]
    assert len(offboard) >= 5 and all(s["armed"] for s in offboard)
    # Position: the companion's estimate (LOCAL_POSITION_NED once its first ODOMETRY is in), near the prior
    # mean (1000, 4000) m at the start; a sensible velocity.
    located = [s for s in offboard if np.all(np.isfinite(s["position"]))]
    assert len(located) >= 3, [s["position"] for s in offboard]
    first = located[0]
    assert np.linalg.norm(np.subtract(first["position"][:2], [1000, 4000])) < 1500
    assert np.all(np.abs(first["velocity"]) < 50)
    assert any(s["local_position_ok"] for s in offboard)
    # The radar altimeter as a downward distance sensor: about 300 m over the plateau at 600 m.
    assert 200 < np.median([s["distance_m"] for s in offboard if np.isfinite(s["distance_m"])]) < 400
    sensed = [s for s in offboard if np.isfinite(s["distance_m"]) and s["distance_m"] > 0]
    assert sensed and sensed[0]["distance_pitch_deg"] == 270.0 and 655 < sensed[0]["distance_max_m"] < 656


def test_mavsdk_arms_holds_flies_a_mission_returns_and_disarms(tmp_path):
    """MAVSDK's action, param and mission_raw plugins against a real flight: the modes in
    order, arm/disarm answered as PX4 would, a 3-waypoint mission uploaded, downloaded and flown with every
    MISSION_ITEM_REACHED, Return taking control from the companion (which says it stands by), and a disarm
    on the ground that ends the flight (6x real time)."""
    port = free_udp_port()
    out = tmp_path / "flight"
    pilot = subprocess.Popen([sys.executable, str(PILOT), str(port), str(tmp_path / "pilot.json")],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    flight = subprocess.run(
        [sys.executable, "-m", "dualnav.sim.cli", "fly", "detour", "--policy", "alpha", "--realtime", "6",
         "--time-limit", "500", "--gcs", f"udpout:127.0.0.1:{port}", "--set", "link.land_speed_m_s=10.0",
         # at 6x real time a 0.17 s stall of the companion is 1 s of sim time: this test is not about failsafes
         "--set", "link.setpoint_timeout_s=3.0", "--no-plots", "--out", str(out)],
        capture_output=True, text=True, timeout=400)
    try:
        log, _ = pilot.communicate(timeout=60)
    finally:
        if pilot.poll() is None:
            pilot.kill()
    assert flight.returncode in (0, 1), flight.stderr[-3000:]
    result = json.loads((tmp_path / "pilot.json").read_text())
    assert pilot.returncode == 0, (result, log[-3000:])
    steps = result["steps"]
    assert {k: v for k, v in steps.items() if k != "disarm in the air"} == dict.fromkeys(
        ["arm in the air", "hold", "upload mission", "download mission", "start mission", "set COM_DISARM_LAND",
         "return to launch", "disarm on the ground"], "ok")
    assert "COMMAND_DENIED" in steps["disarm in the air"]
    modes = [m for m in result["modes"] if m != "UNKNOWN"]
    # Hold after the mission's last item may be seen (MAVSDK samples at 10 Hz) before Return is asked for
    expected = ["OFFBOARD", "HOLD", "MISSION", "RETURN_TO_LAUNCH", "LAND"]
    assert modes[-5:] == expected or modes[-6:] == expected[:3] + ["HOLD"] + expected[3:], modes
    assert result["reached"] == [0, 1, 2]
    assert [row[0] for row in result["downloaded"]] == [0, 1, 2]
    assert result["armed_at_end"] is False
    companion_texts = [text for component, text in result["texts"] if component == 191]
    assert any("control taken away" in text for text in companion_texts)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["end_reason"] == "landed" and summary["failsafes"] == 0
    assert [r["seq"] for r in summary["mission_items_reached"]] == [0, 1, 2]
