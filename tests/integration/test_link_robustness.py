"""The link under faults, with real processes: the sim and the companion over real UDP on 127.0.0.1
through the link-fault layer, MAVLink 2 signing against an attacker process, a companion killed and
restarted mid-flight. Real JSBSim, real pymavlink, the real filter."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from test_sitl_flight import LIGHT_FILTER, free_udp_port, mission_file, read_tlog, run_sim  # noqa: E402

LOSSY = ["--loss", 20, "--latency", 100, "--jitter", 50, "--fault", "duplicate_pct=5", "--fault", "reorder_pct=5",
         "--fault", "corrupt_pct=2", "--fault", "burst_loss_pct=3"]


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_lossy_link_flight_is_reproducible_and_counted(tmp_path):
    truths = []
    for name in ("a", "b"):
        out = tmp_path / name
        proc = run_sim("fly", "jacksboro", "--out", out, "--time-limit", 45, "--no-plots", *LOSSY, *LIGHT_FILTER)
        assert proc.returncode == 0, proc.stderr[-3000:]
        truths.append((out / "truth.csv").read_bytes())
    assert truths[0] == truths[1]  # lockstep with a seeded fault layer: the same truth
    summary = _summary(tmp_path / "a")
    faults = summary["link_faults"]
    for direction in ("to_companion", "to_vehicle"):
        counts = faults[direction]
        assert 0.17 < counts["loss_fraction"] < 0.30, counts  # 20 % + 3 % bursts
        for key in ("duplicated", "reordered", "corrupted", "delayed", "dropped_loss", "dropped_burst"):
            assert counts.get(key, 0) > 0, (direction, key, counts)
    assert summary["bad_packets"] > 0  # the corrupted packets, caught by the CRC
    assert summary["lockstep_timeouts"] == 0
    assert summary["control_steps"] > 25  # of 45 (some of the diagnostics are lost on the way)
    # The two sides' logs differ by what the link did: the companion heard fewer readings than were sent.
    sent = summary["messages"]["sent"]["ALTITUDE"]
    heard = sum(1 for m in read_tlog(tmp_path / "a" / "companion.tlog")
                if m.get_type() == "ALTITUDE" and m.get_srcComponent() == 1)
    assert 0.6 * sent < heard < 0.9 * sent


def test_outage_brakes_within_1_1_s_and_recovers(tmp_path):
    out = tmp_path / "outage"
    proc = run_sim("fly", "jacksboro", "--out", out, "--time-limit", 70, "--no-plots", "--outage", "30:5",
                   *LIGHT_FILTER)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = _summary(out)
    assert summary["failsafes"] == 1 and summary["end_reason"] == "time_limit"
    assert summary["link_faults"]["to_companion"]["dropped_outage"] > 100  # 5 s of readings, echoes, heartbeats
    messages = read_tlog(out / "flight.tlog")
    setpoints = [m._timestamp for m in messages if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    texts = [(m._timestamp, m.text) for m in messages if m.get_type() == "STATUSTEXT"]
    failsafe = [t for t, text in texts if text.startswith("FAILSAFE: no setpoint")]
    restored = [t for t, text in texts if text.startswith("link restored")]
    last_before = max(t for t in setpoints if t < 30.5)
    assert len(failsafe) == 1 and 1.0 <= failsafe[0] - last_before <= 1.1 + 1e-6
    assert len(restored) == 1 and 35.0 <= restored[0] < 37.0
    rows = np.loadtxt(out / "truth.csv", delimiter=",", skiprows=1)
    held = rows[(rows[:, 0] > failsafe[0]) & (rows[:, 0] < 35.0)]
    assert held.size and np.all(held[:, 10] >= 1)  # in a failsafe mode through the outage
    assert np.all(rows[rows[:, 0] > restored[0] + 1, 10] == 0)  # offboard again after it


def _attack(port: int, tlog: Path, stop: float) -> dict:
    """Send the vehicle unsigned, wrongly signed and replayed setpoints until ``stop`` (monotonic)."""
    counts = {"unsigned": 0, "bad signature": 0, "replayed": 0}
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    packets = []

    class Sink:
        def write(self, data):
            packets.append(bytes(data))

    unsigned = mavlink.MAVLink(Sink(), 1, 191)
    wrong = mavlink.MAVLink(Sink(), 1, 191)
    from dualnav.link.signing import setup_signing

    setup_signing(wrong, b"w" * 32)
    nan = float("nan")
    stamp = 10_000_000
    captured = None
    try:
        while time.monotonic() < stop:
            for mav, kind in ((unsigned, "unsigned"), (wrong, "bad signature")):
                mav.send(mav.set_position_target_local_ned_encode(stamp, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 3135,
                                                                  nan, nan, nan, nan, nan, nan, 1.5, -1.5, 0.0,
                                                                  nan, nan))
                sock.sendto(packets[-1], ("127.0.0.1", port))
                counts[kind] += 1
            stamp += 1
            if captured is None and tlog.exists():
                for m in read_tlog(tlog):
                    if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.get_srcComponent() == 191:
                        captured = bytes(m.get_msgbuf())
                        break
            if captured is not None:
                sock.sendto(captured, ("127.0.0.1", port))
                counts["replayed"] += 1
            time.sleep(0.05)
    finally:
        sock.close()
    return counts


def test_signed_link_refuses_unsigned_wrong_key_and_replayed_setpoints(tmp_path):
    passphrase = "a passphrase nobody should see"
    key_file = tmp_path / "link.key"
    key_file.write_text(passphrase + "\n")
    port = free_udp_port()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.2)
    out = tmp_path / "signed"
    sim = subprocess.Popen([sys.executable, "-m", "dualnav.sim.cli", "fly", "jacksboro", "--out", str(out), "--port",
                            str(port),
                            "--time-limit", "150", "--max-speed", "10",  # at least 15 s: the attack takes 4 s
                            "--no-plots", "--signing-key-file", str(key_file), *LIGHT_FILTER,
                            "--gcs", f"udpout:127.0.0.1:{gcs.getsockname()[1]}"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        tlog = out / "flight.tlog"
        while not tlog.exists() or tlog.stat().st_size < 20_000:  # flying (the tlog is flushed every 0.5 s)
            assert sim.poll() is None and time.monotonic() < deadline, sim.communicate()[1][-3000:]
            time.sleep(0.05)
        sent = _attack(port, tlog, time.monotonic() + 4.0)
        observer = mavlink.MAVLink(None)  # no key: can it watch the GCS output?
        watched = []
        for _ in range(20):
            try:
                watched += observer.parse_buffer(gcs.recv(65536)) or []
            except TimeoutError:
                pass
        _, stderr = sim.communicate(timeout=300)
    finally:
        gcs.close()
        if sim.poll() is None:
            sim.kill()
    assert sim.returncode == 0, stderr[-3000:]
    summary = _summary(out)
    rejected = summary["signing"]["rejected"]
    assert summary["signing"]["enabled"] is True
    assert rejected.get("unsigned SET_POSITION_TARGET_LOCAL_NED") == sent["unsigned"] > 20
    assert rejected.get("bad signature SET_POSITION_TARGET_LOCAL_NED") == sent["bad signature"] > 20
    assert sent["replayed"] > 5 and rejected.get("replayed SET_POSITION_TARGET_LOCAL_NED") == sent["replayed"]
    assert summary["rejected_setpoints"] == {}  # nothing forged got as far as the setpoint checks
    assert summary["end_reason"] == "time_limit" and summary["failsafes"] == 0 and summary["control_steps"] > 50
    rows = np.loadtxt(out / "truth.csv", delimiter=",", skiprows=1)
    assert not np.any(np.all(np.isclose(rows[:, 7:9], [1.5, -1.5], atol=1e-3), axis=1))  # never flew the forgery
    assert any(m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 for m in watched)
    assert any("signing: refused" in e["text"] for e in summary["events"])
    # The key never appears in what the flight wrote.
    from dualnav.link.signing import key_from_passphrase

    key = key_from_passphrase(passphrase)
    for path in out.iterdir():
        if path.is_file() and path.suffix in (".json", ".toml", ".log", ".stderr", ".csv"):
            text = path.read_text(errors="replace")
            assert passphrase not in text and key.hex() not in text, path.name
    assert "signing on" in (out / "companion.log").read_text()


def test_companion_killed_and_restarted_resumes_from_its_checkpoint(tmp_path):
    out = tmp_path / "restart"
    proc = run_sim("fly", "jacksboro", "--out", out, "--time-limit", 120, "--no-plots", "--kill-companion-at", 40,
                   *LIGHT_FILTER)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = _summary(out)
    assert summary["companion_killed_at_s"] == [40.0] and summary["companion_restarted_at_s"] == [43.0]
    assert summary["failsafes"] == 1 and summary["end_reason"] == "time_limit"
    log_text = (out / "companion.log").read_text()
    assert "checkpoint of t=39.0 s found" in log_text and "resumed from checkpoint: gap 4.0 s" in log_text
    assert summary["final_horizontal_error_m"] < 40.0
    assert any("link restored" in e["text"] for e in summary["events"])


def test_bad_signing_key_file_is_one_line_and_exit_2(tmp_path):
    empty = tmp_path / "empty.key"
    empty.write_text("")
    proc = run_sim("fly", "jacksboro", "--out", tmp_path / "x", "--signing-key-file", empty, "--no-plots")
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.strip().splitlines() if "ERROR" in line]
    assert len(lines) == 1 and "signing key file is empty" in lines[0] and "Traceback" not in proc.stderr


@pytest.mark.parametrize("option,expected", [(["--outage", "60"], "expected START:DURATION"),
                                             (["--fault", "loss_pct=200"], "must be in [0, 100]"),
                                             (["--fault", "nonsense"], "expected KEY=VALUE")])
def test_bad_fault_options_are_one_line_and_exit_2(tmp_path, option, expected):
    proc = run_sim("fly", "jacksboro", "--out", tmp_path / "x", "--no-plots", *option)
    assert proc.returncode == 2 and expected in proc.stderr and "Traceback" not in proc.stderr


def test_a_companion_that_never_connects_is_one_line_and_the_logs_are_readable(tmp_path):
    mission = mission_file(tmp_path, "jacksboro", **{"connect_timeout_s = 60.0": "connect_timeout_s = 2.0"})
    out = tmp_path / "lonely"
    proc = run_sim("fly", mission, "--out", out, "--external-companion", "--no-plots")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and "no companion heartbeat" in errors[0] and "within 2 s" in errors[0]
    assert (out / "truth.csv").read_text().startswith("t_s,")  # flushed, with its header
    assert read_tlog(out / "flight.tlog") == []  # a valid (empty) log


def test_a_corrupt_map_file_is_one_line(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"this is not a map")
    mission = mission_file(tmp_path, "jacksboro", **{'name = "jacksboro"\n\n[start]': f'file = "{bad}"\n\n[start]'})
    proc = run_sim("fly", mission, "--out", tmp_path / "x", "--no-plots")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and "bad.npz" in errors[0]
