"""One packet must never ground the vehicle: the attacks that once did, against real
processes (``python -m dualnav.sim.cli fly`` spawning the real companion, real JSBSim, UDP on 127.0.0.1) and a
hostile sender of our own (:mod:`hostile_sender`, bounded in packets and time).

Two flights. The first (lockstep, at most 10x real time) takes, in order: before the companion's first
packet, one setpoint stamped ``0xFFFFFFFF`` and one each of the setpoints the vehicle rejects (NaN, frame, mask,
addressee) from ids 1/191; mid-flight, from second endpoints, the ``0xFFFFFFFF`` setpoint again, a stale one, the
rejectable ones and a bare HEARTBEAT; one ALTITUDE stamped (2³² − 2) ms to the companion's own port;
then a stray second "companion" streaming setpoints and heartbeats for 3 s. The second flight (real
time, 2x) has the companion SIGSTOPped for 1.5 s: after SIGCONT it sends the backlog of setpoints,
stamped with measurement times up to 3 s old. Each test checks one attack on the flight it shares.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hostile_sender import HostileSender, TlogClock, udp_port_of
from test_sitl_flight import LIGHT_FILTER, free_udp_port, read_tlog

AHEAD = "stamped ahead of the vehicle's clock"
STALE = "stamped longer ago than FS_SP_TIMEOUT"
SETPOINT = "SET_POSITION_TARGET_LOCAL_NED"
STRAY_U = (1.2, -1.2, 0.0)  # the stray's acceleration: never flown
ATTACKED_TIME_LIMIT_S = 45
ATTACKED_MAX_SPEED = 10
STOPPED_TIME_LIMIT_S = 30


class SimProcess:
    """``python -m dualnav.sim.cli fly jacksboro ...`` with its log read as it comes (the companion's pid)."""

    def __init__(self, out: Path, port: int, *args):
        self.out = out
        self.proc = subprocess.Popen([sys.executable, "-m", "dualnav.sim.cli", "fly", "jacksboro", "--out", str(out),
                                      "--port", str(port), "--no-plots", *map(str, args)],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     text=True)
        self.lines: list[str] = []
        self.companion_pid: int | None = None
        self._started = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line)
            match = re.search(r"companion started \(pid (\d+)\)", line)
            if match and self.companion_pid is None:
                self.companion_pid = int(match.group(1))
                self._started.set()
        self._started.set()

    def wait_companion_started(self, timeout_s: float = 60) -> int:
        assert self._started.wait(timeout_s) and self.companion_pid is not None, "".join(self.lines)[-3000:]
        return self.companion_pid

    def wait_sim_time(self, clock: TlogClock, t_s: float, timeout_s: float = 60) -> float:
        deadline = time.monotonic() + timeout_s
        while clock.now_s() < t_s:
            assert self.proc.poll() is None and time.monotonic() < deadline, "".join(self.lines)[-3000:]
            time.sleep(0.02)
        return clock.t_s

    def finish(self, timeout_s: float = 120) -> dict:
        try:
            self.proc.wait(timeout_s)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
        self._reader.join(5)
        assert self.proc.returncode == 0, "".join(self.lines)[-3000:]
        return json.loads((self.out / "summary.json").read_text())


def _wait_udp_port(pid: int, timeout_s: float = 30) -> int:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return udp_port_of(pid)
        except LookupError:
            assert time.monotonic() < deadline, f"process {pid} opened no UDP socket"
            time.sleep(0.05)


def _first_wall_s(tlog: Path) -> float:
    return min(m._timestamp for m in read_tlog(tlog))


