"""A hostile (or merely stray) MAVLink sender for the integration tests, on 127.0.0.1 only.

:class:`HostileSender` owns one UDP socket (its own source port, so the vehicle sees a second endpoint)
and pymavlink ``MAVLink`` objects writing into a sink; every packet is sent with a plain ``sendto`` and
counted by message type in :attr:`HostileSender.sent`. It is bounded: at most ``max_packets`` packets
and nothing after ``deadline_s`` (wall time from its creation); going over either is an AssertionError
in the test, never a flood. :meth:`HostileSender.heard` drains what came back to its socket (a vehicle
that took it for its companion would send it telemetry).

:func:`udp_port_of` finds a process's local UDP port from ``/proc`` (the companion's ``udpout`` socket
has an ephemeral one); :class:`TlogClock` follows a growing ``flight.tlog`` for the vehicle's sim time.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

__all__ = ["HostileSender", "udp_port_of", "TlogClock", "ACCEL_ONLY", "mavlink"]

ACCEL_ONLY = 3135  # the contract's type mask (acceleration only)
NAN = float("nan")


class _Sink:
    def __init__(self):
        self.packets: list[bytes] = []

    def write(self, data) -> None:
        self.packets.append(bytes(data))


class HostileSender:
    """Sends single MAVLink packets with chosen ids to ``127.0.0.1:port`` (module docstring)."""

    def __init__(self, port: int, system_id: int = 1, component_id: int = 191, max_packets: int = 100,
                 deadline_s: float = 60.0):
        self.port = int(port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.address = "{}:{}".format(*self.sock.getsockname())  # as summary.json names a sender
        self.sock.setblocking(False)
        self._sink = _Sink()
        self.mav = mavlink.MAVLink(self._sink, system_id, component_id)
        self.sent: Counter[str] = Counter()
        self.max_packets = int(max_packets)
        self._deadline = time.monotonic() + deadline_s
        self.heard_packets = 0

    def send(self, msg) -> None:
        assert sum(self.sent.values()) < self.max_packets, "hostile sender: packet budget exhausted"
        assert time.monotonic() < self._deadline, "hostile sender: past its deadline"
        self.mav.send(msg)
        self.sock.sendto(self._sink.packets.pop(), ("127.0.0.1", self.port))
        self.sent[msg.get_type()] += 1

    # ------------------------------------------------------------------ the packets

    def setpoint(self, stamp_ms: int, u=(0.0, 0.0, 0.0), frame: int = mavlink.MAV_FRAME_LOCAL_NED,
                 mask: int = ACCEL_ONLY, target: tuple[int, int] = (1, 1)) -> None:
        """SET_POSITION_TARGET_LOCAL_NED (acceleration ``u``); valid unless told otherwise."""
        self.send(self.mav.set_position_target_local_ned_encode(int(stamp_ms) & 0xFFFFFFFF, *target, frame, mask,
                                                                NAN, NAN, NAN, NAN, NAN, NAN, *map(float, u),
                                                                NAN, NAN))

    def heartbeat(self, state: int = mavlink.MAV_STATE_ACTIVE) -> None:
        """A companion's HEARTBEAT (onboard controller)."""
        self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                            0, 0, state))

    def altitude(self, stamp_ms: int, clearance_m: float) -> None:
        """A vehicle's ALTITUDE reading (``bottom_clearance``) stamped ``stamp_ms``."""
        self.send(self.mav.altitude_encode(int(stamp_ms) * 1000, NAN, NAN, NAN, NAN, NAN, float(clearance_m)))

    def rejectable_setpoints(self, stamp_ms: int) -> dict[str, str]:
        """One setpoint each that the vehicle's checks reject (NaN, wrong frame, mask, addressee), all
        stamped ``stamp_ms``; returns the vehicle's rejection reason (``summary.json``) of each."""
        self.setpoint(stamp_ms, (NAN, 0.0, 0.0))
        self.setpoint(stamp_ms, frame=mavlink.MAV_FRAME_BODY_NED)
        self.setpoint(stamp_ms, mask=0)
        self.setpoint(stamp_ms, target=(7, 1))
        return {"non-finite acceleration": "nan",
                f"frame {mavlink.MAV_FRAME_BODY_NED} is not MAV_FRAME_LOCAL_NED": "frame",
                f"type_mask 0 is not {ACCEL_ONLY}": "mask", "addressed to 7/1": "target"}

    def heard(self) -> int:
        """Datagrams that came back to this socket so far (drained now)."""
        while True:
            try:
                self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                continue
            self.heard_packets += 1
        return self.heard_packets

    def close(self) -> None:
        self.sock.close()


def udp_port_of(pid: int, host: str = "127.0.0.1") -> int:
    """The local port of process ``pid``'s (only) UDP socket: its fd's socket inodes matched in
    ``/proc/net/udp`` (Linux); raises LookupError if it has none (or several)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:["):-1])
    wanted = "".join(f"{int(b):02X}" for b in reversed(host.split(".")))  # little-endian hex, as the kernel shows it
    ports = set()
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        local, inode = fields[1], fields[9]
        address, port = local.split(":")
        if inode in inodes and address in (wanted, "00000000"):
            ports.add(int(port, 16))
    if len(ports) != 1:
        raise LookupError(f"process {pid}: UDP ports {sorted(ports)} on {host}")
    return ports.pop()


class TlogClock:
    """The vehicle's sim time, from the newest record of its growing ``flight.tlog`` (flushed every 0.5 s
    of wall time, so it lags a little); read incrementally."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._offset = 0
        self._buffer = b""
        self.t_s = -math.inf

    def now_s(self) -> float:
        try:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except OSError:
            return self.t_s
        self._offset += len(data)
        buf = self._buffer + data
        i = 0
        while len(buf) - i >= 11:
            magic, length, flags = buf[i + 8], buf[i + 9], buf[i + 10]
            size = 8 + (10 + length + 2 + (13 if flags & 1 else 0) if magic == 0xFD else 6 + length + 2)
            if len(buf) - i < size:
                break
            self.t_s = struct.unpack(">Q", buf[i:i + 8])[0] / 1e6
            i += size
        self._buffer = buf[i:]
        return self.t_s
