"""Fly a 3-waypoint mission from a Python script, as a ground station would.

    python examples/scripted_mission.py                  # the companion flies it (Offboard, leg by leg)
    python examples/scripted_mission.py --mode mission   # the autopilot flies it (Mission mode), then lands

The script starts a lockstep SITL flight of the built-in ``jacksboro`` mission with its GCS output sent
here (``dualnav-sim fly jacksboro --gcs udpout:127.0.0.1:PORT``), waits for the companion to take the
vehicle (Offboard), uploads three waypoints placed from the vehicle's home position (MISSION_COUNT /
MISSION_REQUEST_INT / MISSION_ITEM_INT / MISSION_ACK), and waits for each MISSION_ITEM_REACHED:

- ``--mode offboard`` (default): the companion downloads the new mission and flies it item by item with its
  dual controller, each waypoint a target with its own target set; the flight ends when it arrives at the
  last one, localised;
- ``--mode mission``: the script switches the vehicle to Mission; the autopilot flies the waypoints on the
  companion's position estimate; after the last one the script commands Land, and the flight ends on the
  ground.

Then it reads the flight's ``summary.json`` and prints what happened. Everything it uses is the
:class:`link.ground_station.GroundStation` API (pymavlink underneath), so the same script flies a real
PX4 by pointing ``GroundStation`` at it instead of starting the sim.
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

from dualnav.link.ground_station import GroundStation, GroundStationError
from dualnav.terrain import GeodeticOrigin
from dualnav.terrain.terrain_map import local_to_geodetic

log = logging.getLogger("scripted_mission")

#: The waypoints, metres north and east of home (the vehicle's first position estimate), at home's altitude.
LEGS_M = [(1000.0, 1000.0), (2500.0, 1500.0), (3500.0, 3000.0)]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mode", choices=("offboard", "mission"), default="offboard",
                        help="who flies the mission: the companion (offboard) or the autopilot (mission)")
    parser.add_argument("--out", type=Path, default=None, help="flight folder (default: a temporary one)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", datefmt="%H:%M:%S")
    out = args.out or Path(tempfile.mkdtemp(prefix="dualnav-scripted-"))
    port = free_udp_port()
    with GroundStation(f"udpin:127.0.0.1:{port}") as gcs:
        sim = subprocess.Popen([sys.executable, "-m", "dualnav.sim.cli", "fly", "jacksboro",
                                "--gcs", f"udpout:127.0.0.1:{port}", "--no-plots", "--out", str(out)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            gcs.wait_vehicle()
            gcs.wait_mode("Offboard")
            home = gcs.wait_for(lambda m: m.get_type() == "HOME_POSITION", 30, "HOME_POSITION")
            origin = GeodeticOrigin(home.latitude / 1e7, home.longitude / 1e7, home.altitude / 1000)
            items = []
            for north, east in LEGS_M:
                lat, lon = local_to_geodetic(north, east, origin)
                items.append(gcs.waypoint(float(lat), float(lon), 0.0, acceptance_m=30.0, relative_alt=True))
            gcs.upload_mission(items)
            log.info("mission of %d waypoints uploaded; the vehicle has %d", len(items), len(gcs.download_mission()))
            if args.mode == "mission":
                gcs.set_mode("Mission")
            for seq in range(len(items)):
                gcs.wait_item_reached(seq, timeout_s=600)
            if args.mode == "mission":
                gcs.set_mode("Land")
            _, stderr = sim.communicate(timeout=600)
        except GroundStationError as exc:
            log.error("%s", exc)
            sim.kill()
            sim.wait()
            return 1
        finally:
            if sim.poll() is None:
                sim.kill()
                sim.wait()
    if sim.returncode not in (0, 1):
        log.error("the flight failed (exit %s): %s", sim.returncode, stderr.strip().splitlines()[-1:])
        return 1
    summary = json.loads((out / "summary.json").read_text())
    log.info("flight over: %s after %.0f s; items reached at %s s; final error %.1f m; logs in %s",
             summary["end_reason"], summary["sim_time_s"],
             ", ".join(f"{r['t_s']:.0f}" for r in summary["mission_items_reached"]),
             summary["final_horizontal_error_m"], out)
    return 0 if len(summary["mission_items_reached"]) == len(LEGS_M) else 1


if __name__ == "__main__":
    sys.exit(main())
