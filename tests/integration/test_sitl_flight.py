"""End to end: the sim and the companion as separate OS processes over real UDP on 127.0.0.1.

Real JSBSim, real pymavlink, the real particle filter; nothing faked. Each flight is a
``dualnav-sim fly`` subprocess that spawns ``dualnav-companion`` (or, for the kill test, a companion
this test starts and kills itself).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

FLY_TIMEOUT_S = 600

#: jacksboro's filter with 5000 particles while acquiring instead of 50000 (about 15x faster): for the
#: flights that test the link, the autopilot or the processes, not the filter
LIGHT_FILTER = ("--set", "filter.n_particles_acquisition=5000")


def mission_file(tmp_path: Path, base: str = "detour", map_file=None, **replacements) -> Path:
    """Built-in mission ``base`` as ``tmp_path/mission.toml``, on ``map_file`` if given, with text
    ``replacements`` (each must occur)."""
    from dualnav.missions import dump_mission, load_mission

    text = dump_mission(load_mission(base))
    if map_file is not None:
        replacements[f'name = "{base}"\n\n[start]'] = f'file = "{map_file}"\n\n[start]'
    for old, new in replacements.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "mission.toml"
    path.write_text(text)
    return path


def run_sim(*args, timeout=FLY_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dualnav.sim.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def read_tlog(path: Path) -> list:
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    messages = []
    while (msg := conn.recv_msg()) is not None:
        if msg.get_type() != "BAD_DATA":
            messages.append(msg)
    conn.close()
    return messages


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def jacksboro_flight(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("jacksboro")
    proc = run_sim("fly", "jacksboro", "--out", out)  # the mission's own seed
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_jacksboro_flight_reaches_target_and_localises(jacksboro_flight):
    summary = json.loads((jacksboro_flight / "summary.json").read_text())
    mission = (jacksboro_flight / "mission.toml").read_text()
    assert "position_std_m = [300.0, 300.0" in mission
    assert summary["reached_target"] is True
    assert summary["crashed"] is False
    assert summary["final_horizontal_error_m"] < 30.0
    assert summary["failsafes"] == 0
    assert summary["lockstep_timeouts"] == 0
    for key in ("mission", "policy", "seed", "sim_time_s", "wall_time_s", "realtime_factor",
                "horizontal_rmse_m", "messages"):
        assert key in summary
    for name in ("trajectory.png", "errors.png", "truth.csv", "flight.tlog"):
        path = jacksboro_flight / name
        assert path.exists() and path.stat().st_size > 1000, name


def test_tlog_holds_the_contract(jacksboro_flight):
    messages = read_tlog(jacksboro_flight / "flight.tlog")
    kinds = {}
    for msg in messages:
        kinds.setdefault((msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type()), []).append(msg)
    assert (1, 1, "HEARTBEAT") in kinds
    assert (1, 191, "HEARTBEAT") in kinds
    hb = kinds[(1, 191, "HEARTBEAT")][0]
    assert hb.type == mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_INVALID
    assert len(kinds[(1, 1, "ALTITUDE")]) > 100
    assert len(kinds[(1, 1, "LOCAL_POSITION_NED")]) > 100  # the velocity reading
    assert len(kinds[(1, 191, "ODOMETRY")]) > 10
    setpoints = kinds[(1, 191, "SET_POSITION_TARGET_LOCAL_NED")]
    assert setpoints and all(m.type_mask == 3135 for m in setpoints)
    assert all(m.coordinate_frame == mavutil.mavlink.MAV_FRAME_LOCAL_NED for m in setpoints)
    accels = np.array([[m.afx, m.afy, m.afz] for m in setpoints])
    assert np.all(np.isfinite(accels)) and np.all(np.linalg.norm(accels, axis=1) <= 2.0 + 1e-6)
    assert (1, 1, "POSITION_TARGET_LOCAL_NED") in kinds
    # Timestamps are sim time: the last ALTITUDE is at the flight's end, not at a wall-clock date.
    summary = json.loads((jacksboro_flight / "summary.json").read_text())
    assert kinds[(1, 1, "ALTITUDE")][-1].time_usec / 1e6 == pytest.approx(summary["sim_time_s"], abs=0.2)


def test_stock_mavlogdump_reads_the_tlog(jacksboro_flight):
    proc = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types", "ODOMETRY",
                           str(jacksboro_flight / "flight.tlog")], capture_output=True, text=True, timeout=120)
    if proc.returncode != 0 and "No module named" in proc.stderr:
        pytest.skip("pymavlink.tools.mavlogdump not importable as a module in this install")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.count("ODOMETRY") > 10


def test_same_seed_same_truth(tmp_path):
    """Lockstep reproduces its truth log, also when paced (``--max-speed``: never faster than 15x) and with the
    filter on two threads (20 000 particles: two chunks, companion/kernel_threads.py)."""
    outs = []
    two_chunks = ("--set", "filter.n_particles_acquisition=20000")
    for name, options in (("a", two_chunks), ("b", (*two_chunks, "--max-speed", 15, "--set", "filter.threads=2"))):
        out = tmp_path / name
        proc = run_sim("fly", "jacksboro", "--out", out, "--seed", 4, "--time-limit", 30, "--no-plots", *options)
        assert proc.returncode == 0, proc.stderr[-3000:]
        outs.append((out / "truth.csv").read_bytes())
        assert (out / "estimates.csv").read_bytes() == (tmp_path / "a" / "estimates.csv").read_bytes()
    assert outs[0] == outs[1]
    assert "(filter on 2 threads)" in (tmp_path / "b" / "companion.log").read_text()
    paced = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert paced["realtime_factor"] <= 15.01  # the wall clock waited for every frame
    assert outs[0].count(b"\n") > 25
    other = tmp_path / "c"
    proc = run_sim("fly", "jacksboro", "--out", other, "--seed", 5, "--time-limit", 30, "--no-plots", *two_chunks)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (other / "truth.csv").read_bytes() != outs[0]


def test_companion_killed_mid_flight_triggers_failsafe(tmp_path):
    """Setpoint loss (brake within 1.1 s), then companion-heartbeat loss (hold, 5 s after its last
    heartbeat), then landing 60 s later: the flight ends on the ground."""
    port = free_udp_port()
    out = tmp_path / "killed"
    sim = subprocess.Popen([sys.executable, "-m", "dualnav.sim.cli", "fly", "jacksboro", "--out", str(out),
                            "--external-companion", "--port", str(port), "--time-limit", "1200", "--no-plots",
                            *LIGHT_FILTER],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not (out / "mission.toml").exists():
            assert time.monotonic() < deadline, "sim did not start"
            time.sleep(0.1)
        companion = subprocess.Popen([sys.executable, "-m", "dualnav.companion.cli", "--mission",
                                      str(out / "mission.toml"),
                                      "--connect", f"udpout:127.0.0.1:{port}"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        truth = out / "truth.csv"
        deadline = time.monotonic() + 120
        while not truth.exists() or truth.read_text().count("\n") < 40:
            assert time.monotonic() < deadline, "flight did not progress"
            assert sim.poll() is None, sim.communicate()[1][-3000:]
            time.sleep(0.05)
        companion.send_signal(signal.SIGKILL)
        companion.wait(10)
        _, stderr = sim.communicate(timeout=300)
    finally:
        if sim.poll() is None:
            sim.kill()
    assert sim.returncode == 0, stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failsafes"] == 1  # one failsafe episode, escalating
    assert summary["failsafe_modes"] == {"companion-lost hold": 1, "land": 1, "setpoint-loss hold": 1}
    assert summary["reached_target"] is False and summary["landed"] is True and summary["end_reason"] == "landed"
    messages = read_tlog(out / "flight.tlog")
    setpoint_times = [m._timestamp for m in messages if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    companion_beats = [m._timestamp for m in messages if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191]
    texts = [(m._timestamp, m.text) for m in messages if m.get_type() == "STATUSTEXT" and "FAILSAFE" in m.text]
    assert [t for _, t in texts][0].startswith("FAILSAFE: no setpoint")
    assert "no companion heartbeat" in texts[1][1] and "landing" in texts[2][1]
    # tlog stamps are sim time: the brake starts within 1.1 s of the last setpoint received ...
    assert 1.0 <= texts[0][0] - max(setpoint_times) <= 1.1 + 1e-6
    # ... the hold for the lost companion 5 s after its last heartbeat (checked every 0.1 s frame) ...
    assert 5.0 < texts[1][0] - max(companion_beats) <= 5.1 + 1e-6
    # ... and the landing 60 s after that.
    assert texts[2][0] - texts[1][0] == pytest.approx(60.0, abs=1e-6)
    heartbeats = [m for m in messages if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
    in_failsafe = [m for m in heartbeats if texts[0][0] < m._timestamp < texts[2][0]]
    assert in_failsafe and all(m.system_status == mavutil.mavlink.MAV_STATE_CRITICAL for m in in_failsafe)
    from dualnav.link.flight_modes import FLIGHT_MODES, flight_mode_name

    assert all(m.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4 for m in heartbeats)
    assert {flight_mode_name(m.custom_mode) for m in in_failsafe} == {"Hold"}  # both holds are PX4's Hold
    # The vehicle starts in Hold; the companion's DO_SET_MODE, sent with its second setpoint, makes it Offboard
    # one frame later.
    modes = [flight_mode_name(m.custom_mode) for m in heartbeats]
    assert modes[0] == "Hold" and modes[1] == "Offboard" and heartbeats[1]._timestamp == pytest.approx(0.1)
    acks = [m for m in messages if m.get_type() == "COMMAND_ACK" and m.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE]
    assert [m.result for m in acks] == [mavutil.mavlink.MAV_RESULT_ACCEPTED]
    assert heartbeats[-1].custom_mode == FLIGHT_MODES["Land"]
    assert not heartbeats[-1].base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # disarmed after landing
    landed_at = [m._timestamp for m in messages if m.get_type() == "STATUSTEXT" and m.text.startswith("LANDED")]
    disarmed_at = [m._timestamp for m in messages if m.get_type() == "STATUSTEXT" and m.text.startswith("disarmed")]
    assert disarmed_at[0] - landed_at[0] == pytest.approx(2.0)  # COM_DISARM_LAND
    assert heartbeats[-1].system_status == mavutil.mavlink.MAV_STATE_STANDBY
    rows = (out / "truth.csv").read_text().strip().splitlines()
    last = [float(v) for v in rows[-1].split(",")]
    assert last[-1] <= 1.0 and last[-2] == 3  # on the ground, in LAND
    # Horizontally held: the process noise moves the vehicle (|v| ~ Rayleigh, sigma ~0.21 m/s, over a 565 s
    # descent: > 0.5 m/s in 6 % of frames), so the hold is judged on where it went, not on the last speed.
    table = np.loadtxt(out / "truth.csv", delimiter=",", skiprows=1)
    landing = table[table[:, 10] == 3]
    drift_m = np.hypot(*(landing[:, 1:3] - landing[0, 1:3]).T)
    assert drift_m.max() < 25.0 and np.linalg.norm(landing[:, 4:6].mean(axis=0)) < 0.1
    assert np.linalg.norm(last[4:6]) < 1.2  # ~5.7 sigma


def test_default_mission_flies(tmp_path):
    """The README's fly command: no argument flies the built-in detour mission with fisher-drift, which
    localises on the relief beside the plateau before it arrives (alpha would arrive 300 m off)."""
    out = tmp_path / "default"
    proc = run_sim("fly", "--out", out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mission"] == "detour" and summary["policy"] == "fisher-drift"
    assert summary["reached_target"] is True and summary["crashed"] is False
    assert summary["localised_at_end"] is True and summary["final_filter_2sigma_m"] <= 50.0
    assert 0 < summary["time_to_localised_s"] < summary["time_to_target_s"] <= summary["sim_time_s"]
    assert summary["final_horizontal_error_m"] < 50.0
    assert sum(summary["fallback_causes"].values()) == summary["fallbacks"]
    assert (out / "trajectory.png").stat().st_size > 1000


def test_bad_mission_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[map]\nname = "detour"\n[start]\nposition_ned_m = [0.0, 0.0, -500.0]\n'
                   '[prior]\n[target]\n[plant]\nu_max_m_s2 = -3\n')
    proc = run_sim("fly", bad, "--out", tmp_path / "o", timeout=60)
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.strip().splitlines() if line]
    assert len(lines) == 1 and "plant.u_max_m_s2" in lines[0] and "Traceback" not in proc.stderr


def test_gcs_output_lets_a_ground_station_connect(tmp_path):
    """A pymavlink ground station on udpin sees the vehicle and the companion, and gets answers to
    PARAM_REQUEST_LIST and MISSION_REQUEST_LIST (what MAVProxy and QGroundControl ask on connect)."""
    port = free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                     dialect="common")
    sim = subprocess.Popen([sys.executable, "-m", "dualnav.sim.cli", "fly", "jacksboro", "--out", str(tmp_path / "g"),
                            "--gcs", f"udpout:127.0.0.1:{port}", "--time-limit", "120", "--no-plots", *LIGHT_FILTER],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seen: dict = {}
    try:
        deadline = time.monotonic() + 120
        asked = False
        wanted = {"PARAM_VALUE", "MISSION_COUNT", "TIMESYNC", "STATUSTEXT", "NAMED_VALUE_FLOAT"}
        def vehicle_heard():
            return any((src, comp) == (1, 1) for src, comp, _ in seen.get("HEARTBEAT", []))

        while time.monotonic() < deadline and not (wanted <= set(seen) and vehicle_heard()):
            msg = gcs.recv_match(blocking=True, timeout=1.0)
            if msg is None:
                continue
            seen.setdefault(msg.get_type(), []).append((msg.get_srcSystem(), msg.get_srcComponent(), msg))
            if msg.get_type() == "HEARTBEAT" and not asked:
                gcs.mav.param_request_list_send(1, 1)
                gcs.mav.mission_request_list_send(1, 1)
                gcs.mav.timesync_send(0, 123456789)
                # A setpoint from the ground station, not the companion: refused, reported, ignored.
                gcs.mav.set_position_target_local_ned_send(0, 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, 3135,
                                                           0, 0, 0, 0, 0, 0, 2.0, 0.0, 0.0, 0, 0)
                asked = True
    finally:
        _, stderr = sim.communicate(timeout=300)
        gcs.close()
    assert sim.returncode == 0, stderr[-3000:]
    sources = {(s, c) for s, c, _ in seen["HEARTBEAT"]}
    # The companion's heartbeat is not forwarded (as PX4 by default; pymavlink GCSs would take it for the
    # autopilot's), what it says is
    assert (1, 1) in sources and (1, 191) not in sources
    assert any(c == 191 for _, c, _ in seen.get("STATUSTEXT", []) + seen.get("NAMED_VALUE_FLOAT", []))
    params = {m.param_id for _, _, m in seen["PARAM_VALUE"]}
    assert {"FS_SP_TIMEOUT", "U_MAX", "DAMPING_C"} <= params
    assert seen["MISSION_COUNT"][0][2].count == 0
    assert "ALTITUDE" in seen
    assert any(m.ts1 == 123456789 and m.tc1 > 0 for s, c, m in seen["TIMESYNC"] if (s, c) == (1, 1))
    assert any("rejected setpoint" in m.text for _, _, m in seen["STATUSTEXT"])
    summary = json.loads((tmp_path / "g" / "summary.json").read_text())
    assert sum(summary["rejected_setpoints"].values()) == 1 and summary["failsafes"] == 0


def test_busy_port_is_one_line_and_exit_2(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        proc = run_sim("fly", "jacksboro", "--out", tmp_path / "o", "--port", port, timeout=120)
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.strip().splitlines() if line]
    assert len(lines) == 1 and f"127.0.0.1:{port}" in lines[0] and "Traceback" not in proc.stderr


@pytest.mark.parametrize("policy", ["lq", "fisher-drift", "fisher-distance"])
def test_mpc_policies_fly_in_the_loop(tmp_path, policy):
    out = tmp_path / policy
    proc = run_sim("fly", "jacksboro", "--policy", policy, "--out", out, "--time-limit", 40, "--no-plots",
                   *LIGHT_FILTER)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["policy"] == policy and summary["crashed"] is False
    assert summary["control_steps"] == 41
    assert summary["solve_time_ms"]["median"] > 0
    messages = read_tlog(out / "flight.tlog")
    modes = [m.value for m in messages if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "mode"]
    assert len(modes) == 41 and summary["fallbacks"] == sum(v == 3.0 for v in modes)
    assert sum(v == 2.0 for v in modes) >= 0.9 * len(modes)  # the MPC, not the fallback, flies


def test_invalid_drift_setting_is_named_by_the_sim(tmp_path):
    """λ below λ_min (0.233 at the defaults) is caught when the companion builds its policy."""
    mission = tmp_path / "m.toml"
    text = (Path(__file__).resolve().parents[2] / "missions" / "jacksboro.toml").read_text()
    text = text.replace('name = "alpha"', 'name = "fisher-drift"')
    mission.write_text(text + '\n[policy.fisher-drift]\ndrift_lambda = 0.1\n')
    proc = run_sim("fly", mission, "--out", tmp_path / "o", timeout=120)
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.strip().splitlines() if " ERROR " in line]
    assert len(lines) == 1 and "policy.fisher-drift.drift_lambda" in lines[0], proc.stderr[-2000:]
