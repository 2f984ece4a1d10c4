"""A flight over a serial link: the companion on a pseudo-terminal, a relay in the role of a telemetry radio.

``dualnav-sim fly --external-companion --port P`` listens on UDP 127.0.0.1:P; the relay here holds a pty pair
(``os.openpty``, raw mode: ``tty.setraw``, or the line discipline would translate CR/LF and eat control
bytes) and forwards the master side to and from UDP, one MAVLink packet per datagram towards the vehicle (as a
radio's ground end feeding a UDP bridge does); ``dualnav-companion --connect /dev/pts/N,57600`` opens the slave
with pyserial through pymavlink's ``mavserial``.
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import tty

from test_sitl_flight import free_udp_port

MAVLINK_V1_START, MAVLINK_V2_START = 0xFE, 0xFD


def split_mavlink_frames(buffer: bytearray) -> list[bytes]:
    """Remove and return the complete MAVLink 1/2 frames at the start of ``buffer`` (bytes before a start
    marker are dropped); an incomplete frame stays in the buffer."""
    frames = []
    while buffer:
        starts = [i for i in (buffer.find(MAVLINK_V2_START), buffer.find(MAVLINK_V1_START)) if i >= 0]
        if not starts:
            buffer.clear()
            break
        del buffer[:min(starts)]
        if len(buffer) < 3:
            break
        payload = buffer[1]
        if buffer[0] == MAVLINK_V2_START:
            size = 12 + payload + (13 if buffer[2] & 0x01 else 0)
        else:
            size = 8 + payload
        if len(buffer) < size:
            break
        frames.append(bytes(buffer[:size]))
        del buffer[:size]
    return frames


class PtyRadio(threading.Thread):
    """Relays a pty's master side to and from UDP 127.0.0.1:``port`` until stopped or ``max_s`` have passed."""

    def __init__(self, port: int, max_s: float):
        super().__init__(daemon=True)
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.device = os.ttyname(self.slave)
        self.vehicle = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.deadline = time.monotonic() + max_s
        self.stopping = threading.Event()
        self.to_vehicle = self.to_companion = 0

    def run(self) -> None:
        pending = bytearray()
        try:
            while not self.stopping.is_set() and time.monotonic() < self.deadline:
                readable, _, _ = select.select([self.master, self.sock], [], [], 0.1)
                if self.master in readable:
                    try:
                        pending += os.read(self.master, 65536)
                    except (BlockingIOError, OSError):
                        pass
                    for frame in split_mavlink_frames(pending):
                        self.sock.sendto(frame, self.vehicle)
                        self.to_vehicle += 1
                if self.sock in readable:
                    try:
                        datagram = self.sock.recv(65536)
                        os.write(self.master, datagram)
                        self.to_companion += 1
                    except (BlockingIOError, ConnectionRefusedError):
                        pass  # a full pty buffer drops the datagram, as a radio would
        finally:
            self.sock.close()

    def close(self) -> None:
        self.stopping.set()
        self.join(5)
        os.close(self.master)
        os.close(self.slave)


def test_split_mavlink_frames_keeps_partial_frames():
    from pymavlink.dialects.v20 import common as mavlink

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    frame = mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav)
    buffer = bytearray(b"\x00junk" + frame + frame[:5])
    assert split_mavlink_frames(buffer) == [frame] and bytes(buffer) == frame[:5]
    buffer += frame[5:]
    assert split_mavlink_frames(buffer) == [frame] and buffer == bytearray()


def test_a_flight_over_a_serial_link(tmp_path):
    port = free_udp_port()
    out = tmp_path / "serial"
    radio = PtyRadio(port, max_s=90.0)
    radio.start()
    sim = subprocess.Popen([sys.executable, "-m", "dualnav.sim.cli", "fly", "detour", "--external-companion", "--port",
                            str(port), "--time-limit", "20", "--no-plots", "--out", str(out)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    companion = None
    try:
        deadline = time.monotonic() + 30
        while not (out / "mission.toml").exists():
            assert time.monotonic() < deadline and sim.poll() is None, "sim did not start"
            time.sleep(0.1)
        companion = subprocess.Popen([sys.executable, "-m", "dualnav.companion.cli", "--mission",
                                      str(out / "mission.toml"),
                                      "--connect", f"{radio.device},57600", "--log-dir", str(out)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        _, sim_stderr = sim.communicate(timeout=80)
    finally:
        if sim.poll() is None:
            sim.kill()
        if companion is not None:
            if companion.poll() is None:
                companion.send_signal(signal.SIGTERM)
            companion_stderr = companion.communicate(timeout=20)[1]
        radio.close()
    assert sim.returncode == 0, sim_stderr[-3000:]
    assert companion.returncode == 0, companion_stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["control_steps"] > 10 and summary["failsafes"] == 0, summary
    assert radio.to_vehicle > 100 and radio.to_companion > 100
    assert f"link {radio.device},57600" in (out / "companion.log").read_text()
