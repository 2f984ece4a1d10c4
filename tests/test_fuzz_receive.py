"""Fuzz both MAVLink receive paths (docs/contract.md) over real UDP sockets on 127.0.0.1.

What is fed, per datagram (``hypothesis``, derandomised so CI sees the same examples every run):

- random byte strings, some starting with a MAVLink magic byte so they get past the prefix check;
- valid MAVLink 2 packets (and a few MAVLink 1 framings) of the types the contract uses, every field
  drawn from its wire type, with NaN, ±inf, ±3e38, negative ``bottom_clearance``, random frames,
  type masks, source and target ids and sequence numbers, and timestamps that step forward, repeat,
  go backwards or jump;
- mutations of valid packets: truncation, bit flips, byte insertion and deletion, a wrong CRC, an
  unknown message id, bad incompatibility flags, a wrong length byte, leading garbage, and several
  packets concatenated in one datagram.

What must hold:

- vehicle (``sim.mavlink_endpoint.UdpEndpoint.poll`` -> ``sim.vehicle.VehicleProtocol.handle_link``):
  nothing raises; after every batch ``Autopilot.command`` is a finite (3,) vector with
  ``||u|| <= U_max``; every setpoint received is either accepted or counted in ``rejections``, and
  accepted exactly when the contract says so; a non-empty datagram that yields no message is counted
  in ``bad_packets``; only the companion's ids make the sender the peer; whatever the vehicle answers
  decodes cleanly;
- companion (``companion.mavlink_io.CompanionLink.drain`` -> ``companion.service.CompanionService``):
  nothing raises; every SET_POSITION_TARGET_LOCAL_NED it sends (captured by the vehicle-side socket
  and decoded with pymavlink) is addressed to the vehicle, in ``MAV_FRAME_LOCAL_NED`` with
  ``type_mask = 3135``, has finite ``afx, afy, afz`` with norm ``<= U_max`` and a non-decreasing stamp;
  everything it sends decodes cleanly.

The fuzz found three ways to make the companion raise (a vehicle timestamp of 2^32 ms or more,
finite readings near the float32 limit, a huge velocity then a normal one); their reproducers stay
at the end of this file as regression tests. The companion is fuzzed over every value the wire can
carry.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import contextlib
import functools
import math
import select
import socket
import time
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from dualnav.companion.mavlink_io import CompanionLink
from dualnav.companion.service import CompanionService
from dualnav.missions import load_mission
from dualnav.sim.autopilot import Autopilot
from dualnav.sim.mavlink_endpoint import UdpEndpoint
from dualnav.sim.vehicle import ACCEL_ONLY_TYPE_MASK, VEHICLE_PARAMS, VehicleProtocol
from dualnav.terrain import load_map

VEHICLE_IDS = (1, 1)
COMPANION_IDS = (1, 191)
U_MAX = 2.0

#: The types the fuzz sends (the contract's, plus the ground-station requests the vehicle answers), with
#: weights per receive path so that the messages each side acts on come often.
KINDS = ("ALTITUDE", "VISION_SPEED_ESTIMATE", "POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_LOCAL_NED",
         "HEARTBEAT", "TIMESYNC", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "MISSION_REQUEST_LIST",
         "COMMAND_LONG", "STATUSTEXT", "NAMED_VALUE_FLOAT", "ODOMETRY")
TO_VEHICLE = KINDS + ("SET_POSITION_TARGET_LOCAL_NED",) * 8
TO_COMPANION = KINDS + ("ALTITUDE", "VISION_SPEED_ESTIMATE") * 4 + ("POSITION_TARGET_LOCAL_NED",) * 2
MESSAGE_CLASSES = {kind: mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{kind}")] for kind in KINDS}

UINT64_MAX = 2**64 - 1
READINGS = {("ALTITUDE", "bottom_clearance"), ("VISION_SPEED_ESTIMATE", "x"), ("VISION_SPEED_ESTIMATE", "y"),
            ("VISION_SPEED_ESTIMATE", "z"), ("POSITION_TARGET_LOCAL_NED", "afx"),
            ("POSITION_TARGET_LOCAL_NED", "afy"), ("POSITION_TARGET_LOCAL_NED", "afz")}

FUZZ = settings(max_examples=120, deadline=None, derandomize=True, database=None, print_blob=False,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.large_base_example])

# ---------------------------------------------------------------------------------------- values

SPECIAL_FLOATS = (math.nan, -math.nan, math.inf, -math.inf, 3e38, -3e38, 3.4028235e38, 0.0, -0.0, 1e-45, 1e20)
FLOAT32 = st.one_of(st.sampled_from(SPECIAL_FLOATS), st.floats(width=32))
INT_RANGES = {"uint8_t": (0, 2**8 - 1), "int8_t": (-2**7, 2**7 - 1), "uint16_t": (0, 2**16 - 1),
              "int16_t": (-2**15, 2**15 - 1), "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1),
              "uint64_t": (0, UINT64_MAX), "int64_t": (-2**63, 2**63 - 1)}

#: Per-field values that get deep into the handlers (a message is drawn all plausible, plausible but
#: for one field, or each field either way). Floats without an entry are plausible within ±1000 or NaN.
PLAUSIBLE = {
    "target_system": st.sampled_from([0, VEHICLE_IDS[0]]),
    "target_component": st.sampled_from([0, VEHICLE_IDS[1]]),
    "coordinate_frame": st.just(mavlink.MAV_FRAME_LOCAL_NED),
    "type_mask": st.just(ACCEL_ONLY_TYPE_MASK),
    "bottom_clearance": st.one_of(st.floats(0.0, 1500.0, width=32), st.sampled_from([-1.0, -1e-3, -3e38])),
    "tc1": st.just(0),
    "param_id": st.sampled_from([name.encode() for name in VEHICLE_PARAMS]),
    "name": st.sampled_from([b"in_target", b"ess", b"mode"]),
    "covariance": st.sampled_from([[0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01], [1.0, 0.5, 0, 0.5, 1.0, 0, 0, 0, 2.0]]),
    ("NAMED_VALUE_FLOAT", "value"): st.sampled_from([0.0, 0.5, 1.0]),
    ("VISION_SPEED_ESTIMATE", "x"): st.floats(-20.0, 20.0, width=32),
    ("VISION_SPEED_ESTIMATE", "y"): st.floats(-20.0, 20.0, width=32),
    ("VISION_SPEED_ESTIMATE", "z"): st.floats(-5.0, 5.0, width=32),
    "afx": st.floats(-2.0, 2.0, width=32),
    "afy": st.floats(-2.0, 2.0, width=32),
    "afz": st.floats(-2.0, 2.0, width=32),
}
PLAUSIBLE_FLOAT = st.one_of(st.floats(-1000.0, 1000.0, width=32), st.just(math.nan))
TIME_FIELDS = {"time_usec": 1, "usec": 1, "time_boot_ms": 1000}  # field -> microseconds per unit


@dataclass
class Sender:
    """Who sends and how wild, while one traffic sequence is drawn; its clock mostly steps forward."""

    ids: tuple[int, int]
    kinds: tuple[str, ...]
    max_time_us: int = UINT64_MAX
    reading_bound: float | None = None  # None: readings are any float32
    now_us: int = 0

    def timestamp(self, draw, us_per_unit: int, wire_max: int) -> int:
        how = draw(st.sampled_from(["forward", "forward", "forward", "same", "back", "jump"]))
        top = min(self.max_time_us // us_per_unit, wire_max)
        if how == "forward":
            self.now_us = min(self.now_us + 100_000 * draw(st.integers(0, 3)), top * us_per_unit)
        elif how == "back":
            return max(0, self.now_us - draw(st.integers(1, 10**7))) // us_per_unit
        elif how == "jump":
            return draw(st.one_of(st.sampled_from([0, top]), st.integers(0, top)))
        return self.now_us // us_per_unit

    def wild(self, kind: str, name: str, wire_type: str, length: int) -> st.SearchStrategy:
        if wire_type == "char":
            return st.binary(max_size=length)
        if wire_type != "float":
            scalar = st.integers(*INT_RANGES[wire_type])
        elif (kind, name) in READINGS and self.reading_bound is not None:
            bound = self.reading_bound
            scalar = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, bound, -bound]),
                               st.floats(-bound, bound, width=32))
        else:
            scalar = FLOAT32
        return st.lists(scalar, min_size=length, max_size=length) if length else scalar

    def plausible(self, kind: str, name: str, wire_type: str, length: int) -> st.SearchStrategy:
        chosen = PLAUSIBLE.get((kind, name), PLAUSIBLE.get(name))
        if chosen is not None:
            return chosen
        if wire_type == "float":
            return st.lists(PLAUSIBLE_FLOAT, min_size=length, max_size=length) if length else PLAUSIBLE_FLOAT
        return self.wild(kind, name, wire_type, length)


@st.composite
def message(draw, sender: Sender):
    """One valid message object of a :data:`KINDS` type and the ids it comes from."""
    kind = draw(st.sampled_from(sender.kinds))
    cls = MESSAGE_CLASSES[kind]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    fields = list(zip(cls.fieldnames, cls.fieldtypes))
    style = draw(st.sampled_from(["plausible", "plausible", "one_off", "one_off", "mixed"]))
    odd_one = draw(st.integers(0, len(fields))) if style == "one_off" else None  # len(fields): the source ids
    values = []
    for index, (name, wire_type) in enumerate(fields):
        if name in TIME_FIELDS and wire_type in ("uint64_t", "uint32_t"):
            values.append(sender.timestamp(draw, TIME_FIELDS[name], INT_RANGES[wire_type][1]))
            continue
        wild = index == odd_one if style == "one_off" else style == "mixed" and draw(st.booleans())
        make = sender.wild if wild else sender.plausible
        values.append(draw(make(kind, name, wire_type, lengths[name])))
    foreign = odd_one == len(fields) or (style == "mixed" and draw(st.booleans()))
    source = draw(st.tuples(st.integers(0, 255), st.integers(0, 255))) if foreign else sender.ids
    return cls(*values), source


@st.composite
def packet(draw, sender: Sender) -> bytes:
    """A valid packet: MAVLink 2, or now and then MAVLink 1 (message ids < 256 only)."""
    msg, (system, component) = draw(message(sender))
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.seq = draw(st.integers(0, 255))
    v1 = msg.id < 256 and draw(st.integers(0, 9)) == 0
    return bytes(msg.pack(mav, force_mavlink1=v1))


UNKNOWN_IDS = [i for i in (2, 3, 5, 200, 256, 1000, 9999, 60000, 2**24 - 1) if i not in mavlink.mavlink_map]


@st.composite
def mutated(draw, sender: Sender) -> bytes:
    """A valid packet, damaged."""
    data = bytearray(draw(packet(sender)))
    how = draw(st.sampled_from(["truncate", "bitflip", "insert", "delete", "crc", "unknown_id",
                                "incompat_flags", "length", "garbage_prefix"]))
    v2 = data[0] == mavlink.PROTOCOL_MARKER_V2
    if how == "truncate":
        return bytes(data[:draw(st.integers(0, len(data) - 1))])
    if how == "bitflip":
        for _ in range(draw(st.integers(1, 4))):
            data[draw(st.integers(0, len(data) - 1))] ^= 1 << draw(st.integers(0, 7))
    elif how == "insert":
        at = draw(st.integers(0, len(data)))
        data[at:at] = draw(st.binary(min_size=1, max_size=8))
    elif how == "delete":
        at = draw(st.integers(0, len(data) - 1))
        del data[at:at + draw(st.integers(1, 8))]
    elif how == "crc":
        crc = int.from_bytes(data[-2:], "little") ^ draw(st.integers(1, 0xFFFF))
        data[-2:] = crc.to_bytes(2, "little")
    elif how == "unknown_id" and v2:
        data[7:10] = draw(st.sampled_from(UNKNOWN_IDS)).to_bytes(3, "little")
    elif how == "incompat_flags" and v2:
        data[2] = draw(st.integers(1, 255))
    elif how == "length":
        data[1] = draw(st.integers(0, 255))
    else:
        data[:0] = draw(st.binary(min_size=1, max_size=16))
    return bytes(data)


@st.composite
def datagram(draw, sender: Sender) -> bytes:
    how = draw(st.sampled_from(["random", "valid", "valid", "valid", "mutated", "mutated", "concat"]))
    if how == "random":
        return draw(st.one_of(st.binary(max_size=300),
                              st.tuples(st.sampled_from([b"\xfd", b"\xfe"]), st.binary(max_size=300))
                              .map(b"".join)))
    if how == "valid":
        return draw(packet(sender))
    if how == "mutated":
        return draw(mutated(sender))
    parts = draw(st.lists(st.one_of(packet(sender), packet(sender), mutated(sender)), min_size=2, max_size=4))
    return b"".join(parts)


@dataclass
class Batch:
    """What arrives between two turns of the receiver's loop."""

    datagrams: list[bytes]
    dt_s: float  # sim time that passes before the batch is handled (vehicle side)
    state: np.ndarray  # truth (6,) given to the autopilot (vehicle side)


