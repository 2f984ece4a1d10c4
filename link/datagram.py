"""Decoding one UDP datagram of MAVLink, the same way on both sides of the link.

A datagram holds whole packets, so whatever a parser has left over after one is garbage (a
truncated packet) that must not swallow the start of the next datagram: :func:`parse_datagram`
resets the parser after each one, counts what was bad, and sorts out signature failures.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from dualnav.link.contract import mavlink
from dualnav.link.signing import is_signed_packet, signature_failure

__all__ = ["Datagram", "parse_datagram", "reset_parser", "mavlink_msgid"]

log = logging.getLogger(__name__)


def mavlink_msgid(packet: bytes) -> int | None:
    """The message id of a MAVLink packet from its header (v2: bytes 7..9 little-endian; v1: byte 5),
    or None if it does not start like one."""
    if len(packet) >= 10 and packet[0] == 0xFD:
        return packet[7] | (packet[8] << 8) | (packet[9] << 16)
    if len(packet) >= 6 and packet[0] == 0xFE:
        return packet[5]
    return None


def reset_parser(mav) -> None:
    """Make a pymavlink parser forget partial input: a datagram holds whole packets, so leftovers are
    garbage that would otherwise swallow the start of the next datagram."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2  # as MAVLink.__init__ sets it
    mav.have_prefix_error = False


@dataclass
class Datagram:
    """What one datagram decoded to: valid messages, the count of bad packets (garbage, truncated,
    CRC failures, unknown ids), and the signature rejections as ``(reason, msgid)`` pairs with reason
    ``"unsigned"``, ``"bad signature"`` or ``"replayed"`` (:func:`missions.signing.signature_failure`)."""

    messages: list
    bad: int = 0
    signature_rejections: list = field(default_factory=list)


def parse_datagram(mav, data: bytes) -> Datagram:
    """Decode one datagram with parser ``mav``. Never raises.

    The parser is reset after anything left over, so nothing leaks into the next datagram. With
    signing set up, a packet that carries a signature but comes out unsigned (pymavlink lets a badly
    signed packet through when an ``allow_unsigned_callback`` accepts its type) is rejected as
    ``"bad signature"``: the callback admits unsigned packets, never wrongly signed ones.
    """
    try:
        decoded = mav.parse_buffer(data) or []
    except Exception as exc:  # pymavlink raises a few error types on garbage; none may stop us
        log.debug("undecodable datagram (%s)", exc)
        reset_parser(mav)
        return Datagram([], 1)
    result = Datagram([])
    if mav.buf_index < len(mav.buf):  # a truncated packet at the end
        result.bad += 1
        reset_parser(mav)
    key = mav.signing.secret_key
    for msg in decoded:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            if key is not None and getattr(msg, "reason", "") == "Invalid signature":
                packet = bytes(msg.data)
                result.signature_rejections.append((signature_failure(packet, key), mavlink_msgid(packet)))
            else:
                result.bad += 1
            continue
        if kind.startswith("UNKNOWN_"):  # unknown ids cannot be CRC-checked
            result.bad += 1
            continue
        if key is not None and not msg.get_signed() and is_signed_packet(bytes(msg.get_msgbuf())):
            result.signature_rejections.append(("bad signature", msg.get_msgId()))
            continue
        result.messages.append(msg)
    return result
