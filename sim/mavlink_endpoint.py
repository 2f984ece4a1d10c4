"""A MAVLink 2 endpoint over a real UDP socket, with every packet logged to the ``.tlog``.

Two roles, as in pymavlink's ``udpin:`` / ``udpout:``:

- bound (``udpin``): listens on ``host:port`` and only sends to the peer it has heard from
  (whoever binds must hear first: a ``udpin:`` endpoint only sends to peers it has heard from);
- connecting (``udpout``): sends to a fixed ``host:port`` (the GCS output).

Encoding and decoding use pymavlink's ``common`` dialect in MAVLink 2 (``MAVLink.send`` keeps the
sequence numbers and, where set up, the signing). Reception drains the socket without blocking;
bad packets (CRC or framing errors) are counted, never raised.

Optionally a link-fault layer (:mod:`sim.link_faults`) sits between the endpoint and the wire, one
channel per direction: what is logged is what this side sent (before the outgoing channel) and
what it received (after the incoming one). ``tap`` sees every datagram as it arrived, before the
faults (the lockstep bookkeeping uses it). Channels run on ``fault_clock``; :meth:`UdpEndpoint.pump`
sends the outgoing packets whose delay is over, and :meth:`UdpEndpoint.next_release_s` says when the
next one of either direction is due.
"""

from __future__ import annotations

import logging
import socket
from collections import Counter
from collections.abc import Callable

from dualnav.link.connection_url import parse_connection_url
from dualnav.link.contract import mavlink
from dualnav.link.datagram import Datagram, parse_datagram, reset_parser

__all__ = ["mavlink", "UdpEndpoint", "parse_udp_url", "parse_datagram", "reset_parser", "Datagram"]

log = logging.getLogger(__name__)


def parse_udp_url(url: str, option: str = "UDP URL") -> tuple[str, str, int]:
    """``"udpin:127.0.0.1:14600"`` -> ``("udpin", "127.0.0.1", 14600)`` (``udpin`` port 0: any free port);
    raises :class:`link.connection_url.ConnectionUrlError` (a ValueError) naming ``option`` and the URL."""
    parsed = parse_connection_url(url, option, schemes=("udpin", "udpout"), allow_any_port=True)
    return parsed.scheme, parsed.host, parsed.port


class _DatagramSink:
    """File-like target for ``MAVLink.send``: one ``write`` is one packet."""

    def __init__(self, endpoint: UdpEndpoint):
        self._endpoint = endpoint

    def write(self, packet: bytes) -> None:
        self._endpoint._transmit(bytes(packet))


