"""Signing keys and the signature checks both sides rely on (pymavlink's, plus the hole it leaves)."""

import hashlib
import os

os.environ.setdefault("MAVLINK20", "1")

import pytest
from pymavlink.dialects.v20 import common as mavlink

from dualnav.link.datagram import parse_datagram
from dualnav.link.signing import (SigningKeyError, key_fingerprint, key_from_passphrase, load_signing_key,
                                  setup_signing, signature_failure)


class _Sink:
    def __init__(self):
        self.packets = []

    def write(self, data):
        self.packets.append(bytes(data))


def _sender(key=None, ids=(1, 191)):
    mav = mavlink.MAVLink(_Sink(), *ids)
    if key is not None:
        setup_signing(mav, key)
    return mav


def _receiver(key, callback=None):
    mav = mavlink.MAVLink(None, 1, 1)
    mav.robust_parsing = True
    setup_signing(mav, key, sign_outgoing=False, allow_unsigned_callback=callback)
    return mav


def _heartbeat(mav) -> bytes:
    mav.send(mav.heartbeat_encode(18, 8, 0, 0, 4))
    return mav.file.packets[-1]


def test_key_files_raw_hex_and_passphrase(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "hex").write_text(raw.hex() + "\n")
    (tmp_path / "pass").write_text("correct horse battery staple\n")
    assert load_signing_key(tmp_path / "raw") == raw
    assert load_signing_key(tmp_path / "hex") == raw
    assert load_signing_key(tmp_path / "pass") == hashlib.sha256(b"correct horse battery staple").digest()
    assert key_from_passphrase("x") == hashlib.sha256(b"x").digest()  # MAVProxy's "signing setup x"
    assert len(key_fingerprint(raw)) == 8 and raw.hex()[:8] not in key_fingerprint(raw)


@pytest.mark.parametrize("content,expected", [(b"", "is empty"), (b"\xff\xfe\x00", "neither 32 raw bytes"),
                                              (b"one\ntwo\n", "one line")])
def test_bad_key_files_are_one_line_errors(tmp_path, content, expected):
    path = tmp_path / "k"
    path.write_bytes(content)
    with pytest.raises(SigningKeyError, match=expected):
        load_signing_key(path)
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_signing_key(tmp_path / "missing")


def test_good_unsigned_wrong_key_and_replayed_packets():
    key, other = b"k" * 32, b"o" * 32
    rx = _receiver(key)
    good = _heartbeat(_sender(key))
    assert len(parse_datagram(rx, good).messages) == 1
    replay = parse_datagram(rx, good)
    assert replay.messages == [] and [r for r, _ in replay.signature_rejections] == ["replayed"]
    unsigned = parse_datagram(rx, _heartbeat(_sender(None)))
    assert [r for r, _ in unsigned.signature_rejections] == ["unsigned"]
    wrong = parse_datagram(rx, _heartbeat(_sender(other)))
    assert [r for r, _ in wrong.signature_rejections] == ["bad signature"]
    assert signature_failure(good, key) == "replayed" and signature_failure(good, other) == "bad signature"


def test_an_unsigned_callback_does_not_let_wrongly_signed_packets_through():
    """pymavlink accepts a badly signed packet if the callback accepts its type; parse_datagram does not."""
    key = b"k" * 32
    rx = _receiver(key, callback=lambda mav, msgid: msgid == 0)  # unsigned heartbeats welcome
    assert len(parse_datagram(rx, _heartbeat(_sender(None))).messages) == 1
    forged = parse_datagram(rx, _heartbeat(_sender(b"o" * 32)))
    assert forged.messages == [] and [r for r, _ in forged.signature_rejections] == ["bad signature"]
    # without our check pymavlink itself would have delivered it:
    raw = _receiver(key, callback=lambda mav, msgid: msgid == 0)
    assert [m.get_type() for m in raw.parse_buffer(_heartbeat(_sender(b"o" * 32)))] == ["HEARTBEAT"]


def test_a_forged_future_timestamp_does_not_lock_out_the_genuine_stream():
    """pymavlink's own check records the timestamp before it checks the signature; ours does not."""
    key = b"k" * 32
    genuine, forger = _sender(key), _sender(b"o" * 32)
    forger.signing.timestamp = genuine.signing.timestamp + 10**9  # far in the future
    rx = _receiver(key)
    assert len(parse_datagram(rx, _heartbeat(genuine)).messages) == 1
    assert parse_datagram(rx, _heartbeat(forger)).signature_rejections[0][0] == "bad signature"
    assert len(parse_datagram(rx, _heartbeat(genuine)).messages) == 1  # still accepted
    # pymavlink's own check, for the record, locks the stream out:
    plain = mavlink.MAVLink(None, 1, 1)
    plain.robust_parsing = True
    plain.signing.secret_key, plain.signing.timestamp = key, genuine.signing.timestamp
    genuine2, forger2 = _sender(key), _sender(b"o" * 32)
    forger2.signing.timestamp = genuine2.signing.timestamp + 10**9
    assert [m.get_type() for m in plain.parse_buffer(_heartbeat(genuine2))] == ["HEARTBEAT"]
    plain.parse_buffer(_heartbeat(forger2))
    assert [m.get_type() for m in plain.parse_buffer(_heartbeat(genuine2))] == ["BAD_DATA"]


def test_a_key_file_that_is_a_directory_says_so(tmp_path):
    (tmp_path / "keys").mkdir()
    with pytest.raises(SigningKeyError, match=r"keys: is a directory, not a signing key file$"):
        load_signing_key(tmp_path / "keys")
