"""MAVLink 2 signing state that outlives a process: the signing timestamps, kept beside the key file.

The MAVLink signing specification (https://mavlink.io/en/guide/message_signing.html, "Timestamp
handling") asks that the timestamp (10 µs units since 2015-01-01 00:00 UTC) never goes back, that it
is stored persistently, and that on start the larger of the stored value and the clock is used. A
process that forgets what it has seen accepts a recording of an earlier flight with the same key as a
new stream (the new-stream rule lets in anything at most a minute behind our clock), so the streams'
last timestamps are kept as well. The file ``<key file>.signing-state.json`` holds, by stream
``"link_id/system/component"``:

- ``sent``: the newest timestamp each local sender may have used (pymavlink's next timestamp minus
  one, so every timestamp it used is at most this);
- ``received``: the newest timestamp accepted from each received stream.

Rules (:class:`SigningStateFile`; the arithmetic in the pure functions below):

1. On start, a sender's timestamp is ``max(stored + 1, now)`` (:func:`start_timestamp`), where
   ``stored`` is the newest of ``sent`` and ``received`` for its own stream: it never re-uses a
   timestamp that it, or a process that heard it, has recorded.
2. On start, every stream's last timestamp (``max(sent, received)``, :func:`replay_floors`) is loaded
   into ``mav.signing.stream_timestamps``: a recorded packet of an earlier flight is then a replay.
   The file is read at start only and never again mid-flight: a concurrent flight with the same key
   and the same ids persists newer timestamps for the same streams, and loading those would make the
   vehicle refuse its own, genuine companion. A companion that starts after the file was read is not
   affected either: its first timestamp comes from the wall clock (rule 1), newer than anything
   recorded before it started.
3. About every second (:meth:`SigningStateFile.tick`, a clock comparison when not due) and at close,
   the process's timestamps are merged into the file: under ``fcntl.flock`` on ``<state>.lock`` the
   file is read, merged with ours entry by entry with ``max`` (:func:`merge_newest`), written to a
   temporary file and renamed over it (``os.replace``), so several processes (the vehicle, the
   companion, the flights of a campaign) share the file and none undoes another's entries. At the same
   moment each attached connection's timestamp catches up with the wall clock (``max``, never back),
   as the specification lets a system that gets a better clock (a GPS lock) do: our packets then carry
   about the current time, so what any process recorded before another started is older than that
   one's packets.
4. The state is never flight-critical: a file that cannot be read (corrupt, unreadable) or written
   (read-only folder, full disk, lock busy) is logged once per kind through ``logging``, counted in
   :attr:`SigningStateFile.problems`, and the flight goes on (from the wall clock, if unreadable).

What this does not cover (documented in docs/robustness.md):

- A process killed without clean-up (SIGKILL, power loss) loses up to its last second of timestamps.
  Its peer's record usually covers them (it saves what it accepted), but packets nobody accepted
  (sent after the peer closed, or lost) can be replayed once into a flight that starts within a
  minute, before that flight's own sender is heard.
- A deleted or lost state file re-opens the one-minute new-stream window to recordings of earlier flights.
- Flights flying at the same time with the same key and the same ids can replay each other's live
  packets: use one key per vehicle/companion pair.
- Periodic saves are not ``fsync``-ed: after an operating-system crash the file may be lost or empty,
  which is a corrupt file (rule 4) and the previous point.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from dualnav.link.signing import signing_timestamp_now

__all__ = ["STATE_SUFFIX", "SigningState", "SigningStateError", "SigningStateFile", "format_state", "merge_newest",
           "parse_state", "parse_stream_name", "replay_floors", "start_timestamp", "state_path_for", "stream_name"]

log = logging.getLogger(__name__)

#: The state file is the key file's path with this appended.
STATE_SUFFIX = ".signing-state.json"
STATE_FORMAT = "dualnav-signing-state/1"
#: The largest 48-bit signing timestamp.
MAX_TIMESTAMP = (1 << 48) - 1

Stream = tuple[int, int, int]  # (link_id, system id, component id)


class SigningStateError(ValueError):
    """A state file whose contents cannot be used (one line)."""


@dataclass
class SigningState:
    """Newest timestamps by stream ``(link_id, system, component)``: used by local senders, accepted from peers."""
    sent: dict[Stream, int] = field(default_factory=dict)
    received: dict[Stream, int] = field(default_factory=dict)


def state_path_for(key_path: str | Path) -> Path:
    """Where the signing state of a key file lives: beside it, ``<key file>.signing-state.json``."""
    key_path = Path(key_path)
    return key_path.with_name(key_path.name + STATE_SUFFIX)


def stream_name(stream: Stream) -> str:
    """A stream's key in the file: ``"link_id/system/component"``."""
    return "/".join(str(int(v)) for v in stream)


