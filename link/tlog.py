"""Telemetry logs (``.tlog``) as MAVProxy and QGroundControl write them.

Each record is a big-endian ``uint64`` of microseconds followed by one raw MAVLink packet:

    record = struct.pack(">Q", t_us) + packet_bytes

pymavlink reads such files back (``mavutil.mavlink_connection("flight.tlog")``) and so does its
stock ``mavlogdump.py``. pymavlink's own logger writes nothing on UDP links, so both sides write
their logs themselves: the vehicle (``flight.tlog``) every packet it sends and receives stamped with
*sim* time since the start of the flight, the companion (``companion.tlog``) stamped with wall-clock
time. The file is flushed often so that a crash or a kill loses at most the last records.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path

__all__ = ["TlogWriter"]


class TlogWriter:
    """Append-only ``.tlog`` writer; flushes every ``flush_every_s`` of wall time and on close."""

    def __init__(self, path: str | Path, flush_every_s: float = 0.5, append: bool = False):
        self.path = Path(path)
        self._file = open(self.path, "ab" if append else "wb")
        self._flush_every_s = flush_every_s
        self._last_flush = time.monotonic()
        self.records = 0

    def write(self, t_s: float, packet: bytes) -> None:
        """Append one packet stamped with ``t_s`` (seconds: since the flight started, or since the epoch)."""
        if self._file.closed:
            return
        self._file.write(struct.pack(">Q", max(0, int(round(t_s * 1e6)))) + bytes(packet))
        self.records += 1
        now = time.monotonic()
        if now - self._last_flush >= self._flush_every_s:
            self._file.flush()
            self._last_flush = now

    def flush(self) -> None:
        if not self._file.closed:
            self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            self._file.close()

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
