"""A MAVLink 2 endpoint over a real UDP socket, with every packet logged to the ``.tlog``.

Two roles, as in pymavlink's ``udpin:`` / ``udpout:``:

- bound (``udpin``): listens on ``host:port`` and only sends to the peer it has heard from
  (whoever binds must hear first, DESIGN section 9);
- connecting (``udpout``): sends to a fixed ``host:port`` (the GCS output).

Encoding and decoding use pymavlink's ``common`` dialect in MAVLink 2 (``MAVLink.send`` keeps the
sequence numbers and, where set up, the signing). Reception drains the socket without blocking;
bad packets (CRC or framing errors) are counted, never raised.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import logging
import socket
from collections import Counter
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["mavlink", "UdpEndpoint", "parse_udp_url"]

log = logging.getLogger(__name__)


def parse_udp_url(url: str) -> tuple[str, str, int]:
    """``"udpin:127.0.0.1:14600"`` -> ``("udpin", "127.0.0.1", 14600)``; raises ValueError naming the URL."""
    try:
        kind, host, port = url.split(":")
        port_number = int(port)
    except ValueError:
        raise ValueError(f"{url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT") from None
    if kind not in ("udpin", "udpout") or not 0 <= port_number <= 65535:
        raise ValueError(f"{url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    return kind, host, port_number


class _DatagramSink:
    """File-like target for ``MAVLink.send``: one ``write`` is one packet."""

    def __init__(self, endpoint: "UdpEndpoint"):
        self._endpoint = endpoint

    def write(self, packet: bytes) -> None:
        self._endpoint._transmit(bytes(packet))


class UdpEndpoint:
    """One MAVLink 2 UDP endpoint.

    ``clock()`` gives the sim time used to stamp ``tlog`` records; ``tlog`` may be None (no log).
    A bound endpoint adopts as its peer only the sender of a datagram that decodes to a valid
    message from one of ``peer_ids`` (None: any valid message), so stray traffic cannot take the
    link over.
    Counters: ``sent`` and ``received`` (by message type), ``bad_packets``, ``send_errors``.
    """

    def __init__(self, url: str, system_id: int, component_id: int, clock: Callable[[], float],
                 tlog=None, name: str = "link", peer_ids: set[tuple[int, int]] | None = None):
        kind, host, port = parse_udp_url(url)
        self.name = name
        self.kind = kind
        self.peer_ids = peer_ids
        self.clock = clock
        self.tlog = tlog
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        self.peer: tuple[str, int] | None = None
        if kind == "udpin":
            try:
                self.sock.bind((host, port))
            except OSError as exc:
                self.sock.close()
                raise OSError(f"cannot listen on {host}:{port} for the {name} ({exc.strerror})") from None
        else:
            self.peer = (host, port)
            self.sock.bind(("127.0.0.1" if host.startswith("127.") else "", 0))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(_DatagramSink(self), srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.sent: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.bad_packets = 0
        self.send_errors = 0

    @property
    def port(self) -> int:
        """The local port (useful when bound to port 0)."""
        return self.sock.getsockname()[1]

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, msg) -> None:
        """Encode and send one message (dropped, but still logged, while no peer is known)."""
        self._pending_type = msg.get_type()
        self.mav.send(msg)

    def forward(self, msg) -> None:
        """Send a received message on unchanged (its own ids, sequence and signature), as a router does."""
        self._pending_type = msg.get_type()
        self._transmit(bytes(msg.get_msgbuf()))

    def _transmit(self, packet: bytes) -> None:
        if self.tlog is not None:
            self.tlog.write(self.clock(), packet)
        self.sent[self._pending_type] += 1
        if self.peer is None:
            return
        try:
            self.sock.sendto(packet, self.peer)
        except OSError as exc:  # e.g. ECONNREFUSED from a previous send to a closed port
            self.send_errors += 1
            if self.send_errors in (1, 10, 100, 1000):
                log.debug("%s: send failed (%s), %d so far", self.name, exc, self.send_errors)

    def poll(self) -> list:
        """Drain the socket; return the decoded messages in arrival order."""
        messages = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                continue
            decoded = self._decode(data)
            if self.kind == "udpin" and self.peer != addr and any(self._is_peer(m) for m in decoded):
                if self.peer is not None:
                    log.info("%s: peer changed from %s:%d to %s:%d", self.name, *self.peer, *addr)
                self.peer = addr
            messages.extend(decoded)
        return messages

    def _is_peer(self, msg) -> bool:
        """May a datagram carrying ``msg`` make its sender our peer? (Only valid messages from ``peer_ids``.)"""
        return self.peer_ids is None or (msg.get_srcSystem(), msg.get_srcComponent()) in self.peer_ids

    def _reset_parser(self) -> None:
        """Forget partial input: a datagram holds whole packets, so leftovers are garbage that would
        otherwise swallow the start of the next datagram."""
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2  # as MAVLink.__init__ sets it
        self.mav.have_prefix_error = False

    def _decode(self, data: bytes) -> list:
        out = []
        try:
            decoded = self.mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises a few error types on garbage; none may stop us
            self.bad_packets += 1
            log.debug("%s: undecodable datagram (%s)", self.name, exc)
            self._reset_parser()
            return out
        if self.mav.buf_index < len(self.mav.buf):  # a truncated packet at the end
            self.bad_packets += 1
            self._reset_parser()
        for msg in decoded:
            kind = msg.get_type()
            if kind == "BAD_DATA" or kind.startswith("UNKNOWN_"):  # unknown ids cannot be CRC-checked
                self.bad_packets += 1
                continue
            if self.tlog is not None:
                self.tlog.write(self.clock(), msg.get_msgbuf())
            self.received[kind] += 1
            out.append(msg)
        return out

    def close(self) -> None:
        self.sock.close()