@st.composite
def traffic(draw, ids: tuple[int, int], kinds: tuple[str, ...], max_time_us: int = UINT64_MAX,
            reading_bound: float | None = None) -> list[Batch]:
    """Batches of datagrams from one sender."""
    sender = Sender(ids, kinds, max_time_us, reading_bound)
    batches = []
    for _ in range(draw(st.integers(1, 8))):
        datagrams = draw(st.lists(datagram(sender), max_size=8))
        dt_s = draw(st.sampled_from([0.0, 0.1, 0.5, 1.0, 1.5, 3.0]))
        state = np.array(draw(st.lists(st.floats(-1e5, 1e5), min_size=3, max_size=3))
                         + draw(st.lists(st.floats(-100.0, 100.0), min_size=3, max_size=3)))
        batches.append(Batch(datagrams, dt_s, state))
    return batches


@st.composite
def flight(draw, ticks: int, max_time_us: int = UINT64_MAX, reading_bound: float | None = None) -> list[Batch]:
    """A vehicle's regular readings (ALTITUDE and VISION_SPEED_ESTIMATE every 100 ms, plausible values),
    one batch per reading time, with fuzzed datagrams mixed in, replacing a reading or added to it."""
    sender = Sender(VEHICLE_IDS, TO_COMPANION, max_time_us, reading_bound)
    vehicle = mavlink.MAVLink(None, srcSystem=VEHICLE_IDS[0], srcComponent=VEHICLE_IDS[1])
    clearance, velocity = draw(st.floats(50.0, 800.0)), draw(st.lists(st.floats(-10.0, 10.0), min_size=3, max_size=3))
    batches = []
    for k in range(ticks):
        t_us = sender.now_us = k * 100_000
        readings = [vehicle.altitude_encode(t_us, 600.0, 600.0, 600.0, 600.0, math.nan, clearance).pack(vehicle),
                    vehicle.vision_speed_estimate_encode(t_us, *velocity, [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01])
                    .pack(vehicle)]
        datagrams = []
        for data in readings:
            how = draw(st.sampled_from(["keep"] * 8 + ["replace", "add"]))
            datagrams += [bytes(data)] if how == "keep" else [draw(datagram(sender))]
            if how == "add":
                datagrams.insert(draw(st.integers(0, len(datagrams))), bytes(data))
        batches.append(Batch(datagrams, 0.1, np.zeros(6)))
    return batches


