"""Signing state across processes: timestamps that never go back, streams remembered, a shared file."""

import errno
import json
import logging
import os

os.environ.setdefault("MAVLINK20", "1")

import pytest
from pymavlink.dialects.v20 import common as mavlink

from dualnav.link.datagram import parse_datagram
from dualnav.link.signing import setup_signing, signing_timestamp_now
from dualnav.link.signing_state import (SigningState, SigningStateError, SigningStateFile, format_state, merge_newest,
                                        parse_state, replay_floors, start_timestamp, state_path_for)

KEY = b"k" * 32
COMPANION, VEHICLE = (1, 191), (1, 1)


class _Sink:
    def __init__(self):
        self.packets = []

    def write(self, data):
        self.packets.append(bytes(data))


def _mav(ids, key_file, sign_outgoing=True, **state_options):
    """A connection of a fresh "process": its own state object for ``key_file``."""
    mav = mavlink.MAVLink(_Sink(), *ids)
    mav.robust_parsing = True
    state = SigningStateFile(key_file, **state_options)
    setup_signing(mav, KEY, sign_outgoing=sign_outgoing, state=state)
    return mav, state


def _heartbeat(mav) -> bytes:
    mav.send(mav.heartbeat_encode(18, 8, 0, 0, 4))
    return mav.file.packets[-1]


def _stamp(packet: bytes) -> int:
    return int.from_bytes(packet[-12:-6], "little")


@pytest.fixture
def key_file(tmp_path):
    path = tmp_path / "link.key"
    path.write_text(KEY.hex() + "\n")
    return path


def test_rules_as_pure_functions():
    assert start_timestamp(None, 500) == 500
    assert start_timestamp(100, 500) == 500  # the clock is ahead of what was stored
    assert start_timestamp(900, 500) == 901  # stored ahead of the clock: honoured
    assert merge_newest({(0, 1, 1): 5, (0, 1, 2): 9}, {(0, 1, 1): 7}) == {(0, 1, 1): 7, (0, 1, 2): 9}
    state = SigningState(sent={(0, 1, 191): 10}, received={(0, 1, 191): 12, (0, 1, 1): 3})
    assert replay_floors(state) == {(0, 1, 191): 12, (0, 1, 1): 3}
    assert parse_state(format_state(state)) == state
    assert state_path_for("/x/link.key").name == "link.key.signing-state.json"
    for bad, expected in (("{", "not JSON"), ('{"format": "other"}', "not a dualnav-signing-state/1"),
                          ('{"format": "dualnav-signing-state/1", "sent": {"0/1": 5}}', "link_id/system/component"),
                          ('{"format": "dualnav-signing-state/1", "sent": {"0/1/1": -5}}', "48-bit"),
                          ('{"format": "dualnav-signing-state/1", "received": []}', "table of streams")):
        with pytest.raises(SigningStateError, match=expected):
            parse_state(bad)


def test_timestamps_are_monotonic_across_restarts(key_file):
    first, state = _mav(COMPANION, key_file)
    stamps = [_stamp(_heartbeat(first)) for _ in range(1000)]
    state.close()
    second, state2 = _mav(COMPANION, key_file)
    # The clock barely moved: the new process starts after everything the first one used, not at "now".
    assert _stamp(_heartbeat(second)) > max(stamps)
    state2.close()
    stored = json.loads(state_path_for(key_file).read_text())["sent"]["0/1/191"]
    assert stored >= max(stamps) + 1


def test_a_stored_timestamp_ahead_of_the_clock_is_honoured(key_file):
    ahead = signing_timestamp_now() + 10 * 60 * 100_000  # ten minutes ahead (the clock was set back)
    state_path_for(key_file).write_text(format_state(SigningState(sent={(0, 1, 191): ahead})))
    mav, _ = _mav(COMPANION, key_file)
    assert _stamp(_heartbeat(mav)) == ahead + 1


def test_a_replayed_packet_from_a_previous_process_is_refused(key_file):
    # Process 1: a companion and a vehicle, each with its own state object (two processes sharing the key file).
    companion, companion_state = _mav(COMPANION, key_file)
    vehicle, vehicle_state = _mav(VEHICLE, key_file, sign_outgoing=False)
    recorded = [_heartbeat(companion) for _ in range(5)]
    assert all(len(parse_datagram(vehicle, p).messages) == 1 for p in recorded[:3])  # the last two never arrived
    vehicle_state.close()
    companion_state.close()
    # Process 2, a moment later: a fresh vehicle refuses the whole recording, accepts the new companion.
    vehicle2, _ = _mav(VEHICLE, key_file, sign_outgoing=False)
    for packet in recorded:
        result = parse_datagram(vehicle2, packet)
        assert result.messages == [] and [r for r, _ in result.signature_rejections] == ["replayed"]
    companion2, _ = _mav(COMPANION, key_file)
    assert len(parse_datagram(vehicle2, _heartbeat(companion2)).messages) == 1
    # Without the state, the same recording is a new stream and accepted whole (the hole this closes):
    forgetful = mavlink.MAVLink(None, *VEHICLE)
    setup_signing(forgetful, KEY, sign_outgoing=False)
    assert all(len(parse_datagram(forgetful, p).messages) == 1 for p in recorded)


def test_two_writers_merge_entry_by_entry(key_file):
    """Two flights at once with the same key and ids: neither's save undoes the other's newer entries."""
    a, state_a = _mav(COMPANION, key_file)
    b, state_b = _mav(COMPANION, key_file)
    rx_a, rx_state_a = _mav(VEHICLE, key_file)
    b.signing.timestamp += 5_000  # b is ahead on the companion stream
    _heartbeat(b)
    parse_datagram(rx_a, _heartbeat(a))
    assert state_b.save() and state_a.save() and rx_state_a.save()  # a saves its older value after b
    saved = json.loads(state_path_for(key_file).read_text())
    assert saved["sent"]["0/1/191"] == b.signing.timestamp - 1
    assert saved["received"]["0/1/191"] == a.signing.timestamp - 1  # what the vehicle of flight a accepted
    assert saved["sent"]["0/1/1"] == rx_a.signing.timestamp - 1
    assert not list(key_file.parent.glob("*.tmp"))


