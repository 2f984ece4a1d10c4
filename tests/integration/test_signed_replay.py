"""Signing across flights, with real processes: the recorded companion stream of flight A, replayed
into flight B (same key, a few seconds later), is refused whole, because both sides keep their signing
timestamps and the streams they accepted beside the key file (link.signing_state)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from test_sitl_flight import free_udp_port, read_tlog, run_sim  # noqa: E402

#: Short flights with a small filter (the same for A and B: lockstep flies them identically).
FLIGHT = ["jacksboro", "--time-limit", "20", "--no-plots", "--set", "filter.n_particles=5000"]
COMPANION_IDS = (1, 191)


def _udp_port_bound(port: int) -> bool:
    """Is something bound to 127.0.0.1:``port`` (UDP)? From /proc/net/udp, without sending anything."""
    wanted = f"0100007F:{port:04X}"
    with open("/proc/net/udp") as f:
        return any(line.split()[1] == wanted for line in f.readlines()[1:])


def _recorded_companion_packets(tlog: Path) -> list[tuple[str, bytes]]:
    """(type, raw packet) of every signed packet the companion sent, in order, from its ``companion.tlog``."""
    packets = []
    for m in read_tlog(tlog):
        raw = bytes(m.get_msgbuf())
        if (m.get_srcSystem(), m.get_srcComponent()) == COMPANION_IDS and raw[0] == 0xFD and raw[2] & 0x01:
            packets.append((m.get_type(), raw))
    return packets


def _replay(port: int, packets: list[tuple[str, bytes]], sent: Counter, deadline: float,
            gap_s: float = 0.002) -> None:
    """The attacker: as soon as the vehicle's port is bound, send every recorded packet once, in order,
    ``gap_s`` apart (so that the socket buffer never overflows), until done or ``deadline`` (monotonic)."""
    while not _udp_port_bound(port):
        if time.monotonic() > deadline:
            return
        time.sleep(0.002)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for kind, raw in packets:
            if time.monotonic() > deadline:
                return
            sock.sendto(raw, ("127.0.0.1", port))
            sent[kind] += 1
            time.sleep(gap_s)


def test_a_recorded_flight_replayed_into_the_next_flight_is_refused_whole(tmp_path):
    key_file = tmp_path / "link.key"
    key_file.write_text("0123456789abcdef" * 4 + "\n")
    out_a, out_b = tmp_path / "a", tmp_path / "b"
    proc = run_sim("fly", *FLIGHT, "--signing-key-file", key_file, "--out", out_a, "--port", free_udp_port())
    assert proc.returncode == 0, proc.stderr[-3000:]
    recorded = _recorded_companion_packets(out_a / "companion.tlog")
    assert len(recorded) > 300 and {"HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED"} <= {k for k, _ in recorded}

    port = free_udp_port()
    sent: Counter = Counter()
    attacker = threading.Thread(target=_replay, args=(port, recorded, sent, time.monotonic() + 30), daemon=True)
    attacker.start()
    proc = subprocess.run([sys.executable, "-m", "dualnav.sim.cli", "fly", *FLIGHT, "--signing-key-file", str(key_file),
                           "--out", str(out_b), "--port", str(port)], capture_output=True, text=True, timeout=120)
    attacker.join(35)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert sum(sent.values()) == len(recorded)  # all of it went out while B flew

    summary = json.loads((out_b / "summary.json").read_text())
    # Every replayed packet refused as a replay and counted, by type; nothing else refused.
    assert summary["signing"]["rejected"] == {f"replayed {kind}": n for kind, n in sorted(sent.items())}
    assert summary["signing"]["state_file_problems"] == 0
    assert summary["failsafes"] == 0 and summary["end_reason"] == "time_limit"
    assert summary["second_endpoint_refused"] == {}  # the attacker never became the bound companion
    # B flew exactly what an unattacked flight flies (A is one: same seed, lockstep), not A's old setpoints.
    assert (out_b / "truth.csv").read_bytes() == (out_a / "truth.csv").read_bytes()