# ---------------------------------------------------------------------------------------- sockets


def _wait_readable(fileno: int, timeout_s: float = 2.0) -> None:
    ready, _, _ = select.select([fileno], [], [], timeout_s)
    assert ready, "a datagram sent on 127.0.0.1 did not arrive"


def _receive_all(sock: socket.socket) -> list[bytes]:
    """Every datagram waiting on a non-blocking socket."""
    out = []
    while True:
        try:
            out.append(sock.recv(65536))
        except BlockingIOError:
            return out


def _decode_cleanly(datagrams: list[bytes]) -> list:
    """Decode what one side sent (a packet per datagram): each must be one valid, known message."""
    out = []
    for data in datagrams:
        parser = mavlink.MAVLink(None)
        messages = parser.parse_buffer(data) or []
        assert [m.get_type() for m in messages if m.get_type() == "BAD_DATA"] == [], data
        assert len(messages) == 1 and parser.buf_index == len(parser.buf), data
        out.append(messages[0])
    return out


def _udp_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    return sock


# ---------------------------------------------------------------------------------------- vehicle


class VehicleRig:
    """A vehicle endpoint and protocol, a sender socket playing the companion and a GCS capture."""

    def __init__(self, stack: contextlib.ExitStack):
        self.endpoint = UdpEndpoint("udpin:127.0.0.1:0", *VEHICLE_IDS, clock=lambda: 0.0, name="fuzzed link",
                                    peer_ids={COMPANION_IDS}, learn_peer=False)  # as sim.flight: the vehicle binds
        stack.callback(self.endpoint.close)
        self.gcs_capture = _udp_socket()
        stack.callback(self.gcs_capture.close)
        self.gcs = UdpEndpoint(f"udpout:127.0.0.1:{self.gcs_capture.getsockname()[1]}", *VEHICLE_IDS,
                               clock=lambda: 0.0, name="GCS output")
        stack.callback(self.gcs.close)
        self.sender = _udp_socket()
        stack.callback(self.sender.close)
        self.autopilot = Autopilot(U_MAX, setpoint_timeout_s=1.0)
        self.accepted: list[np.ndarray] = []
        accept = self.autopilot.accept_setpoint

        def counting_accept(time_s, u_ned):
            self.accepted.append(np.array(u_ned, dtype=float))
            accept(time_s, u_ned)

        self.autopilot.accept_setpoint = counting_accept
        self.vehicle = VehicleProtocol(self.endpoint, self.autopilot, COMPANION_IDS, VEHICLE_IDS, 0.1, gcs=self.gcs)

    def deliver(self, data: bytes) -> list:
        """Send one datagram to the vehicle and return what ``poll`` makes of it."""
        self.sender.sendto(data, ("127.0.0.1", self.endpoint.port))
        _wait_readable(self.endpoint.fileno())
        return self.endpoint.poll()


