"""Start-up announcements: the companion says what it is doing while it loads the map and builds its solver.

Between opening the link and serving, the companion heart-beats once a second with ``system_status``
MAV_STATE_BOOT from a background thread, and announces each long step by STATUSTEXT (and in its
log): ``loading map ...``, ``building fisher-drift MPC ...``. The vehicle side treats a BOOT heartbeat
as "alive, not ready": it keeps waiting (up to ``link.connect_timeout_s``) for the service's first
ACTIVE heartbeat and, if that never comes, names the last step it heard. Every send from the thread
and from :meth:`StartupAnnouncer.say` goes through one lock, so the link (and its tlog) is written by
one thread at a time; the thread is stopped and joined before the service takes the link over.
"""

from __future__ import annotations

import logging
import threading

from dualnav.companion.mavlink_io import mavlink

__all__ = ["StartupAnnouncer", "HEARTBEAT_PERIOD_S"]

log = logging.getLogger("dualnav.companion")

#: Heartbeat period while starting up, wall seconds (the service's own rate).
HEARTBEAT_PERIOD_S = 1.0


class StartupAnnouncer:
    """``with StartupAnnouncer(link) as announce: announce.say("building ..."); ...``: BOOT heartbeats meanwhile."""

    def __init__(self, link, period_s: float = HEARTBEAT_PERIOD_S):
        self.link = link
        self.period_s = float(period_s)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name="startup-heartbeat", daemon=True)
        self.heartbeats = 0

    def _send_boot_heartbeat(self) -> None:
        with self._lock:
            self.link.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                         mavlink.MAV_STATE_BOOT)
            self.heartbeats += 1

    def _beat(self) -> None:
        while not self._stop.is_set():
            try:
                self._send_boot_heartbeat()
            except OSError as exc:  # nobody listening yet (udpout to a closed port): try again next period
                log.debug("start-up heartbeat not sent: %s", exc)
            self._stop.wait(self.period_s)

    def say(self, text: str) -> None:
        """Send ``text`` as a STATUSTEXT (INFO; at most 50 characters), which the link also logs."""
        with self._lock:
            try:
                self.link.send_statustext(text[:50], mavlink.MAV_SEVERITY_INFO)
            except OSError as exc:
                log.debug("start-up message not sent: %s", exc)

    def __enter__(self) -> StartupAnnouncer:
        self._thread.start()
        return self

    def __exit__(self, *exc_info) -> None:
        self._stop.set()
        self._thread.join()
