"""The link-fault layer: each fault does what the module docstring says, at the rates asked for,
reproducibly, and the streams of different packet classes do not disturb one another."""

import os

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from dualnav.link.datagram import parse_datagram
from dualnav.missions import ChannelFaultSpec
from dualnav.sim.link_faults import FaultyChannel, burst_schedule, decide, packet_class


class _Sink:
    def __init__(self):
        self.packets = []

    def write(self, data):
        self.packets.append(bytes(data))


def _packets(kind: str, n: int) -> list[bytes]:
    """``n`` distinct valid packets: setpoints (timed) or heartbeats."""
    mav = mavlink.MAVLink(_Sink(), 1, 191)
    for k in range(n):
        if kind == "timed":
            mav.send(mav.set_position_target_local_ned_encode(k, 1, 1, 1, 3135, *[0.0] * 6, 0.1, 0.0, 0.0, 0.0, 0.0))
        elif kind == "mission":
            mav.send(mav.mission_request_list_encode(1, 1, 0))
        elif kind == "other":
            mav.send(mav.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
        else:
            mav.send(mav.heartbeat_encode(18, 8, 0, 0, 4))
    return mav.file.packets


def _run(spec: ChannelFaultSpec, packets, seed=1, dt=0.01):
    ch = FaultyChannel(spec, np.random.default_rng(seed))
    out = []
    for k, p in enumerate(packets):
        ch.submit(k * dt, p, meta=k)
        out += [(k * dt, m, c) for _, m, c in ch.due(k * dt)]
    out += [(np.inf, m, c) for _, m, c in ch.due(np.inf)]
    return ch, out


def test_perfect_channel_delivers_everything_at_once_in_order():
    ch, out = _run(ChannelFaultSpec(), _packets("timed", 50))
    assert [m for _, m, _ in out] == list(range(50))
    assert all(t < np.inf for t, _, _ in out) and ch.counts["packets"] == 50 and ch.summary()["loss_fraction"] == 0


def test_independent_loss_rate():
    ch, out = _run(ChannelFaultSpec(loss_pct=20.0), _packets("timed", 20000))
    fraction = ch.counts["dropped_loss"] / 20000
    assert abs(fraction - 0.20) < 4 * np.sqrt(0.2 * 0.8 / 20000)  # 4 sigma
    assert len(out) == 20000 - ch.counts["dropped_loss"]


def test_bursts_in_time_rate_and_mean_duration():
    """Packets every 10 ms for 2000 s: lost 10 % of the time, in bursts of 200 ms on average."""
    spec = ChannelFaultSpec(burst_loss_pct=10.0, burst_ms=200.0)
    packets = _packets("timed", 1)
    ch = FaultyChannel(spec, np.random.default_rng(5))
    n = 200_000
    lost = np.zeros(n, dtype=bool)
    for k in range(n):
        before = ch.counts["dropped_burst"]
        ch.submit(k * 0.01, packets[0])
        lost[k] = ch.counts["dropped_burst"] > before
        ch.due(k * 0.01)
    assert abs(lost.mean() - 0.10) < 0.015
    edges = np.flatnonzero(np.diff(np.concatenate([[0], lost.astype(int), [0]])))
    durations_s = (edges[1::2] - edges[::2]) * 0.01
    assert durations_s.mean() == pytest.approx(0.2, rel=0.15)
    with pytest.raises(ValueError):
        burst_schedule(np.random.default_rng(0), 1.0, 0.2, 10.0)


def test_a_burst_hits_every_class_alike():
    spec = ChannelFaultSpec(burst_loss_pct=30.0, burst_ms=500.0)
    ch = FaultyChannel(spec, np.random.default_rng(2))
    timed, beat = _packets("timed", 1)[0], _packets("heartbeat", 1)[0]
    for k in range(5000):
        t = k * 0.01
        before = ch.counts["dropped_burst"]
        ch.submit(t, timed)
        ch.submit(t, beat)
        assert ch.counts["dropped_burst"] - before in (0, 2)  # both or neither
    assert ch.counts["dropped_burst"] > 0


def test_latency_jitter_bounds_and_order_within_a_class():
    spec = ChannelFaultSpec(latency_ms=100.0, jitter_ms=50.0)
    ch = FaultyChannel(spec, np.random.default_rng(3))
    packets = _packets("timed", 400)
    released = []
    for k, p in enumerate(packets):
        ch.submit(k * 0.01, p, meta=k)
    t = 0.0
    while ch.queued:
        t = ch.next_release_s
        released += [(t, m) for _, m, _ in ch.due(t)]
    order = [m for _, m in released]
    assert order == sorted(order)  # jitter alone does not reorder
    delays = np.array([t - m * 0.01 for t, m in released])
    assert delays.min() >= 0.05 - 1e-9 and delays.max() <= 0.15 + 0.15  # FIFO can add to the jitter
    assert np.median(delays) == pytest.approx(0.1, abs=0.03)


def test_reordering_lets_later_packets_overtake():
    spec = ChannelFaultSpec(reorder_pct=20.0, reorder_ms=50.0)
    ch, out = _run(spec, _packets("timed", 1000))
    order = [m for _, m, _ in out]
    assert sorted(order) == list(range(1000)) and order != list(range(1000))
    assert ch.counts["reordered"] == pytest.approx(200, abs=60)


def test_duplication_and_corruption():
    packets = _packets("timed", 2000)
    ch, out = _run(ChannelFaultSpec(duplicate_pct=10.0, corrupt_pct=10.0), packets)
    assert len(out) == 2000 + ch.counts["duplicated"]
    assert ch.counts["duplicated"] == pytest.approx(200, abs=60)
    corrupted = [c for _, _, c in out]
    assert sum(corrupted) == pytest.approx(ch.counts["corrupted"] * (1 + 0.1), abs=30)
    ch2 = FaultyChannel(ChannelFaultSpec(corrupt_pct=100.0), np.random.default_rng(0))
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    for p in packets[:200]:
        ch2.submit(0.0, p)
    bad = 0
    for data, _, corrupted in ch2.due(0.0):
        assert corrupted
        result = parse_datagram(parser, data)
        bad += result.bad + len(result.signature_rejections)
    assert bad >= 195  # one flipped bit: the CRC (or the framing) catches nearly all


def test_outage_drops_everything_in_its_window():
    spec = ChannelFaultSpec(outages=((1.0, 0.5),))
    ch = FaultyChannel(spec, np.random.default_rng(0))
    packets = _packets("timed", 300)
    delivered = []
    for k, p in enumerate(packets):
        t = k * 0.01
        ch.submit(t, p, meta=t)
        delivered += [m for _, m, _ in ch.due(t)]
    assert all(not 1.0 <= t < 1.5 for t in delivered)
    assert ch.counts["dropped_outage"] == 50 and len(delivered) == 250


def _fates_with_others_interleaved(spec, seed, packets, interleaved, every):
    """Which of ``packets`` (sent 10 ms apart) get through a seeded channel, in delivery order, when every
    ``every``-th one is followed by a packet of ``interleaved`` (0: none)."""
    ch = FaultyChannel(spec, np.random.default_rng(seed))
    for k, p in enumerate(packets):
        ch.submit(k * 0.01, p, meta=k)
        if every and k % every == 0:
            ch.submit(k * 0.01, interleaved[k], meta=None)
    return [m for _, m, _ in ch.due(np.inf) if m is not None]


def test_same_seed_same_fates_and_classes_do_not_disturb_each_other():
    spec = ChannelFaultSpec(loss_pct=30.0, burst_loss_pct=5.0, jitter_ms=20.0, latency_ms=30.0)
    timed = _packets("timed", 500)
    beats = _packets("heartbeat", 500)
    assert packet_class(timed[0]) == "timed" and packet_class(beats[0]) == "heartbeat"

    def fates(interleave_every):
        return _fates_with_others_interleaved(spec, 42, timed, beats, interleave_every)

    assert fates(0) == fates(0)
    assert fates(0) == fates(7) == fates(3)  # heartbeats draw from their own stream


def test_mission_packets_draw_from_their_own_stream():
    """The companion's mission downloads run on its wall clock: however many go by, the fates of the other
    non-timed packets (its Offboard request, its texts) stay the same."""
    spec = ChannelFaultSpec(loss_pct=30.0, jitter_ms=20.0, latency_ms=30.0)
    others, missions = _packets("other", 300), _packets("mission", 300)
    assert packet_class(others[0]) == "other" and packet_class(missions[0]) == "mission"

    def fates(interleave_every):
        return _fates_with_others_interleaved(spec, 7, others, missions, interleave_every)

    assert fates(0) == fates(5) == fates(2)


def test_decide_is_pure_and_follows_the_order_of_the_steps():
    spec = ChannelFaultSpec(loss_pct=50.0, latency_ms=10.0, jitter_ms=10.0, outages=((0.0, 1.0),))
    u = np.array([0.9, 0.1, 0.5, 0.9, 0.5, 0.9, 0.9])
    assert decide(spec, 0.5, 20, u, True).drop == "outage"
    assert decide(spec, 1.5, 20, u, True).drop == "burst"
    assert decide(spec, 1.5, 20, u, False).drop == "loss"  # u[1] = 0.1 < 0.5
    u[1] = 0.9
    d = decide(spec, 1.5, 20, u, False)
    assert d.drop is None and d.delay_s == pytest.approx(0.010) and not d.duplicate and d.corrupt_bit is None
