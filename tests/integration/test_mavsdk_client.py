"""MAVSDK, a client nobody here wrote, watches a real flight from the vehicle's GCS output.

The flight is a ``dualnav-sim fly`` subprocess in real time (the sim and the companion as separate
processes over UDP on 127.0.0.1); MAVSDK (the ``mavsdk`` package, its native library) connects to
``--gcs udpout:127.0.0.1:PORT`` as a ground station and reads what it would from a PX4: the flight
mode through Offboard → Hold (the companion is killed for good: setpoint loss, then companion lost) →
Land (``link.land_after_s`` shortened), the armed state, the position and velocity (the companion's
estimate, fed to the vehicle as ODOMETRY), the distance sensor and the health flags.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
from mavsdk.plugins.telemetry.telemetry import FlightMode, Telemetry



def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sample(telemetry: Telemetry) -> dict:
    pv = telemetry.position_velocity_ned()
    return {"mode": telemetry.flight_mode(), "armed": telemetry.armed(),
            "position": np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m]),
            "velocity": np.array([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s]),
            "distance": telemetry.distance_sensor(), "health": telemetry.health(), "t": time.monotonic()}


def test_mavsdk_reads_modes_arming_position_distance_and_health(tmp_path):
    port = free_udp_port()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    assert sdk.add_any_connection(f"udpin://127.0.0.1:{port}") == ConnectionResult.SUCCESS
    flight = subprocess.Popen(
        [sys.executable, "-m", "sim.cli", "fly", "detour", "--policy", "alpha", "--realtime", "1", "--time-limit", "60",
         "--gcs", f"udpout:127.0.0.1:{port}", "--kill-companion-at", "12", "--fault", "companion_restart=false",
         "--set", "link.land_after_s=8.0",
         "--no-plots", "--out", str(tmp_path / "flight")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        system = sdk.first_autopilot(30.0)
        assert system is not None, "MAVSDK found no autopilot on the GCS output"
        telemetry = Telemetry(system)
        samples = []
        deadline = time.monotonic() + 75.0
        while flight.poll() is None and time.monotonic() < deadline:
            samples.append(sample(telemetry))
            time.sleep(0.5)
        out, err = flight.communicate(timeout=60)
    finally:
        if flight.poll() is None:
            flight.kill()
    assert flight.returncode in (0, 1), err[-3000:]
    modes = [s["mode"] for s in samples]
    # The order of PX4's modes: Offboard while the companion flies, Hold after it is killed, then Land.
    seen = [m for i, m in enumerate(modes) if i == 0 or m != modes[i - 1]]
    assert [m for m in seen if m != FlightMode.UNKNOWN][:3] == [FlightMode.OFFBOARD, FlightMode.HOLD,
                                                                 FlightMode.LAND], seen
    # MAVSDK's state before its first messages is "disarmed, no position": look from a second on.
    settled = [s for s in samples if s["t"] >= samples[0]["t"] + 1.0]
    offboard = [s for s in settled if s["mode"] == FlightMode.OFFBOARD]
    assert len(offboard) >= 5 and all(s["armed"] for s in offboard)
    # Position: the companion's estimate, near the prior mean (1000, 4000) m at the start; a sensible velocity.
    first = offboard[0]
    assert np.all(np.isfinite(first["position"])) and np.linalg.norm(first["position"][:2] - [1000, 4000]) < 1500
    assert np.all(np.abs(first["velocity"]) < 50)
    assert any(s["health"].is_local_position_ok for s in offboard)
    # The radar altimeter as a downward distance sensor: about 300 m over the plateau at 600 m.
    distances = [s["distance"].current_distance_m for s in offboard]
    assert 200 < np.median(distances) < 400
    assert offboard[0]["distance"].orientation.pitch_deg == pytest.approx(270.0)
    assert 655 < offboard[0]["distance"].maximum_distance_m < 656