@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    """The lockstep flight under every attack but the SIGSTOP; what each sender sent."""
    out = tmp_path_factory.mktemp("attacked")
    port = free_udp_port()
    # Lockstep, paced: the attacks take ~2 s of wall time after t = 5 s, and an unpaced flight can be
    # over by then (it was, in CI at 091fb74); at 10x the 45 s flight lasts at least 4.5 s.
    sim = SimProcess(out, port, "--time-limit", ATTACKED_TIME_LIMIT_S, "--max-speed", ATTACKED_MAX_SPEED,
                     *LIGHT_FILTER)
    senders = {}
    started = time.monotonic()
    try:
        companion_pid = sim.wait_companion_started()
        # Before the companion's first packet: nothing is bound yet; the checks themselves must refuse.
        senders["pre_far_future"] = HostileSender(port, max_packets=1)
        senders["pre_far_future"].setpoint(0xFFFFFFFF, (1.0, 0.0, 0.0))
        senders["pre_rejectable"] = HostileSender(port, max_packets=4)
        pre_reasons = senders["pre_rejectable"].rejectable_setpoints(0)
        pre_sent_wall = time.time()
        clock = TlogClock(out / "flight.tlog")
        # Mid-flight, from second endpoints while the genuine companion is bound and alive.
        t_mid = sim.wait_sim_time(clock, 5.0)
        senders["mid_far_future"] = HostileSender(port, max_packets=1)
        senders["mid_far_future"].setpoint(0xFFFFFFFF, (1.0, 0.0, 0.0))
        mid = senders["mid_rejectable"] = HostileSender(port, max_packets=6)
        mid.setpoint(max(0, round(t_mid * 1000) - 5000))  # stale
        mid.rejectable_setpoints(round(t_mid * 1000))
        mid.heartbeat()
        # One ALTITUDE to the companion's own (ephemeral) port, with the vehicle's ids.
        altitude = senders["altitude"] = HostileSender(_wait_udp_port(companion_pid), 1, 1, max_packets=1)
        altitude.altitude(2**32 - 2, 500.0)
        altitude_at_s = clock.now_s()
        # A stray second companion: valid setpoints at 20 Hz (wall) stamped with the vehicle's clock (its tlog,
        # or what the vehicle sends it, if it ever does), a heartbeat before every tenth, 1.5 s in all.
        stray = senders["stray"] = HostileSender(port, max_packets=33, deadline_s=10)
        for i in range(30):
            if i % 10 == 0:
                stray.heartbeat()
            stray.setpoint(round(clock.now_s() * 1000), STRAY_U)
            time.sleep(0.05)
        stray_end_s = clock.now_s()
        time.sleep(0.3)
        heard = {name: s.heard() for name, s in senders.items() if name != "altitude"}
        summary = sim.finish()
    finally:
        for s in senders.values():
            s.close()
        if sim.proc.poll() is None:
            sim.proc.kill()
    assert stray_end_s < ATTACKED_TIME_LIMIT_S - 1, "the flight ended before the attacks did"
    return {"out": out, "summary": summary, "senders": senders, "pre_reasons": pre_reasons, "heard": heard,
            "pre_sent_wall": pre_sent_wall, "altitude_at_s": altitude_at_s, "mid_at_s": t_mid,
            "wall_s": time.monotonic() - started}


def _genuine_control(summary: dict, time_limit_s: float) -> None:
    """The genuine companion kept control all flight: no failsafe, a control step every second."""
    assert summary["end_reason"] == "time_limit" and summary["failsafes"] == 0, summary["events"]
    assert summary["control_steps"] == time_limit_s + 1
    assert summary["lockstep_timeouts"] == 0
    assert not any(e["text"].startswith("companion endpoint now") for e in summary["events"])


def test_a_far_future_setpoint_is_refused_and_never_raises_the_bar(attacked):
    """Attack 1: one setpoint stamped 0xFFFFFFFF once held the vehicle for the rest of the flight."""
    summary, senders = attacked["summary"], attacked["senders"]
    assert attacked["pre_sent_wall"] < _first_wall_s(attacked["out"] / "companion.tlog")  # nothing bound yet
    assert summary["rejected_setpoints"].get(AHEAD) == senders["pre_far_future"].sent[SETPOINT] == 1
    by_sender = summary["second_endpoint_refused_by_sender"]
    assert by_sender[senders["mid_far_future"].address] == {SETPOINT: 1}
    assert "older than the setpoint in force" not in summary["rejected_setpoints"]
    _genuine_control(summary, ATTACKED_TIME_LIMIT_S)
    rows = np.loadtxt(attacked["out"] / "truth.csv", delimiter=",", skiprows=1)
    assert np.all(rows[rows[:, 0] >= 3.0, 10] == 0)  # Offboard from 3 s to the end
    assert not np.any(np.all(np.isclose(rows[:, 7:10], [1.0, 0.0, 0.0], atol=1e-4), axis=1))
    assert attacked["heard"]["pre_far_future"] == attacked["heard"]["mid_far_future"] == 0


