"""The link-fault layer: what a real telemetry link does to packets, seeded and in sim time.

One :class:`FaultyChannel` per direction sits between the vehicle's UDP socket and the wire
(:class:`sim.mavlink_endpoint.UdpEndpoint`): outgoing packets pass through the ``to_companion``
channel before ``sendto``, incoming datagrams through the ``to_vehicle`` channel after ``recvfrom``.
The sockets stay real (UDP on 127.0.0.1); the ``.tlog`` records what the vehicle sent (before the
channel) and what it received (after it), and the channel counts what it did.

Each packet submitted at time ``t`` meets, in this order:

1. a scheduled outage ``start <= t < start + duration``: dropped;
2. Gilbert's burst-loss chain (the simple Gilbert-Elliott model: every packet lost in the bad state,
   none in the good one), stepped once per packet with ``P(good -> bad) = p_GB`` and
   ``P(bad -> good) = p_BG = 1/L``, ``L`` the mean burst length in packets; the long-run loss is
   ``pi_B = p_GB / (p_GB + p_BG)``, so ``p_GB = pi_B / (L (1 - pi_B))``: dropped while bad;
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
setpoints, estimates, diagnostics), heartbeats, and the rest. The companion sends heartbeats and
status texts on its own wall clock as well, so their number differs from run to run; separate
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

from link.datagram import mavlink_msgid
from missions import ChannelFaultSpec

__all__ = ["FaultyChannel", "packet_class", "gilbert_transition_probabilities", "mavlink_msgid",
           "SIM_TIMED_MSGIDS", "ChannelDecision", "decide"]

#: Message ids stamped with sim time: ALTITUDE, VISION_SPEED_ESTIMATE, SET_POSITION_TARGET_LOCAL_NED,
#: POSITION_TARGET_LOCAL_NED, ODOMETRY, NAMED_VALUE_FLOAT.
SIM_TIMED_MSGIDS = frozenset({141, 103, 84, 85, 331, 251})
_HEARTBEAT = 0
PACKET_CLASSES = ("timed", "heartbeat", "other")


def packet_class(packet: bytes) -> str:
    """``"timed"`` (stamped with sim time), ``"heartbeat"`` or ``"other"``: which random stream it draws from."""
    msgid = mavlink_msgid(packet)
    if msgid in SIM_TIMED_MSGIDS:
        return "timed"
    return "heartbeat" if msgid == _HEARTBEAT else "other"


def gilbert_transition_probabilities(burst_loss: float, burst_length: float) -> tuple[float, float]:
    """``(p_GB, p_BG)`` of Gilbert's chain with long-run loss ``pi_B`` and mean burst length ``L`` packets:
    ``p_BG = 1/L``, ``p_GB = pi_B p_BG / (1 - pi_B)``. Raises ValueError if ``p_GB > 1``."""
    if burst_loss <= 0.0:
        return 0.0, 1.0
    if not 0.0 < burst_loss < 1.0 or burst_length < 1.0:
        raise ValueError(f"burst loss {burst_loss} and length {burst_length}: need 0 < loss < 1, length >= 1")
    p_bg = 1.0 / burst_length
    p_gb = burst_loss * p_bg / (1.0 - burst_loss)
    if p_gb > 1.0 + 1e-12:
        raise ValueError(f"burst loss {burst_loss:.0%} cannot have bursts as short as {burst_length:g} packets")
    return min(p_gb, 1.0), p_bg


@dataclass(frozen=True)
class ChannelDecision:
    """The fate of one packet: dropped (and why), or delivered after ``delay_s`` (possibly altered)."""

    drop: str | None  # "outage", "burst", "loss" or None
    delay_s: float = 0.0
    reordered: bool = False
    corrupt_bit: int | None = None  # index of the flipped bit
    duplicate: bool = False
    bad_state: bool = False  # Gilbert state after this packet


def decide(spec: ChannelFaultSpec, t_s: float, n_bytes: int, u: np.ndarray, bad_state: bool,
           p_gb: float, p_bg: float) -> ChannelDecision:
    """The fate of one packet of ``n_bytes`` submitted at ``t_s``, from seven uniforms ``u`` and the
    Gilbert state before it (pure: the module docstring gives the order of the steps)."""
    if any(start <= t_s < start + duration for start, duration in spec.outages):
        return ChannelDecision("outage", bad_state=bad_state)
    if spec.burst_loss_pct > 0.0:
        bad_state = (u[0] >= p_bg) if bad_state else (u[0] < p_gb)
        if bad_state:
            return ChannelDecision("burst", bad_state=True)
    if u[1] < spec.loss_pct / 100.0:
        return ChannelDecision("loss", bad_state=bad_state)
    corrupt_bit = int(u[2] * n_bytes * 8) if u[3] < spec.corrupt_pct / 100.0 and n_bytes > 0 else None
    delay_s = max(0.0, (spec.latency_ms + spec.jitter_ms * (2.0 * u[4] - 1.0)) / 1000.0)
    reordered = u[5] < spec.reorder_pct / 100.0
    if reordered:
        delay_s += spec.reorder_ms / 1000.0
    return ChannelDecision(None, delay_s, reordered, corrupt_bit, u[6] < spec.duplicate_pct / 100.0, bad_state)


class FaultyChannel:
    """One direction of the link: ``submit`` packets as they are sent, ``due`` hands back those whose
    time has come, in delivery order. ``counts`` says what the channel did (for ``summary.json``)."""

    def __init__(self, spec: ChannelFaultSpec, rng: np.random.Generator, name: str = "channel"):
        self.spec = spec
        self.name = name
        self._rngs = dict(zip(PACKET_CLASSES, rng.spawn(len(PACKET_CLASSES))))
        self._bad = {c: False for c in PACKET_CLASSES}
        self._p_gb, self._p_bg = gilbert_transition_probabilities(spec.burst_loss_pct / 100.0, spec.burst_length)
        self._queue: list[tuple[float, int, bytes, object]] = []
        self._order = 0
        self._last_in_order_s = {c: -math.inf for c in PACKET_CLASSES}
        self.counts: Counter[str] = Counter()

    def submit(self, t_s: float, packet: bytes, meta=None) -> None:
        """Pass one packet (sent or received at ``t_s``) into the channel; ``meta`` travels with it."""
        cls = packet_class(packet)
        u = self._rngs[cls].random(7)
        d = decide(self.spec, t_s, len(packet), u, self._bad[cls], self._p_gb, self._p_bg)
        self._bad[cls] = d.bad_state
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
        out = dict(sorted(self.counts.items()))
        n = self.counts["packets"]
        dropped = sum(v for k, v in self.counts.items() if k.startswith("dropped_"))
        out["loss_fraction"] = round(dropped / n, 4) if n else 0.0
        out["still_queued"] = len(self._queue)
        return out
