"""The companion's MAVLink endpoint (system 1, component 191, ``MAV_COMP_ID_ONBOARD_COMPUTER``).

Built on pymavlink's ``mavutil.mavlink_connection``, so the companion runs against any vehicle that
follows the contract of :mod:`link.contract`, over any link pymavlink knows (``udpout:HOST:PORT``,
``udpin:HOST:PORT``, ``tcp:HOST:PORT``, a serial device). MAVLink 2 only (the contract sets it before
pymavlink is imported).

Wire formats are converted by the contract's codecs and nowhere else: the rest of the companion sees
numpy arrays in SI units and NED.

Signing (:meth:`CompanionLink.enable_signing`): everything sent is signed, nothing unsigned or
wrongly signed is accepted (no unsigned-message callback is installed), and each refusal is counted
by reason (``unsigned``, ``bad signature``, ``replayed``) in ``signature_rejections``. With a
:class:`link.signing_state.SigningStateFile` the timestamps outlive the process (saved about every
second from :meth:`CompanionLink.drain` and at :meth:`CompanionLink.close`), so a recording of an
earlier flight is refused as a replay.

``tlog``: if given, every packet sent and every message received is written to it (what this side
actually saw, which with a faulty link differs from the vehicle's ``flight.tlog``), stamped with the
wall-clock time, as MAVProxy stamps its logs: the companion does not know the sim time.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from typing import TYPE_CHECKING

import numpy as np

from dualnav.link.contract import (COMPANION_STATUSTEXT_IDS, AccelerationSetpoint, Diagnostic, EstimateOdometry,
                                    mavlink, next_statustext_id, statustext_chunks)
from dualnav.link.datagram import parse_datagram
from dualnav.link.signing import is_signed_packet, setup_signing, signature_failure
from pymavlink import mavutil  # after link.contract, which switches pymavlink to MAVLink 2

if TYPE_CHECKING:
    from dualnav.link.signing_state import SigningStateFile

__all__ = ["CompanionLink"]

log = logging.getLogger(__name__)


class _LoggedWriter:
    """Stands in for the connection as ``MAVLink.file``: writes each packet to the tlog, then sends it."""

    def __init__(self, conn, tlog):
        self._conn = conn
        self._tlog = tlog

    def write(self, packet) -> None:
        self._tlog.write(time.time(), bytes(packet))
        self._conn.write(packet)


class CompanionLink:
    """A MAVLink 2 connection with typed senders and a non-blocking drain."""

    def __init__(self, url: str, system_id: int = 1, component_id: int = 191,
                 vehicle_ids: tuple[int, int] = (1, 1), tlog=None, baud: int = 115200):
        """``url``: what ``mavutil.mavlink_connection`` takes
        (:attr:`link.connection_url.ConnectionUrl.pymavlink_device`); ``baud``: the baud rate of a serial device."""
        try:
            self.conn = mavutil.mavlink_connection(url, baud=baud, source_system=system_id,
                                                   source_component=component_id, dialect="common",
                                                   autoreconnect=True)
        except Exception as exc:  # pymavlink raises assorted types for bad URLs and busy ports
            raise ConnectionError(f"cannot open MAVLink connection {url!r}: {exc}") from None
        self.mav = self.conn.mav
        self.vehicle_ids = vehicle_ids
        self._statustext_id = 0
        self.bad_packets = 0
        self.signature_rejections: Counter[str] = Counter()
        self.tlog = tlog
        self.signing_state: SigningStateFile | None = None
        if tlog is not None:
            self.mav.file = _LoggedWriter(self.conn, tlog)

    def enable_signing(self, key: bytes, link_id: int = 0, state: SigningStateFile | None = None) -> None:
        """Sign what is sent; accept only messages correctly signed with ``key`` (replays refused, also of
        earlier processes if ``state``, a :class:`link.signing_state.SigningStateFile`, is given)."""
        setup_signing(self.mav, key, link_id=link_id, sign_outgoing=True, allow_unsigned_callback=None, state=state)
        self.signing_state = state

    def wait(self, timeout_s: float) -> None:
        """Block until traffic arrives or ``timeout_s`` passes."""
        try:
            self.conn.select(timeout_s)
        except (OSError, ValueError):
            pass

    def drain(self) -> list:
        """Every message that is waiting, in arrival order (bad packets are counted and dropped)."""
        if self.signing_state is not None:
            self.signing_state.tick()
        if isinstance(self.conn, mavutil.mavudp):
            return self._drain_datagrams()
        messages = []
        while True:
            try:
                msg = self.conn.recv_msg()
            except (OSError, ConnectionError):
                break
            except Exception as exc:  # a corrupt packet must not stop the companion
                self.bad_packets += 1
                log.debug("undecodable input: %s", exc)
                continue
            if msg is None:
                break
            key = self.mav.signing.secret_key
            if msg.get_type() == "BAD_DATA":
                if key is not None and getattr(msg, "reason", "") == "Invalid signature":
                    self._refused(signature_failure(bytes(msg.data), key))
                else:
                    self.bad_packets += 1
                continue
            if key is not None and not msg.get_signed() and is_signed_packet(bytes(msg.get_msgbuf())):
                self._refused("bad signature")
                continue
            if self.tlog is not None:
                self.tlog.write(time.time(), msg.get_msgbuf())
            messages.append(msg)
        return messages

    def _drain_datagrams(self) -> list:
        """UDP: one datagram at a time through :func:`link.datagram.parse_datagram`, so that a truncated
        packet cannot swallow the start of the next datagram (pymavlink's UDP reader keeps leftovers)."""
        messages = []
        while True:
            try:
                data = self.conn.recv()
            except OSError:
                break
            if not data:
                break
            result = parse_datagram(self.mav, data)
            self.bad_packets += result.bad
            for reason, _ in result.signature_rejections:
                self._refused(reason)
            for msg in result.messages:
                self.conn.post_message(msg)
                if self.tlog is not None:
                    self.tlog.write(time.time(), msg.get_msgbuf())
                messages.append(msg)
        return messages

    def _refused(self, reason: str) -> None:
        self.signature_rejections[reason] += 1
        count = self.signature_rejections[reason]
        if count in (1, 10, 100) or count % 1000 == 0:
            log.warning("signing: refused %s message (x%d)", reason, count)

    def from_vehicle(self, msg) -> bool:
        return (msg.get_srcSystem(), msg.get_srcComponent()) == self.vehicle_ids

    # ------------------------------------------------------------------ senders

    def send_heartbeat(self, state: int = mavlink.MAV_STATE_ACTIVE) -> None:
        """HEARTBEAT of an onboard controller; ``state`` MAV_STATE_BOOT while it is still starting up."""
        self.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, state)

    def _send(self, msg) -> None:
        self.mav.send(msg)

    def send_setpoint(self, stamp_ms: int, u_ned: np.ndarray) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, acceleration only (:class:`link.contract.AccelerationSetpoint`).
        Refuses non-finite values (caller's bug) with ValueError."""
        self._send(AccelerationSetpoint(stamp_ms, np.asarray(u_ned, dtype=float), self.vehicle_ids).encode(self.mav))

    def send_command(self, command: int, *params: float) -> None:
        """COMMAND_LONG to the vehicle (unused parameters 0)."""
        values = list(params) + [0.0] * (7 - len(params))
        self._send(self.mav.command_long_encode(self.vehicle_ids[0], self.vehicle_ids[1], command, 0, *values))

    def send_mission(self, kind: str, args: tuple) -> None:
        """A mission-protocol message to the vehicle (:mod:`companion.mission_client`): ``mission_request_list``,
        ``mission_request_int`` (``args = (seq,)``) or ``mission_ack`` (ACCEPTED)."""
        target = self.vehicle_ids
        if kind == "mission_request_list":
            msg = self.mav.mission_request_list_encode(*target, mavlink.MAV_MISSION_TYPE_MISSION)
        elif kind == "mission_request_int":
            msg = self.mav.mission_request_int_encode(*target, int(args[0]), mavlink.MAV_MISSION_TYPE_MISSION)
        elif kind == "mission_ack":
            msg = self.mav.mission_ack_encode(*target, mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_TYPE_MISSION)
        else:
            raise ValueError(f"unknown mission message {kind!r}")
        self._send(msg)

    def send_odometry(self, t_s: float, mean: np.ndarray, cov: np.ndarray) -> None:
        """ODOMETRY (:class:`link.contract.EstimateOdometry`): the filter's mean and covariance."""
        self._send(EstimateOdometry(t_s, mean, cov).encode(self.mav))

    def send_named_float(self, stamp_ms: int, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT (:class:`link.contract.Diagnostic`); a name over 10 characters is a ValueError."""
        self._send(Diagnostic(stamp_ms, name, value).encode(self.mav))

    def send_statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """STATUSTEXT, in MAVLink 2 chunks when longer than 50 characters."""
        log.info("%s", text)
        self._statustext_id = next_statustext_id(self._statustext_id, COMPANION_STATUSTEXT_IDS)
        for chunk, message_id, seq in statustext_chunks(text, self._statustext_id):
            self._send(self.mav.statustext_encode(severity, chunk, message_id, seq))

    def close(self) -> None:
        if self.signing_state is not None:
            self.signing_state.close()
        try:
            self.conn.close()
        except OSError:
            pass
