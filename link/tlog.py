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

import logging
import os
import struct
import time
from pathlib import Path

from dualnav.link.log_files import WriteFailures, write_whole

__all__ = ["TlogWriter"]

log = logging.getLogger(__name__)


class TlogWriter:
    """Append-only ``.tlog`` writer; writes out every ``flush_every_s`` of wall time and on close.

    Records wait in memory until then and go out in one ``os.write``. A failed write (full disk,
    read-only folder) drops those records, is counted in ``failures`` (``dropped_records`` says how
    many records were lost) and never raises: a log is never flight-critical
    (:mod:`link.log_files`). Opening the file may raise ``OSError``.
    """

    def __init__(self, path: str | Path, flush_every_s: float = 0.5, append: bool = False,
                 failures: WriteFailures | None = None):
        self.path = Path(path)
        self.failures = failures if failures is not None else WriteFailures(log)
        flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if append else os.O_TRUNC)
        self._fd: int | None = os.open(self.path, flags, 0o644)
        self._pending = bytearray()
        self._pending_records = 0
        self._flush_every_s = flush_every_s
        self._last_flush = time.monotonic()
        self.records = 0
        self.dropped_records = 0

    def write(self, t_s: float, packet: bytes) -> None:
        """Append one packet stamped with ``t_s`` (seconds: since the flight started, or since the epoch)."""
        if self._fd is None:
            return
        self._pending += struct.pack(">Q", max(0, int(round(t_s * 1e6)))) + bytes(packet)
        self._pending_records += 1
        self.records += 1
        now = time.monotonic()
        if now - self._last_flush >= self._flush_every_s:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        """Write out the records held in memory (on failure: counted, dropped)."""
        if self._fd is None or not self._pending:
            return
        try:
            write_whole(self._fd, bytes(self._pending))
        except OSError as exc:
            self.dropped_records += self._pending_records
            self.failures.record(self.path.name, exc)
        self._pending.clear()
        self._pending_records = 0

    def close(self) -> None:
        if self._fd is not None:
            self.flush()
            try:
                os.close(self._fd)
            except OSError as exc:
                self.failures.record(self.path.name, exc)
            self._fd = None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