@contextlib.contextmanager
def vehicle_rig():
    with contextlib.ExitStack() as stack:
        yield VehicleRig(stack)


def _setpoint_acceptable(msg, last_stamp_ms: int, now_ms: int) -> bool:
    """The acceptance rule of ``sim.vehicle`` (its docstring): ids, addressee, frame, mask, finite values, and
    a stamp anchored to the vehicle's clock (at most 100 ms ahead, at most FS_SP_TIMEOUT = 1 s old, not
    older than the newest accepted)."""
    u = np.array([msg.afx, msg.afy, msg.afz], dtype=float)
    return ((msg.get_srcSystem(), msg.get_srcComponent()) == COMPANION_IDS
            and msg.target_system in (0, VEHICLE_IDS[0]) and msg.target_component in (0, VEHICLE_IDS[1])
            and msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED and msg.type_mask == ACCEL_ONLY_TYPE_MASK
            and bool(np.all(np.isfinite(u))) and msg.time_boot_ms <= now_ms + 100
            and now_ms - msg.time_boot_ms <= 1000 and msg.time_boot_ms >= last_stamp_ms)


def _assert_admissible(u) -> None:
    u = np.asarray(u)
    assert u.shape == (3,), u
    assert np.all(np.isfinite(u)), u
    assert np.linalg.norm(u) <= U_MAX + 1e-9, u


@FUZZ
@given(batches=traffic(COMPANION_IDS, TO_VEHICLE))
def test_vehicle_receive_path_survives_fuzz(batches):
    with vehicle_rig() as rig:
        t_s, last_stamp_ms, expected_accepts, heard_companion = 0.0, -1, 0, False
        for batch in batches:
            messages = []
            for data in batch.datagrams:
                bad_before = rig.endpoint.bad_packets
                got = rig.deliver(data)
                for msg in got:
                    assert msg.get_type() != "BAD_DATA" and not msg.get_type().startswith("UNKNOWN_")
                if data and not got:
                    assert rig.endpoint.bad_packets > bad_before, f"undecodable datagram not counted: {data!r}"
                messages += got
            t_s += batch.dt_s
            for msg in messages:
                if (msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                        and _setpoint_acceptable(msg, last_stamp_ms, round(t_s * 1000))):
                    expected_accepts += 1
                    last_stamp_ms = max(last_stamp_ms, msg.time_boot_ms)
            heard_companion |= expected_accepts > 0 or any(
                m.get_type() == "HEARTBEAT" and (m.get_srcSystem(), m.get_srcComponent()) == COMPANION_IDS
                for m in messages)
            rig.vehicle.handle_link(t_s, time.monotonic(), messages)
            # Only an accepted setpoint or a companion heartbeat binds the endpoint (sim.vehicle)
            assert (rig.endpoint.peer == rig.sender.getsockname()) if heard_companion else rig.endpoint.peer is None
            u, _ = rig.autopilot.command(t_s, batch.state)
            _assert_admissible(u)
            if rig.autopilot.setpoint is not None:
                _assert_admissible(rig.autopilot.setpoint)
            received = rig.endpoint.received["SET_POSITION_TARGET_LOCAL_NED"]
            assert len(rig.accepted) == expected_accepts
            assert len(rig.accepted) + sum(rig.vehicle.rejections.values()) == received
        # Whatever the vehicle answered (to its peer) and forwarded (to the GCS) is a valid packet.
        _decode_cleanly(_receive_all(rig.sender))
        forwarded = _decode_cleanly(_receive_all(rig.gcs_capture))
        assert all(m.get_type() in ("HEARTBEAT", "ODOMETRY", "NAMED_VALUE_FLOAT", "STATUSTEXT") for m in forwarded)
        event(f"vehicle: setpoints accepted {min(len(rig.accepted), 2)}+, rejected "
              f"{min(sum(rig.vehicle.rejections.values()), 2)}+, failsafe {rig.autopilot.failsafe_count > 0}")


