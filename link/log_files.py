"""Log files that can fail without touching the flight.

Every file the vehicle and the companion write while flying (``truth.csv``, the CSVs of what the
companion published, the tlogs, particle snapshots, checkpoints) is a diagnostic: a full disk, a
folder made read-only or a removed mount must cost the record, never the control loop. So each
write goes through a :class:`WriteFailures`, which turns an ``OSError`` into a warning (the first
one of each file, then every 100th), counts it by file, and lets the caller fly on.

Rows are written with one ``os.write`` each (no Python buffer), so a process killed with SIGKILL
keeps every row written before the kill, and a failed write loses exactly that row: there is no
half-flushed buffer to resurface later. A short write (the disk filled mid-row) counts as a
failure and is cut off again (:func:`write_whole`), so that a reader never meets half a row or half
a tlog record.
"""

from __future__ import annotations

import logging
import os
from collections import Counter
from pathlib import Path

__all__ = ["WriteFailures", "RowLog", "write_all", "write_whole", "reserve_file", "rewrite_reserved"]

#: After the first warning for a file, warn again at every this many failures.
WARN_EVERY = 100


class WriteFailures:
    """Failed writes by file name, with rate-limited warnings through ``logger``."""

    def __init__(self, logger: logging.Logger):
        self.logger = logger
        self.counts: Counter[str] = Counter()
        self.last_error: dict[str, str] = {}

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def record(self, name: str, exc: BaseException) -> None:
        """Count one failed write of ``name`` and warn (first failure, then every :data:`WARN_EVERY`)."""
        self.counts[name] += 1
        text = getattr(exc, "strerror", None) or str(exc)
        self.last_error[name] = text
        n = self.counts[name]
        if n == 1 or n % WARN_EVERY == 0:
            self.logger.warning("cannot write %s (%s); flying on without it%s", name, text,
                                "" if n == 1 else f" [{n} failed writes so far]")

    def attempt(self, name: str, write, *args, **kwargs) -> bool:
        """Call ``write(*args, **kwargs)``; True if it did not raise ``OSError`` (else counted, False)."""
        try:
            write(*args, **kwargs)
        except OSError as exc:
            self.record(name, exc)
            return False
        return True


def write_all(fd: int, data: bytes) -> None:
    """``os.write`` until every byte of ``data`` is written (raises ``OSError`` on a failed or zero write)."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        if n <= 0:
            raise OSError(28, "No space left on device")
        view = view[n:]


def write_whole(fd: int, data: bytes) -> None:
    """Write all of ``data`` at the file's offset, or nothing: on an ``OSError`` part-way the file is cut
    back to where it was (best effort) and the error is raised."""
    start = os.lseek(fd, 0, os.SEEK_END)
    try:
        write_all(fd, data)
    except OSError:
        try:
            os.ftruncate(fd, start)
            os.lseek(fd, start, os.SEEK_SET)
        except OSError:
            pass
        raise


class RowLog:
    """A text log written line by line, each line one ``os.write`` (see the module docstring).

    Opening it may raise ``OSError`` (the caller decides whether that is fatal: before a flight it
    is a user error); after that, :meth:`write_line` never raises.
    """

    def __init__(self, path: str | Path, failures: WriteFailures, header: str | None = None):
        self.path = Path(path)
        self.name = self.path.name
        self.failures = failures
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.lines = 0
        if header is not None:
            self.write_line(header)

    def write_line(self, line: str) -> bool:
        """Append ``line`` (without its newline); True if all of it was written."""
        if self._fd is None:
            return False
        try:
            write_whole(self._fd, (line + "\n").encode())
        except OSError as exc:
            self.failures.record(self.name, exc)
            return False
        self.lines += 1
        return True

    def close(self) -> None:
        if self._fd is not None:
            try:
                os.close(self._fd)
            except OSError as exc:
                self.failures.record(self.name, exc)
            self._fd = None

    def __enter__(self) -> RowLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def reserve_file(path: str | Path, text: str, size: int) -> None:
    """Write ``text`` padded with spaces to ``size`` bytes (trailing whitespace keeps JSON valid), so that
    the disk space for a later :func:`rewrite_reserved` of the same file is held from the start."""
    data = text.encode()
    data += b" " * max(0, size - len(data) - 1) + b"\n"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        write_all(fd, data)
    finally:
        os.close(fd)


def rewrite_reserved(path: str | Path, text: str) -> None:
    """Overwrite the file from its start with ``text`` and cut it there: on a full disk this needs no new
    space as long as ``text`` fits in what :func:`reserve_file` held."""
    data = text.encode()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        write_all(fd, data)
        os.ftruncate(fd, len(data))
    finally:
        os.close(fd)