class UdpEndpoint:
    """One MAVLink 2 UDP endpoint.

    ``clock()`` gives the sim time used to stamp ``tlog`` records; ``tlog`` may be None (no log).
    A bound endpoint adopts as its peer the sender of a datagram that decodes to a valid message from one
    of ``peer_ids`` (None: any valid message); with ``learn_peer=False`` it adopts none itself and sends
    to the address its owner gives :meth:`bind` (the vehicle binds the companion's endpoint only on a
    setpoint or heartbeat it accepted, :mod:`sim.vehicle`). Every decoded message carries its sender's
    address in ``msg.source_addr``.
    Counters: ``sent`` and ``received`` (by message type), ``bad_packets``, ``send_errors``.
    """

    def __init__(self, url: str, system_id: int, component_id: int, clock: Callable[[], float],
                 tlog=None, name: str = "link", peer_ids: set[tuple[int, int]] | None = None,
                 faults_out=None, faults_in=None, fault_clock: Callable[[], float] | None = None,
                 tap: Callable[[bytes], None] | None = None, learn_peer: bool = True):
        kind, host, port = parse_udp_url(url)
        self.learn_peer = learn_peer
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
        #: packets refused by the signature check, by (reason, message type)
        self.signature_rejections: Counter[tuple[str, str]] = Counter()
        self.faults_out = faults_out
        self.faults_in = faults_in
        self.fault_clock = fault_clock or clock
        self.tap = tap
        #: newest ``stamp_ms`` given to :meth:`send` whose packet actually went on the wire intact
        self.delivered_stamp_ms = -1
        self._pending_stamp: int | None = None

    @property
    def port(self) -> int:
        """The local port (useful when bound to port 0)."""
        return self.sock.getsockname()[1]

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, msg, stamp_ms: int | None = None) -> None:
        """Encode and send one message (dropped, but still logged, while no peer is known).

        ``stamp_ms``: the sim-time stamp of the reading it carries, tracked in :attr:`delivered_stamp_ms`.
        """
        self._pending_type = msg.get_type()
        self._pending_stamp = stamp_ms
        self.mav.send(msg)

    def forward(self, msg) -> None:
        """Send a received message on unchanged (its own ids, sequence and signature), as a router does."""
        self._pending_type = msg.get_type()
        self._pending_stamp = None
        self._transmit(bytes(msg.get_msgbuf()))

    def _transmit(self, packet: bytes) -> None:
        if self.tlog is not None:
            self.tlog.write(self.clock(), packet)
        self.sent[self._pending_type] += 1
        stamp, self._pending_stamp = self._pending_stamp, None
        if self.peer is None:
            return
        if self.faults_out is None:
            self._sendto(packet, stamp, corrupted=False)
            return
        self.faults_out.submit(self.fault_clock(), packet, stamp)
        self.pump()

    def pump(self) -> None:
        """Send the outgoing packets whose delay in the fault layer is over."""
        if self.faults_out is None:
            return
        for packet, stamp, corrupted in self.faults_out.due(self.fault_clock()):
            self._sendto(packet, stamp, corrupted)

    def next_release_s(self) -> float | None:
        """Fault-clock time of the next delayed packet of either direction (None: none queued)."""
        times = [c.next_release_s for c in (self.faults_out, self.faults_in) if c is not None]
        times = [t for t in times if t is not None]
        return min(times) if times else None

    def _sendto(self, packet: bytes, stamp: int | None, corrupted: bool) -> None:
        if self.peer is None:
            return
        try:
            self.sock.sendto(packet, self.peer)
        except OSError as exc:  # e.g. ECONNREFUSED from a previous send to a closed port
            self.send_errors += 1
            if self.send_errors in (1, 10, 100, 1000):
                log.debug("%s: send failed (%s), %d so far", self.name, exc, self.send_errors)
            return
        if stamp is not None and not corrupted:
            self.delivered_stamp_ms = max(self.delivered_stamp_ms, stamp)

    def poll(self) -> list:
        """Drain the socket (through the incoming fault channel, if any); return the decoded messages
        in delivery order. Also sends the outgoing packets that are due."""
        messages = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                continue
            if self.tap is not None:
                self.tap(data)
            if self.faults_in is not None:
                self.faults_in.submit(self.fault_clock(), data, addr)
                continue
            messages.extend(self._accept(data, addr))
        if self.faults_in is not None:
            for data, addr, _ in self.faults_in.due(self.fault_clock()):
                messages.extend(self._accept(data, addr))
        self.pump()
        return messages

    def _accept(self, data: bytes, addr) -> list:
        decoded = self._decode(data)
        for msg in decoded:
            msg.source_addr = addr
        if (self.learn_peer and self.kind == "udpin" and self.peer != addr
                and any(self._is_peer(m) for m in decoded)):
            self.bind(addr)
        return decoded

    def bind(self, addr: tuple[str, int]) -> None:
        """Send to ``addr`` from now on (a bound endpoint's peer)."""
        if self.peer != addr:
            if self.peer is not None:
                log.info("%s: peer changed from %s:%d to %s:%d", self.name, *self.peer, *addr)
            self.peer = addr

    def _is_peer(self, msg) -> bool:
        """May a datagram carrying ``msg`` make its sender our peer? (Only valid messages from ``peer_ids``.)"""
        return self.peer_ids is None or (msg.get_srcSystem(), msg.get_srcComponent()) in self.peer_ids

    def _reset_parser(self) -> None:
        reset_parser(self.mav)

    def _decode(self, data: bytes) -> list:
        result = parse_datagram(self.mav, data)
        self.bad_packets += result.bad
        for reason, msgid in result.signature_rejections:
            name = mavlink.mavlink_map[msgid].msgname if msgid in mavlink.mavlink_map else f"id {msgid}"
            self.signature_rejections[(reason, name)] += 1
        out = result.messages
        for msg in out:
            if self.tlog is not None:
                self.tlog.write(self.clock(), msg.get_msgbuf())
            self.received[msg.get_type()] += 1
        return out

    def close(self) -> None:
        self.sock.close()