# A few facts the fuzz relies on, stated outright so that they can fail.


def _setpoint(mav, stamp_ms=0, target=VEHICLE_IDS, frame=mavlink.MAV_FRAME_LOCAL_NED,
              type_mask=ACCEL_ONLY_TYPE_MASK, accel=(0.5, 0.0, 0.0)) -> bytes:
    nan = math.nan
    return bytes(mav.set_position_target_local_ned_encode(stamp_ms, *target, frame, type_mask,
                                                          nan, nan, nan, nan, nan, nan, *accel, nan, nan).pack(mav))


def _mav(ids) -> mavlink.MAVLink:
    return mavlink.MAVLink(None, srcSystem=ids[0], srcComponent=ids[1])


def test_vehicle_counts_a_wrong_crc_and_does_not_deliver_it():
    packet = bytearray(_setpoint(_mav(COMPANION_IDS)))
    packet[-2] ^= 0x5A
    with vehicle_rig() as rig:
        assert rig.deliver(bytes(packet)) == []
        assert rig.endpoint.bad_packets == 1 and rig.endpoint.peer is None
        assert rig.autopilot.setpoint is None


@pytest.mark.parametrize("corrupt", [
    pytest.param(lambda p: p[:9], id="truncated"),
    pytest.param(lambda p: b"\x00garbage" + p[:-1], id="garbage-then-truncated"),
    pytest.param(lambda p: p[:7] + (0xFFFFFF).to_bytes(3, "little") + p[10:], id="unknown-id"),
    pytest.param(lambda p: p[:2] + b"\x02" + p[3:], id="bad-incompat-flags"),
])
def test_vehicle_counts_other_bad_packets(corrupt):
    with vehicle_rig() as rig:
        assert rig.deliver(corrupt(_setpoint(_mav(COMPANION_IDS)))) == []
        assert rig.endpoint.bad_packets >= 1


def test_vehicle_decodes_every_packet_of_a_concatenated_datagram():
    mav = _mav(COMPANION_IDS)
    with vehicle_rig() as rig:
        got = rig.deliver(b"".join(_setpoint(mav, stamp_ms=k) for k in range(3)))
        assert [m.time_boot_ms for m in got] == [0, 1, 2] and rig.endpoint.bad_packets == 0


def test_vehicle_counts_rejected_setpoints_and_keeps_the_one_in_force():
    companion, foreign = _mav(COMPANION_IDS), _mav((1, 190))
    with vehicle_rig() as rig:
        def handle(t_s, data):
            rig.vehicle.handle_link(t_s, time.monotonic(), rig.deliver(data))

        handle(0.0, _setpoint(companion, stamp_ms=100, accel=(0.5, 0.0, 0.0)))
        np.testing.assert_allclose(rig.autopilot.setpoint, [0.5, 0.0, 0.0])
        handle(0.1, _setpoint(foreign, stamp_ms=200, accel=(-1.0, 0.0, 0.0)))
        assert rig.vehicle.rejections == {"from 1/190, not the companion": 1}
        for data in (_setpoint(companion, stamp_ms=300, target=(2, 1)),
                     _setpoint(companion, stamp_ms=300, frame=mavlink.MAV_FRAME_BODY_NED),
                     _setpoint(companion, stamp_ms=300, type_mask=0),
                     _setpoint(companion, stamp_ms=300, accel=(math.nan, 0.0, 0.0)),
                     _setpoint(companion, stamp_ms=300, accel=(math.inf, 0.0, 0.0)),
                     _setpoint(companion, stamp_ms=99)):
            handle(0.2, data)
        assert sum(rig.vehicle.rejections.values()) == 7 and rig.vehicle.rejections["non-finite acceleration"] == 2
        np.testing.assert_allclose(rig.autopilot.setpoint, [0.5, 0.0, 0.0])  # still the first one
        # Every rejection is announced (the first of each reason at least), to the companion and the GCS.
        # Texts over 50 characters arrive whole, in MAVLink 2 chunks.
        from dualnav.link.contract import StatustextAssembler

        assembler = StatustextAssembler()
        texts = [assembler.add(m) for m in _decode_cleanly(_receive_all(rig.sender)) if m.get_type() == "STATUSTEXT"]
        texts = [t for t in texts if t is not None]
        assert len(texts) == 6 and all(t.startswith("rejected setpoint") for t in texts)
        assert "rejected setpoint: frame 8 is not MAV_FRAME_LOCAL_NED (x1)" in texts
        # A huge but finite setpoint is accepted and clamped to U_max.
        handle(0.3, _setpoint(companion, stamp_ms=400, accel=(3e38, -3e38, 3e38)))
        _assert_admissible(rig.autopilot.command(0.3, np.zeros(6))[0])
        assert np.linalg.norm(rig.autopilot.setpoint) == pytest.approx(U_MAX)


