"""A ground station takes the vehicle from the companion mid-flight and gives it back.

A real lockstep flight (``dualnav-sim fly`` spawning ``dualnav-companion``, separate processes over UDP on
127.0.0.1) with a pymavlink ground station on its GCS output. At 20 s of sim time the ground station
sends MAV_CMD_DO_SET_MODE Hold (as MAVSDK's ``action.hold()`` and MAVProxy's ``mode LOITER`` do), at 40 s
Offboard back. From the vehicle's logs (``flight.tlog`` stamps and ``truth.csv`` rows are sim time):

- the vehicle flies its Hold from the frame the command arrived in: the companion's setpoints are no
  longer in force (the echo of the acceleration in force is the brake, not the companion's setpoint);
- the companion notices within one control period: its ``mode`` diagnostic is ``standby`` (and it says
  so in a STATUSTEXT); no failsafe is raised, though the vehicle flies none of its setpoints;
- Offboard given back is granted at once (the companion kept its setpoint stream alive), the vehicle flies
  the companion's setpoints again, and the companion's policy runs again within one control period.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from dualnav.link.diagnostics import MODE_CODES  # noqa: E402
from dualnav.link.flight_modes import do_set_mode_params  # noqa: E402
from test_sitl_flight import free_udp_port, read_tlog  # noqa: E402

HOLD_AT_S, OFFBOARD_AT_S = 20.0, 40.0
CONTROL_PERIOD_S = 1.0  # the detour mission's


def test_a_ground_station_takes_control_and_gives_it_back(tmp_path):
    port = free_udp_port()
    out = tmp_path / "flight"
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                     dialect="common")
    sim = subprocess.Popen([sys.executable, "-m", "dualnav.sim.cli", "fly", "detour", "--policy", "alpha",
                            "--time-limit", "60", "--max-speed", "10",  # lockstep, as slow as a GCS may need
                            "--gcs", f"udpout:127.0.0.1:{port}", "--no-plots", "--out", str(out)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    acks = []
    try:
        sent = []
        deadline = time.monotonic() + 300
        while sim.poll() is None and time.monotonic() < deadline:
            msg = gcs.recv_match(blocking=True, timeout=0.5)
            if msg is None:
                continue
            if msg.get_type() == "COMMAND_ACK" and msg.get_srcComponent() == 1:
                acks.append((msg.command, msg.result))
            if msg.get_type() != "ALTITUDE":
                continue
            t_s = msg.time_usec / 1e6
            for at_s, mode in ((HOLD_AT_S, "Hold"), (OFFBOARD_AT_S, "Offboard")):
                if t_s >= at_s and mode not in sent:
                    gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                                              *do_set_mode_params(mode), 0, 0, 0, 0)
                    sent.append(mode)
        _, stderr = sim.communicate(timeout=120)
    finally:
        if sim.poll() is None:
            sim.kill()
        gcs.close()
    assert sim.returncode == 0, stderr[-3000:]
    assert acks.count((mavutil.mavlink.MAV_CMD_DO_SET_MODE, mavutil.mavlink.MAV_RESULT_ACCEPTED)) == 2, acks

    messages = read_tlog(out / "flight.tlog")
    texts = [(m._timestamp, m.text, m.get_srcComponent()) for m in messages if m.get_type() == "STATUSTEXT"]
    (t_hold,) = [t for t, text, c in texts if c == 1 and text == "mode Hold (asked by 255/190)"]
    (t_back,) = [t for t, text, c in texts if c == 1 and text == "mode Offboard (asked by 255/190)"]
    assert HOLD_AT_S <= t_hold < t_back and OFFBOARD_AT_S <= t_back
    companion_texts = [(t, text) for t, text, c in texts if c == 191]
    assert any(t_hold <= t <= t_hold + CONTROL_PERIOD_S and "control taken away" in text for t, text in companion_texts)
    assert any(t_back <= t <= t_back + CONTROL_PERIOD_S and "flies again" in text for t, text in companion_texts)

    # The companion's mode diagnostic, by its stamp: standby within one control period, and back.
    modes = [(m.time_boot_ms / 1000, m.value) for m in messages
             if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "mode" and m.get_srcComponent() == 191]
    standby = MODE_CODES["standby"]
    first_standby = min(t for t, v in modes if v == standby)
    assert t_hold <= first_standby <= t_hold + CONTROL_PERIOD_S
    assert all(v == standby for t, v in modes if first_standby <= t < t_back)
    first_flying_again = min(t for t, v in modes if t > first_standby and v != standby)
    assert t_back <= first_flying_again <= t_back + CONTROL_PERIOD_S
    assert all(v != standby for t, v in modes if t < first_standby or t >= first_flying_again)

    # The vehicle: Hold (4) from the first control tick after the command, Offboard (0) after it is given back.
    with open(out / "truth.csv") as fh:
        rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]
    mode_at = {round(r["t_s"], 3): int(r["autopilot_mode"]) for r in rows}
    assert all(m == 4 for t, m in mode_at.items() if t_hold <= t < t_back)
    assert all(m == 0 for t, m in mode_at.items() if 1.0 <= t < t_hold or t >= t_back)
    # What the vehicle flew in Hold is its own brake, not the companion's setpoints.
    setpoints = {m.time_boot_ms / 1000: np.array([m.afx, m.afy, m.afz]) for m in messages
                 if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.get_srcComponent() == 191}
    held = [r for r in rows if t_hold + CONTROL_PERIOD_S <= r["t_s"] < t_back]
    differs = [np.linalg.norm(np.array([r["un_m_s2"], r["ue_m_s2"], r["ud_m_s2"]]) - setpoints[round(r["t_s"], 3)])
               for r in held if round(r["t_s"], 3) in setpoints]
    assert len(differs) >= 10 and min(differs) > 1e-3
    speed = [np.linalg.norm([r["vn_m_s"], r["ve_m_s"]]) for r in held]
    assert speed[-1] < 0.5 * speed[0] + 0.3  # braking to a hold
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failsafes"] == 0