def test_the_file_is_read_at_start_only(key_file):
    """A concurrent flight's newer timestamps, saved mid-flight, must not lock out our own genuine companion."""
    vehicle, vehicle_state = _mav(VEHICLE, key_file, sign_outgoing=False, save_every_s=0.0)
    ours, _ = _mav(COMPANION, key_file)
    theirs, their_state = _mav(COMPANION, key_file)
    theirs.signing.timestamp = ours.signing.timestamp + 1_000_000  # 10 s newer
    _heartbeat(theirs)
    their_state.save()
    vehicle_state.tick()  # saves (merging theirs into the file), does not load
    assert len(parse_datagram(vehicle, _heartbeat(ours)).messages) == 1


def test_a_companion_starting_later_is_let_in_by_a_vehicle_that_loaded_before(key_file):
    earlier, earlier_state = _mav(COMPANION, key_file)
    _heartbeat(earlier)
    earlier_state.close()
    vehicle, _ = _mav(VEHICLE, key_file, sign_outgoing=False)
    later, _ = _mav(COMPANION, key_file)  # max(stored + 1, now): newer than everything the vehicle loaded
    assert len(parse_datagram(vehicle, _heartbeat(later)).messages) == 1


def test_ticks_are_cheap_and_catch_up_with_the_clock(key_file):
    now = [0.0]
    mav, state = _mav(COMPANION, key_file, monotonic=lambda: now[0])
    stamp = mav.signing.timestamp
    state.tick()
    assert state.saves == 0 and not state_path_for(key_file).exists()  # not due: nothing done
    now[0] = 1.0
    state.tick()
    assert state.saves == 1 and mav.signing.timestamp >= stamp
    state.close()
    state.tick()
    assert state.saves == 2  # closing saved once more; ticks after it do nothing


@pytest.mark.parametrize("content", [b"{ not json", b"\xff\xfe", b'{"format": "dualnav-signing-state/1", "sent": 5}'])
def test_a_corrupt_state_file_is_one_warning_and_the_wall_clock(key_file, content, caplog):
    state_path_for(key_file).write_bytes(content)
    with caplog.at_level(logging.WARNING, logger="dualnav.link.signing_state"):
        before = signing_timestamp_now()
        mav, state = _mav(COMPANION, key_file)
        assert before <= mav.signing.timestamp <= signing_timestamp_now()
        assert state.save() and state.problems == 2  # the read, then the corrupt file found when saving
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and "cannot be read" in warnings[0] and "starting from the wall clock" in warnings[0]
    assert "\n" not in warnings[0]
    assert parse_state(state_path_for(key_file).read_text()).sent  # rewritten, usable again


def _fly_on_unwritable(key_file, caplog, expected_reason):
    with caplog.at_level(logging.WARNING, logger="dualnav.link.signing_state"):
        mav, state = _mav(COMPANION, key_file, save_every_s=0.0)
        _heartbeat(mav)
        state.tick()
        state.tick()
        state.close()
    assert state.problems == 3 and state.saves == 0
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and "cannot be saved" in warnings[0] and expected_reason in warnings[0]
    vehicle, _ = _mav(VEHICLE, key_file, sign_outgoing=False)
    assert len(parse_datagram(vehicle, _heartbeat(mav)).messages) == 1  # still flying


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_one_warning_and_counted(tmp_path, caplog):
    folder = tmp_path / "ro"
    folder.mkdir()
    key_file = folder / "link.key"
    key_file.write_text(KEY.hex())
    folder.chmod(0o500)
    try:
        _fly_on_unwritable(key_file, caplog, "Permission denied")
    finally:
        folder.chmod(0o700)


def test_a_full_disk_is_one_warning_and_counted(key_file, caplog, monkeypatch):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr("dualnav.link.signing_state.tempfile.mkstemp", full)
    _fly_on_unwritable(key_file, caplog, "No space left on device")
    assert not state_path_for(key_file).exists()


def test_a_busy_lock_skips_the_save_without_blocking_the_flight(key_file):
    import fcntl
    import time

    mav, state = _mav(COMPANION, key_file, lock_timeout_s=0.05)
    with open(state.lock_path, "w") as holder:
        fcntl.flock(holder, fcntl.LOCK_EX)
        started = time.monotonic()
        assert state.save() is False and state.problems == 1
        assert time.monotonic() - started < 0.5
    assert state.save() is True


def test_a_watching_connection_refuses_old_replays_and_persists_nothing(key_file):
    """sim.vehicle.SetpointTap reads the companion's stamps: it must refuse what the vehicle refuses, save nothing."""
    companion, companion_state = _mav(COMPANION, key_file)
    recorded = _heartbeat(companion)
    companion_state.close()
    saved = state_path_for(key_file).read_text()
    state = SigningStateFile(key_file, save_every_s=0.0)
    tap = mavlink.MAVLink(None, *VEHICLE)
    tap.robust_parsing = True
    setup_signing(tap, KEY, sign_outgoing=False, state=state.load_only())
    assert [r for r, _ in parse_datagram(tap, recorded).signature_rejections] == ["replayed"]
    newer, _ = _mav(COMPANION, key_file)
    assert len(parse_datagram(tap, _heartbeat(newer)).messages) == 1
    state.tick()
    state.close()
    assert state_path_for(key_file).read_text() == saved  # what the tap accepted was not written