def test_a_far_future_or_stale_setpoint_is_refused_and_raises_no_bar():
    """A setpoint stamped 0xFFFFFFFF ms (a hostile or broken sender with the companion's ids) is refused as
    ahead of the vehicle's clock, and the genuine setpoints after it are still flown; a setpoint answering a
    reading older than FS_SP_TIMEOUT (a companion's backlog after a stall) is refused as stale."""
    companion = _mav(COMPANION_IDS)
    with vehicle_rig() as rig:
        def handle(t_s, data):
            rig.vehicle.handle_link(t_s, time.monotonic(), rig.deliver(data))

        handle(10.0, _setpoint(companion, stamp_ms=10_000, accel=(0.5, 0.0, 0.0)))
        handle(10.1, _setpoint(companion, stamp_ms=0xFFFFFFFF, accel=(-2.0, 0.0, 0.0)))
        handle(10.2, _setpoint(companion, stamp_ms=10_200, accel=(0.25, 0.0, 0.0)))
        np.testing.assert_allclose(rig.autopilot.setpoint, [0.25, 0.0, 0.0])
        handle(12.0, _setpoint(companion, stamp_ms=10_900, accel=(1.0, 0.0, 0.0)))  # answers a reading 1.1 s old
        np.testing.assert_allclose(rig.autopilot.setpoint, [0.25, 0.0, 0.0])
        assert rig.vehicle.rejections == {"stamped ahead of the vehicle's clock": 1,
                                          "stamped longer ago than FS_SP_TIMEOUT": 1}
        assert rig.vehicle.companion.last_setpoint_stamp_ms == 10_200


def test_a_second_companion_endpoint_never_takes_the_link_while_the_first_is_alive():
    """Only an accepted heartbeat or setpoint binds the companion endpoint; the same ids from another socket are
    refused (whatever they carry: heartbeat, setpoint, an arrival diagnostic), counted and reported, until
    the bound one has been silent for FS_HB_TIMEOUT; a rejected setpoint never binds."""
    companion = _mav(COMPANION_IDS)
    with vehicle_rig() as rig, contextlib.closing(_udp_socket()) as intruder:
        def handle(t_s, data, sock=None):
            (sock or rig.sender).sendto(data, ("127.0.0.1", rig.endpoint.port))
            _wait_readable(rig.endpoint.fileno())
            rig.vehicle.handle_link(t_s, time.monotonic(), rig.endpoint.poll())

        heartbeat = bytes(companion.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                     mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                     mavlink.MAV_STATE_ACTIVE).pack(companion))
        handle(0.0, _setpoint(companion, stamp_ms=5_000), sock=intruder)  # rejected (ahead of the clock): no bind
        assert rig.endpoint.peer is None
        handle(0.0, heartbeat)
        assert rig.endpoint.peer == rig.sender.getsockname()
        handle(0.1, _setpoint(companion, stamp_ms=100, accel=(0.5, 0.0, 0.0)))
        arrived = bytes(companion.named_value_float_encode(200, b"in_target", 1.0).pack(companion))
        for data in (heartbeat, _setpoint(companion, stamp_ms=200, accel=(-1.0, 0.0, 0.0)), arrived):
            handle(0.2, data, sock=intruder)
        assert rig.endpoint.peer == rig.sender.getsockname()
        np.testing.assert_allclose(rig.autopilot.setpoint, [0.5, 0.0, 0.0])
        assert not rig.vehicle.companion.in_target and rig.vehicle.companion.heartbeat_count == 1
        assert dict(rig.vehicle.foreign_endpoint) == {"HEARTBEAT": 1, "SET_POSITION_TARGET_LOCAL_NED": 1,
                                                      "NAMED_VALUE_FLOAT": 1}
        handle(5.2, heartbeat, sock=intruder)  # the bound one silent for 5.1 s > FS_HB_TIMEOUT: it may bind
        assert rig.endpoint.peer == intruder.getsockname() and rig.vehicle.companion.heartbeat_count == 2


def test_an_endpoint_bound_before_the_flight_expires_in_wall_time():
    """Before the flight starts the sim clock stands still (t = 0): one heartbeat from an intruder, bound
    then, used to stay "alive" for ever and lock the genuine companion out (the flight never started).
    Silence is timed in wall time too: after FS_HB_TIMEOUT of it the genuine companion binds."""
    companion = _mav(COMPANION_IDS)
    heartbeat = bytes(companion.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                                 0, 0, mavlink.MAV_STATE_ACTIVE).pack(companion))
    with vehicle_rig() as rig, contextlib.closing(_udp_socket()) as intruder:
        def handle(wall_s, sock):
            sock.sendto(heartbeat, ("127.0.0.1", rig.endpoint.port))
            _wait_readable(rig.endpoint.fileno())
            rig.vehicle.handle_link(0.0, wall_s, rig.endpoint.poll())

        handle(100.0, intruder)
        assert rig.endpoint.peer == intruder.getsockname()
        handle(104.9, rig.sender)  # the intruder silent for 4.9 s of wall time: still refused
        assert rig.endpoint.peer == intruder.getsockname() and dict(rig.vehicle.foreign_endpoint) == {"HEARTBEAT": 1}
        handle(105.1, rig.sender)  # 5.1 s > FS_HB_TIMEOUT, though the sim clock has not moved
        assert rig.endpoint.peer == rig.sender.getsockname() and rig.vehicle.companion.heartbeat_count == 2