def test_rejected_packets_and_heartbeats_never_make_their_sender_the_peer(attacked):
    """Attack 2: any packet from 1/191, even a rejected one or a bare HEARTBEAT, made its sender the peer."""
    summary, senders = attacked["summary"], attacked["senders"]
    rejected = summary["rejected_setpoints"]
    for reason in attacked["pre_reasons"]:
        assert rejected.get(reason) == 1, rejected  # refused by the checks, and bound nothing
    assert sum(rejected.values()) == senders["pre_far_future"].sent[SETPOINT] + senders["pre_rejectable"].sent[SETPOINT]
    mid = senders["mid_rejectable"]
    assert mid.sent == {SETPOINT: 5, "HEARTBEAT": 1}
    assert summary["second_endpoint_refused_by_sender"][mid.address] == dict(mid.sent)
    assert attacked["heard"]["pre_rejectable"] == attacked["heard"]["mid_rejectable"] == 0  # no telemetry to them
    _genuine_control(summary, ATTACKED_TIME_LIMIT_S)


def test_a_stray_second_companion_is_refused_and_never_flown(attacked):
    """Attack 3: a stray second companion on the same port made the peer flip every second."""
    summary, stray = attacked["summary"], attacked["senders"]["stray"]
    assert stray.sent == {SETPOINT: 30, "HEARTBEAT": 3}
    assert summary["second_endpoint_refused_by_sender"][stray.address] == dict(stray.sent)
    senders = attacked["senders"]
    total = sum((senders[name].sent for name in ("mid_far_future", "mid_rejectable", "stray")),
                start=type(stray.sent)())
    assert summary["second_endpoint_refused"] == dict(total)
    assert attacked["heard"]["stray"] == 0
    _genuine_control(summary, ATTACKED_TIME_LIMIT_S)
    rows = np.loadtxt(attacked["out"] / "truth.csv", delimiter=",", skiprows=1)
    assert not np.any(np.all(np.isclose(rows[:, 7:10], STRAY_U, atol=1e-4), axis=1))


def test_a_far_future_reading_to_the_companion_is_held(attacked):
    """Attack 4: one ALTITUDE stamped (2³² − 2) ms made every genuine reading after it stale."""
    summary = attacked["summary"]
    assert attacked["senders"]["altitude"].sent == {"ALTITUDE": 1}
    assert summary["companion_counts"] == {"rejected_readings": 0, "held_readings": 1, "stale_measurements": 0,
                                           "bad_packets": 0}
    _genuine_control(summary, ATTACKED_TIME_LIMIT_S)
    log_text = (attacked["out"] / "companion.log").read_text()
    assert "0 stale, 0 no-measurement, 0 refused, 1 held as clock jumps (0 confirmed)" in log_text
    # The companion answered every reading after it: a setpoint for each measurement time to the end.
    stamps = sorted({m.time_boot_ms for m in read_tlog(attacked["out"] / "flight.tlog")
                     if m.get_type() == SETPOINT and m.get_srcComponent() == 191 and m.time_boot_ms < 2**31})
    after = [s for s in stamps if s > attacked["altitude_at_s"] * 1000]
    assert after and after[-1] == ATTACKED_TIME_LIMIT_S * 1000 and np.all(np.diff(after) == 100)