def parse_stream_name(name: str) -> Stream:
    """The inverse of :func:`stream_name`; :class:`SigningStateError` unless three integers in 0..255."""
    parts = name.split("/")
    try:
        values = tuple(int(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(0 <= v <= 255 for v in values):
        raise SigningStateError(f"stream {name!r} is not link_id/system/component (each 0..255)")
    return values


def merge_newest(*tables: dict[Stream, int]) -> dict[Stream, int]:
    """Entry by entry, the newest (largest) timestamp of any table."""
    merged: dict[Stream, int] = {}
    for table in tables:
        for stream, timestamp in table.items():
            if timestamp > merged.get(stream, -1):
                merged[stream] = timestamp
    return merged


def start_timestamp(stored: int | None, now: int) -> int:
    """A sender's first timestamp: ``max(stored + 1, now)`` (never a timestamp already recorded, never behind the
    clock)."""
    return now if stored is None else min(max(stored + 1, now), MAX_TIMESTAMP)


def replay_floors(state: SigningState) -> dict[Stream, int]:
    """Each stream's newest recorded timestamp, sent or received: a packet at or below it is a replay."""
    return merge_newest(state.sent, state.received)


def _parse_table(value, section: str) -> dict[Stream, int]:
    if not isinstance(value, dict):
        raise SigningStateError(f"{section!r} is not a table of streams")
    table = {}
    for name, timestamp in value.items():
        if isinstance(timestamp, bool) or not isinstance(timestamp, int) or not 0 <= timestamp <= MAX_TIMESTAMP:
            raise SigningStateError(f"{section}[{name!r}] is not a 48-bit timestamp")
        table[parse_stream_name(name)] = timestamp
    return table


def parse_state(text: str) -> SigningState:
    """A state file's contents (:func:`format_state`); :class:`SigningStateError` with one line if unusable."""
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise SigningStateError(f"not JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != STATE_FORMAT:
        raise SigningStateError(f"not a {STATE_FORMAT} file")
    return SigningState(_parse_table(data.get("sent", {}), "sent"), _parse_table(data.get("received", {}), "received"))


def format_state(state: SigningState) -> str:
    """The file's text: JSON, streams sorted, one line per stream (small and readable)."""
    def table(t: dict[Stream, int]) -> dict[str, int]:
        return {stream_name(s): t[s] for s in sorted(t)}
    return json.dumps({"format": STATE_FORMAT, "sent": table(state.sent), "received": table(state.received)},
                      indent=1) + "\n"


def read_state_file(path: Path) -> SigningState:
    """The state in ``path`` (empty if there is no file). Raises :class:`SigningStateError` (corrupt) or OSError."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return SigningState()
    except UnicodeDecodeError:
        raise SigningStateError("not UTF-8 text") from None
    return parse_state(text)


class SigningStateFile:
    """The signing state of one process for one key file (rules in the module docstring).

    ``attach(mav)`` each pymavlink ``MAVLink`` object that signs or checks with the key (after
    :func:`link.signing.setup_signing`; it does so itself if given ``state=``), call :meth:`tick` often
    (cheap), :meth:`close` at the end. ``problems`` counts the reads and writes that failed.
    """

    def __init__(self, key_path: str | Path, save_every_s: float = 1.0, lock_timeout_s: float = 0.2,
                 monotonic=time.monotonic, wall_timestamp=signing_timestamp_now):
        self.path = state_path_for(key_path)
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self.save_every_s = save_every_s
        self.lock_timeout_s = lock_timeout_s
        self._monotonic = monotonic
        self._wall_timestamp = wall_timestamp
        self._mavs: list = []
        self._warned: set[str] = set()
        self.problems = 0
        self.saves = 0
        self.closed = False
        try:
            self.loaded = read_state_file(self.path)
        except (SigningStateError, OSError) as exc:
            self._problem("read", f"signing state {self.path}: cannot be read ({_reason(exc)}); "
                                  "starting from the wall clock")
            self.loaded = SigningState()
        self._last_save = monotonic()

    # ------------------------------------------------------------------ the connections

    def attach(self, mav, persist: bool = True) -> None:
        """Start ``mav``'s timestamp at ``max(stored + 1, now)`` and load every stream's last timestamp
        (rules 1 and 2); from now on its timestamps are saved with the others (unless not ``persist``)."""
        stream = self._own_stream(mav)
        floors = replay_floors(self.loaded)
        now = max(mav.signing.timestamp, self._wall_timestamp())
        mav.signing.timestamp = start_timestamp(floors.get(stream), now)
        for received, timestamp in floors.items():
            if timestamp > mav.signing.stream_timestamps.get(received, -1):
                mav.signing.stream_timestamps[received] = timestamp
        if persist:
            self._mavs.append(mav)

    def load_only(self) -> _LoadOnly:
        """For ``setup_signing(state=...)`` of a connection that only watches (``sim.vehicle.SetpointTap``):
        it refuses what the others refuse, and nothing of it is ever saved."""
        return _LoadOnly(self)

    @staticmethod
    def _own_stream(mav) -> Stream:
        return (int(mav.signing.link_id), int(mav.srcSystem), int(mav.srcComponent))

    def snapshot(self) -> SigningState:
        """What this process knows now: the attached connections' timestamps merged with what was loaded."""
        sent = [{self._own_stream(mav): mav.signing.timestamp - 1} for mav in self._mavs if mav.signing.sign_outgoing]
        received = [dict(mav.signing.stream_timestamps) for mav in self._mavs]
        return SigningState(merge_newest(self.loaded.sent, *sent), merge_newest(self.loaded.received, *received))

    # ------------------------------------------------------------------ saving

    def tick(self) -> None:
        """Save if about ``save_every_s`` of wall time has passed since the last try (else only a clock read)."""
        if self.closed or self._monotonic() - self._last_save < self.save_every_s:
            return
        self._catch_up_with_clock()
        self.save()

    def _catch_up_with_clock(self) -> None:
        now = self._wall_timestamp()
        for mav in self._mavs:
            mav.signing.timestamp = max(mav.signing.timestamp, now)

    def save(self, lock_timeout_s: float | None = None) -> bool:
        """Merge our timestamps into the file under the lock, atomically; False (counted) if it could not be done."""
        self._last_save = self._monotonic()
        ours = self.snapshot()
        try:
            with self._locked(self.lock_timeout_s if lock_timeout_s is None else lock_timeout_s):
                try:
                    theirs = read_state_file(self.path)
                except SigningStateError as exc:
                    # the same kind as a failed read at start: one warning for one corrupt file
                    self._problem("read", f"signing state {self.path}: corrupt ({exc}); rewriting it from "
                                          "this process's timestamps")
                    theirs = SigningState()
                merged = SigningState(merge_newest(theirs.sent, ours.sent),
                                      merge_newest(theirs.received, ours.received))
                self._replace(format_state(merged))
        except (OSError, TimeoutError) as exc:
            self._problem("write", f"signing state {self.path}: cannot be saved ({_reason(exc)}); flying on, "
                                   "but a later flight may accept a replay of this one")
            return False
        self.saves += 1
        return True

    @contextlib.contextmanager
    def _locked(self, timeout_s: float):
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            deadline = self._monotonic() + timeout_s
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if self._monotonic() >= deadline:
                        raise TimeoutError(f"{self.lock_path.name} held by another process") from None
                    time.sleep(0.005)
            yield
        finally:
            os.close(fd)  # releases the lock

    def _replace(self, text: str) -> None:
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=self.path.name + ".", suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
            os.replace(tmp, self.path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise

    def close(self) -> None:
        """Save a last time (waiting up to a second for the lock); later ticks do nothing."""
        if not self.closed:
            self.save(lock_timeout_s=max(self.lock_timeout_s, 1.0))
            self.closed = True

    def _problem(self, kind: str, message: str) -> None:
        self.problems += 1
        if kind not in self._warned:
            self._warned.add(kind)
            log.warning("%s (further such problems are counted, not logged)", message)


class _LoadOnly:
    """:meth:`SigningStateFile.load_only`."""

    def __init__(self, state: SigningStateFile):
        self._state = state

    def attach(self, mav) -> None:
        self._state.attach(mav, persist=False)


def _reason(exc: Exception) -> str:
    return getattr(exc, "strerror", None) or str(exc)