# ---------------------------------------------------------------------------------------- companion


@functools.lru_cache(maxsize=1)
def _detour():
    mission = load_mission("detour").with_overrides(filter__n_particles=200, filter__n_particles_acquisition=200)
    return mission, load_map("detour")


class CompanionRig:
    """A companion link and service; ``vehicle`` is the socket it talks to (sends fuzz, captures output)."""

    def __init__(self, stack: contextlib.ExitStack, readings_wait_s: float = 0.0):
        self.vehicle = _udp_socket()
        stack.callback(self.vehicle.close)
        self.link = CompanionLink(f"udpout:127.0.0.1:{self.vehicle.getsockname()[1]}",
                                  *COMPANION_IDS, vehicle_ids=VEHICLE_IDS)
        stack.callback(self.link.close)
        mission, terrain = _detour()
        self.mission = mission
        self.service = CompanionService(mission, terrain, self.link, policy_name="alpha")
        self.service.ticker.wait_s = readings_wait_s
        # The vehicle has no mission (what the sim's vehicle answers to the companion's download).
        vehicle_mav = mavlink.MAVLink(None, srcSystem=VEHICLE_IDS[0], srcComponent=VEHICLE_IDS[1])
        self.service.vehicle_mission.start(0.0)
        count = vehicle_mav.mission_count_encode(*COMPANION_IDS, 0, 0)
        self.service.handle(mavlink.MAVLink(None).parse_buffer(count.pack(vehicle_mav))[0])
        assert self.service.mission_ready
        self.link.send_heartbeat()  # the companion speaks first (udpout), so the vehicle learns its address
        _wait_readable(self.vehicle.fileno())
        hello, self.companion_addr = self.vehicle.recvfrom(65536)
        assert [m.get_type() for m in _decode_cleanly([hello])] == ["HEARTBEAT"]
        self.setpoints: list = []

    def deliver(self, data: bytes) -> list:
        """Send one datagram to the companion and return what ``drain`` makes of it."""
        self.vehicle.sendto(data, self.companion_addr)
        _wait_readable(self.link.conn.port.fileno())
        return self.link.drain()

    def step(self, messages: list) -> None:
        """One turn of ``CompanionService.run``'s loop over ``messages`` (as run() does it: decide after
        every message that brought a new measurement time, then once more if a tick is waiting)."""
        for msg in messages:
            if self.service.handle(msg):
                self.service._after_measurements()
        if self.service.ticker.waiting_since is not None:
            self.service._after_measurements()

    def captured(self) -> list:
        """What the companion sent since the last call (each a valid packet); setpoints are checked."""
        messages = _decode_cleanly(_receive_all(self.vehicle))
        for msg in messages:
            assert (msg.get_srcSystem(), msg.get_srcComponent()) == COMPANION_IDS
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                assert (msg.target_system, msg.target_component) == VEHICLE_IDS
                assert msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
                assert msg.type_mask == ACCEL_ONLY_TYPE_MASK
                _assert_admissible(np.array([msg.afx, msg.afy, msg.afz], dtype=float))
                if self.setpoints:
                    assert msg.time_boot_ms >= self.setpoints[-1].time_boot_ms
                self.setpoints.append(msg)
        return messages


@contextlib.contextmanager
def companion_rig(readings_wait_s: float = 0.0):
    with contextlib.ExitStack() as stack:
        yield CompanionRig(stack, readings_wait_s)


def _fuzz_companion(batches: list[Batch], wait: float) -> None:
    with companion_rig(readings_wait_s=wait) as rig:
        for batch in batches:
            messages = []
            for data in batch.datagrams:
                got = rig.deliver(data)
                assert all(m.get_type() != "BAD_DATA" for m in got)
                messages += got
            rig.step(messages)
            rig.captured()
            _assert_admissible(rig.service.u_cmd)
        assert len(rig.setpoints) == rig.service.stats.setpoints_sent
        counts = rig.service.estimator.counts
        event(f"companion: altimeter updates {min(counts.altimeter_updates, 3)}+, "
              f"velocity updates {min(counts.velocity_updates, 3)}+, "
              f"control steps {min(rig.service.stats.control_steps, 2)}+")


@FUZZ
@given(batches=traffic(VEHICLE_IDS, TO_COMPANION), wait=st.sampled_from([0.0, 0.0, 0.25]))
def test_companion_receive_path_survives_fuzz(batches, wait):
    """Every value the wire can carry."""
    _fuzz_companion(batches, wait)


@settings(FUZZ, max_examples=40)
@given(batches=flight(ticks=40))
def test_companion_flight_with_fuzz_mixed_in_survives(batches):
    """Some seconds of regular readings (several control steps) with fuzz mixed in."""
    _fuzz_companion(batches, 0.0)


def _altitude(mav, t_us: int, clearance_m: float) -> bytes:
    return bytes(mav.altitude_encode(t_us, 600.0, 600.0, 600.0, 600.0, math.nan, clearance_m).pack(mav))


def _velocity(mav, t_us: int, v=(0.0, 0.0, 0.0), cov=(0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01)) -> bytes:
    return bytes(mav.vision_speed_estimate_encode(t_us, *v, list(cov)).pack(mav))


def _echo(mav, t_ms: int, accel) -> bytes:
    nan = math.nan
    return bytes(mav.position_target_local_ned_encode(t_ms, mavlink.MAV_FRAME_LOCAL_NED, ACCEL_ONLY_TYPE_MASK,
                                                      nan, nan, nan, nan, nan, nan, *accel, nan, nan).pack(mav))


