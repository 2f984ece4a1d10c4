"""The link-fault layer: what a real telemetry link does to packets, seeded and in sim time.

One :class:`FaultyChannel` per direction sits between the vehicle's UDP socket and the wire
(:class:`sim.mavlink_endpoint.UdpEndpoint`): outgoing packets pass through the ``to_companion``
channel before ``sendto``, incoming datagrams through the ``to_vehicle`` channel after ``recvfrom``.
The sockets stay real (UDP on 127.0.0.1); the ``.tlog`` records what the vehicle sent (before the
channel) and what it received (after it), and the channel counts what it did.

Each packet submitted at time ``t`` meets, in this order:

1. a scheduled outage ``start <= t < start + duration``: dropped;
2. a burst (the simple Gilbert-Elliott model in time: every packet lost in the bad state, none in
   the good one): the channel alternates good and bad periods with exponential durations, mean
   ``T_B = burst_ms`` for bad ones and ``T_G = T_B (1 - pi_B) / pi_B`` for good ones, so that the
   link is bad a fraction ``pi_B = burst_loss_pct / 100`` of the time (:func:`burst_schedule`):
   dropped while bad. The bursts are a function of time alone, drawn from their own stream: they
   hit every packet in their window, whatever its kind (a radio fade does not pick its victims),
   and a 200 ms burst costs a 10 Hz stream two readings and a 1 Hz heartbeat stream at most one;
3. independent loss with probability ``loss``: dropped;
4. corruption with probability ``corrupt``: one uniformly chosen bit is flipped (the receiver's CRC
   check then rejects it);
5. delay ``latency + jitter (2 U - 1)``, clipped at 0; packets of a class (below) leave in the
   order they came (``release_k = max(t_k + delay_k, release_{k-1})``: jitter alone does not
   reorder a stream, as on a serial radio) unless
6. reordering, with probability ``reorder``, holds the packet an extra ``reorder_ms`` and exempts it
   from the order, so that later packets overtake it;
7. duplication with probability ``duplicate``: a second copy leaves right after the first.

Determinism: every packet consumes exactly seven uniforms, and packets are drawn from separate
streams by class (see :func:`packet_class`): messages stamped with sim time (sensor readings,
setpoints, estimates, diagnostics), heartbeats, the mission protocol, and the rest; the bursts from a
stream of their own. The companion sends heartbeats, status texts and mission downloads on its own wall clock as
well, so their number differs from run to run; separate
streams, and first-in first-out order kept per class, keep that from shifting the fate or the
timing of the stamped messages, and a lockstep flight with faults is reproducible. (So jitter can
let a heartbeat overtake a setpoint, but never one setpoint another.)
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from dualnav.link.datagram import mavlink_msgid
from dualnav.missions import ChannelFaultSpec

__all__ = ["FaultyChannel", "packet_class", "burst_schedule", "mavlink_msgid", "SIM_TIMED_MSGIDS",
           "ChannelDecision", "decide"]

#: Message ids stamped with sim time: ALTITUDE, LOCAL_POSITION_NED, VISION_SPEED_ESTIMATE,
#: SET_POSITION_TARGET_LOCAL_NED, POSITION_TARGET_LOCAL_NED, ODOMETRY, NAMED_VALUE_FLOAT.
SIM_TIMED_MSGIDS = frozenset({141, 32, 103, 84, 85, 331, 251})
#: The mission protocol's ids: MISSION_ITEM, _REQUEST, _SET_CURRENT, _CURRENT, _REQUEST_LIST, _COUNT,
#: _CLEAR_ALL, _ITEM_REACHED, _ACK, _REQUEST_INT, _ITEM_INT.
MISSION_MSGIDS = frozenset({39, 40, 41, 42, 43, 44, 45, 46, 47, 51, 73})
_HEARTBEAT = 0
#: The stream classes, in the order of their random streams (``mission`` was added last, so the others keep theirs).
PACKET_CLASSES = ("timed", "heartbeat", "other", "mission")


def packet_class(packet: bytes) -> str:
    """``"timed"`` (stamped with sim time), ``"heartbeat"``, ``"mission"`` (the companion refreshes its copy of
    the mission on its wall clock, so how many of these go by differs from run to run) or ``"other"``: which
    random stream it draws from."""
    msgid = mavlink_msgid(packet)
    if msgid in SIM_TIMED_MSGIDS:
        return "timed"
    if msgid in MISSION_MSGIDS:
        return "mission"
    return "heartbeat" if msgid == _HEARTBEAT else "other"


def burst_schedule(rng: np.random.Generator, burst_fraction: float, mean_burst_s: float, until_s: float,
                   start_s: float = 0.0, bursts: list | None = None) -> list[tuple[float, float]]:
    """Bad periods ``[(start, end), ...]`` of the alternating good/bad process up to ``until_s``:
    good periods ``~ Exp(T_G)``, ``T_G = T_B (1 - pi_B) / pi_B``, bad ones ``~ Exp(T_B)``; starts good
    at ``start_s``. Extends ``bursts`` (its last end is where the process stands) if given."""
    bursts = [] if bursts is None else bursts
    if burst_fraction <= 0.0:
        return bursts
    if not 0.0 < burst_fraction < 1.0 or mean_burst_s <= 0.0:
        raise ValueError(f"burst fraction {burst_fraction} and duration {mean_burst_s}: need 0 < fraction < 1, "
                         "duration > 0")
    mean_good_s = mean_burst_s * (1.0 - burst_fraction) / burst_fraction
    t = bursts[-1][1] if bursts else start_s
    while t <= until_s:
        begin = t + rng.exponential(mean_good_s)
        t = begin + rng.exponential(mean_burst_s)
        bursts.append((begin, t))
    return bursts


@dataclass(frozen=True)
class ChannelDecision:
    """The fate of one packet: dropped (and why), or delivered after ``delay_s`` (possibly altered)."""

    drop: str | None  # "outage", "burst", "loss" or None
    delay_s: float = 0.0
    reordered: bool = False
    corrupt_bit: int | None = None  # index of the flipped bit
    duplicate: bool = False


def decide(spec: ChannelFaultSpec, t_s: float, n_bytes: int, u: np.ndarray, in_burst: bool) -> ChannelDecision:
    """The fate of one packet of ``n_bytes`` submitted at ``t_s``, from seven uniforms ``u`` (``u[0]``
    is spare) and whether ``t_s`` falls in a burst (pure: the module docstring gives the order)."""
    if any(start <= t_s < start + duration for start, duration in spec.outages):
        return ChannelDecision("outage")
    if in_burst:
        return ChannelDecision("burst")
    if u[1] < spec.loss_pct / 100.0:
        return ChannelDecision("loss")
    corrupt_bit = int(u[2] * n_bytes * 8) if u[3] < spec.corrupt_pct / 100.0 and n_bytes > 0 else None
    delay_s = max(0.0, (spec.latency_ms + spec.jitter_ms * (2.0 * u[4] - 1.0)) / 1000.0)
    reordered = u[5] < spec.reorder_pct / 100.0
    if reordered:
        delay_s += spec.reorder_ms / 1000.0
    return ChannelDecision(None, delay_s, reordered, corrupt_bit, u[6] < spec.duplicate_pct / 100.0)


class FaultyChannel:
    """One direction of the link: ``submit`` packets as they are sent, ``due`` hands back those whose
    time has come, in delivery order. ``counts`` says what the channel did (for ``summary.json``)."""

    def __init__(self, spec: ChannelFaultSpec, rng: np.random.Generator, name: str = "channel"):
        self.spec = spec
        self.name = name
        # timed, heartbeat, other, the bursts, then mission (spawned later: the first four keep their streams)
        *class_rngs, self._burst_rng = rng.spawn(4)
        class_rngs += rng.spawn(1)
        self._rngs = dict(zip(PACKET_CLASSES, class_rngs))
        self._bursts: list[tuple[float, float]] = []
        self._burst_index = 0
        #: (release, order, packet, (meta, corrupted))
        self._queue: list[tuple[float, int, bytes, tuple[object, bool]]] = []
        self._order = 0
        self._last_in_order_s = {c: -math.inf for c in PACKET_CLASSES}
        self.counts: Counter[str] = Counter()

    def submit(self, t_s: float, packet: bytes, meta=None) -> None:
        """Pass one packet (sent or received at ``t_s``) into the channel; ``meta`` travels with it."""
        cls = packet_class(packet)
        u = self._rngs[cls].random(7)
        d = decide(self.spec, t_s, len(packet), u, self.in_burst(t_s))
        self.counts["packets"] += 1
        if d.drop is not None:
            self.counts[f"dropped_{d.drop}"] += 1
            return
        if d.corrupt_bit is not None:
            data = bytearray(packet)
            data[d.corrupt_bit // 8] ^= 1 << (d.corrupt_bit % 8)
            packet = bytes(data)
            self.counts["corrupted"] += 1
        release = t_s + d.delay_s
        if d.reordered:
            self.counts["reordered"] += 1
        else:
            release = max(release, self._last_in_order_s[cls])
            self._last_in_order_s[cls] = release
        if d.delay_s > 0:
            self.counts["delayed"] += 1
        copies = 2 if d.duplicate else 1
        if d.duplicate:
            self.counts["duplicated"] += 1
        for _ in range(copies):
            heapq.heappush(self._queue, (release, self._order, packet, (meta, d.corrupt_bit is not None)))
            self._order += 1

    def in_burst(self, t_s: float) -> bool:
        """Does ``t_s`` fall in a burst? (Times asked for must not decrease by more than a burst.)"""
        if self.spec.burst_loss_pct <= 0.0:
            return False
        burst_schedule(self._burst_rng, self.spec.burst_loss_pct / 100.0, self.spec.burst_ms / 1000.0, t_s,
                       bursts=self._bursts)
        while self._burst_index < len(self._bursts) and self._bursts[self._burst_index][1] <= t_s:
            self._burst_index += 1
        i = self._burst_index
        return i < len(self._bursts) and self._bursts[i][0] <= t_s

    def due(self, t_s: float) -> list[tuple[bytes, object, bool]]:
        """Packets whose release time is ``<= t_s``: ``(packet, meta, corrupted)`` in delivery order."""
        out = []
        while self._queue and self._queue[0][0] <= t_s + 1e-12:
            _, _, packet, (meta, corrupted) = heapq.heappop(self._queue)
            out.append((packet, meta, corrupted))
            self.counts["delivered"] += 1
        return out

    @property
    def next_release_s(self) -> float | None:
        """When the next queued packet leaves (None: nothing queued)."""
        return self._queue[0][0] if self._queue else None

    @property
    def queued(self) -> int:
        return len(self._queue)

    def summary(self) -> dict:
        """Counters plus the achieved loss fraction, for ``summary.json``."""
        out: dict[str, float] = dict(sorted(self.counts.items()))
        n = self.counts["packets"]
        dropped = sum(v for k, v in self.counts.items() if k.startswith("dropped_"))
        out["loss_fraction"] = round(dropped / n, 4) if n else 0.0
        out["still_queued"] = len(self._queue)
        return out
