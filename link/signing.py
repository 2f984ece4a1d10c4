"""MAVLink 2 signing keys, shared by the vehicle and the companion (both read the mission's key file).

A key file holds one of:

- exactly 32 bytes: the secret key itself;
- 64 hexadecimal digits (optionally followed by a newline): the key in hex;
- anything else: a passphrase (one line, surrounding whitespace stripped), and the key is its
  SHA-256 digest, ``key = SHA256(passphrase)``, which is what MAVProxy's ``signing setup
  PASSPHRASE`` uses, so a MAVProxy observer given the same passphrase can verify the traffic.

The key is never logged: :func:`key_fingerprint` gives a short, non-reversible name for it
(the first 8 hex digits of ``SHA256(b"dualnav-key-id" + key)``) for messages that must say which
key is in use.

Signing setup on a pymavlink ``MAVLink`` object (:func:`setup_signing`) follows pymavlink's own
``mavfile.setup_signing``: the timestamp starts at the wall-clock time since 2015-01-01 in units of
10 µs, as the MAVLink signing specification requires, and grows by one per signed packet. Across
processes (``state=``, :mod:`link.signing_state`): it starts at ``max(stored + 1, now)``, catches up
with the wall clock about every second, and the streams an earlier process accepted are remembered.
"""

from __future__ import annotations

import hashlib
import string
import time
from pathlib import Path

__all__ = ["SigningKeyError", "load_signing_key", "key_from_passphrase", "key_fingerprint", "setup_signing",
           "signing_timestamp_now", "signature_failure", "is_signed_packet", "check_signature"]

KEY_BYTES = 32


class SigningKeyError(ValueError):
    """A key file that cannot be used (one line for the user; never contains the key)."""
_EPOCH_2015 = 1420070400


def key_from_passphrase(passphrase: str) -> bytes:
    """``SHA256(passphrase)`` (UTF-8), as MAVProxy's ``signing setup`` derives a key."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def key_fingerprint(key: bytes) -> str:
    """A short name for a key that does not reveal it: first 8 hex digits of ``SHA256("dualnav-key-id" + key)``."""
    return hashlib.sha256(b"dualnav-key-id" + key).hexdigest()[:8]


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte key from a key file (raw, hex or passphrase: see the module docstring).

    Raises :class:`SigningKeyError` with a one-line message (never containing the key) if the file
    cannot be read or holds an empty passphrase.
    """
    path = Path(path)
    if path.is_dir():
        raise SigningKeyError(f"{path}: is a directory, not a signing key file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"{path}: cannot read the signing key file ({exc.strerror or exc})") from None
    if len(data) == KEY_BYTES:
        return data
    try:
        text = data.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise SigningKeyError(f"{path}: signing key file is neither 32 raw bytes ({len(data)} bytes), "
                           "64 hex digits nor a UTF-8 passphrase") from None
    if len(text) == 2 * KEY_BYTES and all(c in string.hexdigits for c in text):
        return bytes.fromhex(text)
    if not text:
        raise SigningKeyError(f"{path}: signing key file is empty")
    if "\n" in text:
        raise SigningKeyError(f"{path}: a passphrase key file must hold one line")
    return key_from_passphrase(text)


def signing_timestamp_now() -> int:
    """MAVLink signing timestamp for now: 10 µs units since 2015-01-01 00:00 UTC."""
    return int(max(time.time() - _EPOCH_2015, 0.0) * 100_000)


def setup_signing(mav, key: bytes, link_id: int = 0, sign_outgoing: bool = True, allow_unsigned_callback=None,
                  state=None) -> None:
    """Configure a pymavlink ``MAVLink`` object to sign what it sends and check what it receives.

    With ``state`` (a :class:`link.signing_state.SigningStateFile`), the timestamp starts at
    ``max(stored + 1, now)`` and the streams' last timestamps of earlier processes are loaded, so that
    their recorded packets are replays; without it, at the wall clock with no memory of streams.

    The check is :func:`check_signature`, not pymavlink's own ``MAVLink.check_signature``: pymavlink
    (2.4.50) records a packet's timestamp as the newest of its stream *before* it compares the
    signature, so a forged packet with a future timestamp, signed with any key, makes every later
    genuine packet of that stream look like a replay (measured: an attacker without the key got the
    companion's heartbeats, estimates and setpoints refused). Ours verifies the signature first.
    """
    if len(key) != KEY_BYTES:
        raise ValueError(f"a MAVLink signing key has {KEY_BYTES} bytes (got {len(key)})")
    mav.signing.secret_key = bytes(key)
    mav.signing.sign_outgoing = sign_outgoing
    mav.signing.allow_unsigned_callback = allow_unsigned_callback
    mav.signing.link_id = link_id
    mav.signing.timestamp = signing_timestamp_now()
    mav.check_signature = lambda msgbuf, src_system, src_component: check_signature(
        mav.signing, msgbuf, src_system, src_component)
    if state is not None:
        state.attach(mav)


#: A new stream's first timestamp may be at most this far behind ours (pymavlink's and the MAVLink
#: specification's one minute), in 10 µs units.
NEW_STREAM_WINDOW = 6_000_000


def check_signature(signing, msgbuf, src_system: int, src_component: int) -> bool:
    """Accept a signed packet only if ``SHA256(key + packet[:-6])[:6]`` matches its signature and its
    48-bit timestamp is newer than the last accepted one of its stream ``(link_id, system, component)``
    (a new stream: at most one minute behind our clock). Only an accepted packet moves the stream's
    timestamp and our own clock (``max`` of both), as the MAVLink signing specification says."""
    msgbuf = bytes(msgbuf)
    if len(msgbuf) < 13:
        return False
    digest = hashlib.sha256(signing.secret_key + msgbuf[:-6]).digest()[:6]
    if digest != msgbuf[-6:]:
        return False
    timestamp = int.from_bytes(msgbuf[-12:-6], "little")
    stream = (msgbuf[-13], src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None and timestamp <= last:
        return False
    if last is None and timestamp + NEW_STREAM_WINDOW < signing.timestamp:
        return False
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


def is_signed_packet(packet: bytes) -> bool:
    """Does a MAVLink 2 packet carry a signature (``incompat_flags`` bit 0, ``MAVLINK_IFLAG_SIGNED``)?"""
    return len(packet) >= 3 and packet[0] == 0xFD and bool(packet[2] & 0x01)


def signature_failure(packet: bytes, key: bytes) -> str:
    """Why a packet failed the signature check: ``"unsigned"``; ``"replayed"`` (the signature is right,
    ``SHA256(key + packet[:-6])[:6] == packet[-6:]``, so its timestamp was not newer than the last
    one of its stream); or ``"bad signature"`` (wrong key or altered)."""
    if not is_signed_packet(packet):
        return "unsigned"
    digest = hashlib.sha256(bytes(key) + bytes(packet[:-6])).digest()[:6]
    return "replayed" if digest == bytes(packet[-6:]) else "bad signature"