def test_companion_counts_a_wrong_crc_and_does_not_deliver_it():
    packet = bytearray(_altitude(_mav(VEHICLE_IDS), 0, 400.0))
    packet[-1] ^= 0xA5
    with companion_rig() as rig:
        assert rig.deliver(bytes(packet)) == []
        assert rig.link.bad_packets == 1


def test_companion_ignores_foreign_and_stale_readings_and_answers_the_vehicle():
    vehicle, stranger = _mav(VEHICLE_IDS), _mav((1, 2))
    with companion_rig(readings_wait_s=0.25) as rig:
        rig.step(rig.deliver(_altitude(stranger, 0, 400.0)) + rig.deliver(_velocity(stranger, 0)))
        assert rig.service.estimator.counts.altimeter_updates == 0 and rig.captured() == []
        # The tick at t = 0 is decided once both of its readings are in: one admissible setpoint.
        rig.step(rig.deliver(_altitude(vehicle, 0, 400.0)))
        assert rig.service.stats.control_steps == 0 and rig.captured() == []
        rig.step(rig.deliver(_velocity(vehicle, 0)))
        counts = rig.service.estimator.counts
        assert counts.altimeter_updates == 1 and counts.velocity_updates == 1
        assert rig.service.stats.control_steps == 1
        rig.captured()
        assert [m.time_boot_ms for m in rig.setpoints] == [0]
        # Between ticks each new reading time is answered with the setpoint in force, stamped with it.
        rig.step(rig.deliver(_altitude(vehicle, 100_000, 400.0) + _velocity(vehicle, 100_000)))
        rig.captured()
        assert [m.time_boot_ms for m in rig.setpoints] == [0, 100] and rig.service.stats.control_steps == 1
        # A repeated and an older reading are counted as stale and change nothing.
        rig.step(rig.deliver(_altitude(vehicle, 100_000, 400.0) + _velocity(vehicle, 50_000)))
        assert counts.stale_measurements == 2 and counts.altimeter_updates == 2
        assert rig.captured() == []


@pytest.mark.parametrize("reading", [
    pytest.param(lambda mav: _altitude(mav, 100_000, math.nan), id="altitude-nan"),
    pytest.param(lambda mav: _altitude(mav, 100_000, -3e38), id="altitude-negative"),
    pytest.param(lambda mav: _altitude(mav, 100_000, 1e6), id="altitude-1e6"),
    pytest.param(lambda mav: _velocity(mav, 100_000, v=(math.inf, 0.0, 0.0)), id="velocity-inf"),
    pytest.param(lambda mav: _velocity(mav, 100_000, cov=(3e38,) * 9), id="velocity-singular-cov"),
    pytest.param(lambda mav: _velocity(mav, 100_000, cov=(3e38, 0, 0, 0, 3e38, 0, 0, 0, 3e38)), id="velocity-huge-cov"),
    pytest.param(lambda mav: _echo(mav, 50, (math.nan, 0.0, 0.0)), id="echo-nan"),
    pytest.param(lambda mav: _echo(mav, 50, (1e6, 0.0, 0.0)), id="echo-1e6"),
])
def test_companion_keeps_its_setpoints_admissible_after_an_extreme_reading(reading):
    vehicle = _mav(VEHICLE_IDS)
    with companion_rig() as rig:
        rig.step(rig.deliver(_altitude(vehicle, 0, 400.0) + _velocity(vehicle, 0)))
        rig.step(rig.deliver(reading(vehicle)))
        for k in range(2, 12):  # on to the next control tick and past it
            rig.step(rig.deliver(_altitude(vehicle, k * 100_000, 400.0) + _velocity(vehicle, k * 100_000)))
        rig.captured()
        assert rig.service.stats.control_steps == 2 and len(rig.setpoints) == rig.service.stats.setpoints_sent


# Reproducers of the bugs the fuzz found, kept as regression tests.


def _replay(datagrams: list[bytes]) -> None:
    """Deliver each datagram as one turn of the companion's loop; check what it sent."""
    with companion_rig() as rig:
        for data in datagrams:
            rig.step(rig.deliver(data))
        rig.captured()
        assert len(rig.setpoints) == rig.service.stats.setpoints_sent


def test_companion_survives_a_timestamp_beyond_uint32_milliseconds():
    _replay([_altitude(_mav(VEHICLE_IDS), 2**32 * 1000, 400.0)])


@pytest.mark.parametrize("datagrams", [
    pytest.param(lambda mav: [_altitude(mav, 0, 3e38)], id="altitude-3e38"),
    pytest.param(lambda mav: [_velocity(mav, 0, v=(3e38, 0.0, 0.0))], id="velocity-3e38"),
    pytest.param(lambda mav: [_echo(mav, 0, (3e38, 3e38, 3e38)), _altitude(mav, 1_000_000, 400.0)], id="echo-3e38"),
])
def test_companion_survives_a_huge_reading(datagrams):
    _replay(datagrams(_mav(VEHICLE_IDS)))


def test_companion_survives_a_huge_velocity_then_a_normal_one():
    vehicle = _mav(VEHICLE_IDS)
    _replay([_velocity(vehicle, 0), _velocity(vehicle, 100_000, v=(1e30, 0.0, 0.0)), _velocity(vehicle, 200_000)])