def test_after_sigstop_the_backlog_of_old_setpoints_is_refused_and_the_flight_recovers(tmp_path):
    """Attack 5: after SIGCONT a stopped companion sent setpoints stamped up to seconds ago, all accepted.

    In real time (2x), so that the vehicle's clock runs on while the companion is stopped, as on a real
    vehicle: its readings queue in the companion's socket, and after SIGCONT it answers each, stamped with
    its measurement time. (In lockstep a stop shorter than ``link.lockstep_timeout_s`` only pauses the sim;
    a longer one lets the sim fly on at full speed into the companion-lost hold, the same burst but staler.)
    """
    out = tmp_path / "stopped"
    sim = SimProcess(out, free_udp_port(), "--time-limit", STOPPED_TIME_LIMIT_S, "--realtime", 2,
                     *LIGHT_FILTER)
    started = time.monotonic()
    pid = sim.wait_companion_started()
    clock = TlogClock(out / "flight.tlog")
    try:
        stopped_at_s = sim.wait_sim_time(clock, 10.0)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(1.5)
        os.kill(pid, signal.SIGCONT)
        continued_at_s = clock.now_s()
    finally:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
    summary = sim.finish()
    wall_s = time.monotonic() - started
    setpoints = [(round(m._timestamp * 1000), m.time_boot_ms) for m in read_tlog(out / "flight.tlog")
                 if m.get_type() == SETPOINT and m.get_srcComponent() == 191]
    ages = np.array([now - stamp for now, stamp in setpoints])
    too_old = int(np.sum(ages > 1000))  # FS_SP_TIMEOUT = 1 s: the vehicle's acceptance window
    assert too_old >= 5 and ages.max() > 2000  # the burst happened, with setpoints from before the stop
    assert summary["rejected_setpoints"] == {STALE: too_old}  # every one of them refused, nothing else
    assert not np.any(ages < -100)
    # The stop is a real setpoint loss (one failsafe, braking), and the flight recovers after it.
    assert summary["failsafes"] == 1 and summary["failsafe_modes"] == {"setpoint-loss hold": 1}, summary["events"]
    texts = [(e["t_s"], e["text"]) for e in summary["events"]]
    assert [t for t, text in texts if text.startswith("FAILSAFE")] and all(
        stopped_at_s - 1 < t < continued_at_s + 1 for t, text in texts if text.startswith("FAILSAFE"))
    restored = [t for t, text in texts if text.startswith("link restored")]
    assert len(restored) == 1 and restored[0] < continued_at_s + 2
    assert summary["end_reason"] == "time_limit" and summary["second_endpoint_refused"] == {}
    rows = np.loadtxt(out / "truth.csv", delimiter=",", skiprows=1)
    assert np.all(rows[rows[:, 0] > restored[0] + 0.5, 10] == 0)  # Offboard again to the end
    modes = [t for t, name, _ in _diagnostics(out) if name == "mode"]
    assert max(modes) >= STOPPED_TIME_LIMIT_S - 1 and summary["control_steps"] >= STOPPED_TIME_LIMIT_S - 2
    print(f"SIGSTOP flight: {wall_s:.1f} s wall, {too_old} refused, oldest {ages.max()} ms, summary "
          f"control_steps {summary['control_steps']}")


def _diagnostics(out: Path) -> list:
    rows = []
    for line in (out / "diagnostics.csv").read_text().splitlines()[1:]:
        t, name, value = line.split(",")
        rows.append((float(t), name, float(value)))
    return rows


def test_one_packet_before_the_companion_locks_it_out_only_for_fs_hb_timeout(tmp_path):
    """Found while writing these: one valid setpoint (or a BOOT heartbeat) with the companion's ids before
    the genuine companion's first packet binds its sender (first come, by design: authenticating is the
    signed link's job), and because the sim clock stands still until the flight starts, that endpoint
    used to stay "alive" for ever: the genuine companion was refused and the flight never started (no
    companion heartbeat within link.connect_timeout_s, exit 2). Now silence is timed in wall time too:
    the genuine companion binds after FS_HB_TIMEOUT (5 s) and flies the whole flight."""
    out = tmp_path / "early"
    port = free_udp_port()
    sim = SimProcess(out, port, "--time-limit", 20, *LIGHT_FILTER)
    companion_pid = sim.wait_companion_started()
    early = HostileSender(port, max_packets=1)
    try:
        early.setpoint(0)  # valid, stamped at the vehicle's clock (0): accepted, and it binds
        sent_wall = time.time()
        genuine = f"127.0.0.1:{_wait_udp_port(companion_pid)}"
        summary = sim.finish()
    finally:
        early.close()
    assert sent_wall < _first_wall_s(out / "companion.tlog")
    ready_s = [float(m.group(1)) for line in sim.lines if (m := re.search(r"companion ready after ([\d.]+) s", line))]
    assert len(ready_s) == 1 and 5.0 <= ready_s[0] < 15.0, ready_s
    changes = [e["text"] for e in summary["events"] if e["text"].startswith("companion endpoint now")]
    assert changes == [f"companion endpoint now {genuine} (was {early.address})"]
    assert list(summary["second_endpoint_refused_by_sender"]) == [genuine]  # the genuine one, while locked out
    assert summary["rejected_setpoints"] == {}
    assert summary["end_reason"] == "time_limit" and summary["failsafes"] == 0 and summary["control_steps"] == 21
