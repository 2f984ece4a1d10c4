"""Missions over MAVLink in real flights (the sim and the companion as separate processes over UDP on
127.0.0.1): the scripted-mission example, a mission file's waypoints flown leg by leg, and a ground
station's new mission mid-flight obeyed."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
from test_sitl_flight import free_udp_port

from dualnav.link.ground_station import GroundStation
from dualnav.missions import dump_mission, load_mission
from dualnav.terrain import GeodeticOrigin
from dualnav.terrain.terrain_map import local_to_geodetic

ROOT = Path(__file__).resolve().parents[2]


def test_the_scripted_mission_example_runs(tmp_path):
    """``examples/scripted_mission.py`` as a user runs it: three MISSION_ITEM_REACHED, the flight ends at the last."""
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "scripted_mission.py"),
                           "--out", str(tmp_path / "f")],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((tmp_path / "f" / "summary.json").read_text())
    assert summary["end_reason"] == "target_set" and [r["seq"] for r in summary["mission_items_reached"]] == [0, 1, 2]
    times = [r["t_s"] for r in summary["mission_items_reached"]]
    assert times == sorted(times) and "flight over: target_set" in proc.stderr


def test_a_new_mission_mid_flight_is_obeyed(tmp_path):
    """A mission file with two waypoints; after the first is reached a ground station uploads a one-item mission
    elsewhere: the companion flies that (its leg switches), the vehicle reports it reached and the flight ends
    there, the old second waypoint never flown."""
    base = load_mission("jacksboro").with_overrides(filter__n_particles_acquisition=5000)  # the light filter
    text = dump_mission(base) + "".join(
        f"\n[[waypoints]]\nposition_ned_m = [{n}, {e}, -1150.0]\n" for n, e in ((7000.0, 6000.0), (9500.0, 8000.0)))
    path = tmp_path / "two-legs.toml"
    path.write_text(text)
    port = free_udp_port()
    out = tmp_path / "flight"
    with GroundStation(f"udpin:127.0.0.1:{port}") as gcs:
        sim = subprocess.Popen([sys.executable, "-m", "dualnav.sim.cli", "fly", str(path), "--gcs",
                                f"udpout:127.0.0.1:{port}",
                                "--no-plots", "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               text=True)
        try:
            gcs.wait_vehicle()
            gcs.wait_item_reached(0, timeout_s=300)
            home = gcs.wait_for(lambda m: m.get_type() == "HOME_POSITION", 30, "HOME_POSITION")
            origin = GeodeticOrigin(home.latitude / 1e7, home.longitude / 1e7, home.altitude / 1000)
            # 1.5 km east of the first waypoint, relative to home (home is the first estimate, near (6000, 5000))
            lat, lon = local_to_geodetic(7000.0 - home.x, 7500.0 - home.y, origin)
            gcs.upload_mission([gcs.waypoint(float(lat), float(lon), 0.0, relative_alt=True)])
            while sim.poll() is None:  # what the vehicle and the companion say, to the end
                gcs.receive(0.2)
            _, stderr = sim.communicate(timeout=60)
        finally:
            if sim.poll() is None:
                sim.kill()
                sim.wait()
    assert sim.returncode == 0, stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["end_reason"] == "target_set" and summary["mission_items"] == 1
    assert [r["seq"] for r in summary["mission_items_reached"]] == [0, 0]  # the file's item 0, then the new item 0
    companion = [text for component, text in gcs.texts if component == 191]
    legs = [[float(v) for v in re.search(r"at \(([-\d]+), ([-\d]+), ([-\d]+)\)", text).groups()]
            for text in companion if text.startswith("mission leg")]
    assert len(legs) == 3, companion
    np.testing.assert_allclose(np.array(legs)[:, :2], [[7000, 6000], [9500, 8000], [7000, 7500]], atol=5)
    rows = np.genfromtxt(out / "truth.csv", delimiter=",", names=True)
    final = np.array([rows["north_m"][-1], rows["east_m"][-1]])
    assert np.linalg.norm(final - [7000.0, 7500.0]) < 400  # where the new mission said (in its target set)
