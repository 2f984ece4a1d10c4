"""A ground station made of MAVSDK, run as its own process by ``test_mavsdk_client.py``.

    python tests/integration/mavsdk_watch.py PORT SECONDS OUT.json

Listens on ``udpin://127.0.0.1:PORT``, waits for an autopilot, samples MAVSDK's telemetry twice a
second for ``SECONDS`` (or until the autopilot has been silent for 5 s), writes the samples to
``OUT.json`` and leaves with ``os._exit`` (MAVSDK's native library is kept out of the test process:
its destructor, run by a later garbage collection there, aborted the interpreter).
"""

from __future__ import annotations

import json
import os
import sys
import time


def main() -> None:
    from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
    from mavsdk.plugins.telemetry.telemetry import Telemetry

    port, seconds, out = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    result = {"connection": str(sdk.add_any_connection(f"udpin://127.0.0.1:{port}") == ConnectionResult.SUCCESS),
              "samples": []}
    system = sdk.first_autopilot(30.0)
    result["found"] = system is not None
    if system is not None:
        telemetry = Telemetry(system)
        end = time.monotonic() + seconds
        while time.monotonic() < end and system.is_connected():
            pv = telemetry.position_velocity_ned()
            distance = telemetry.distance_sensor()
            health = telemetry.health()
            result["samples"].append({
                "t": time.monotonic(), "mode": telemetry.flight_mode().name, "armed": bool(telemetry.armed()),
                "position": [pv.position.north_m, pv.position.east_m, pv.position.down_m],
                "velocity": [pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s],
                "distance_m": distance.current_distance_m, "distance_max_m": distance.maximum_distance_m,
                "distance_pitch_deg": distance.orientation.pitch_deg,
                "local_position_ok": bool(health.is_local_position_ok)})
            time.sleep(0.5)
    with open(out, "w") as fh:
        json.dump(result, fh)
    sys.stdout.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
