"""Campaign flights as tasks of a Dask distributed cluster (``dualnav-campaign --scheduler tcp://HOST:PORT``).

Each (run, policy) flight is one task, :func:`fly_on_worker`: on the worker it writes the flight's
mission into a temporary folder, runs ``dualnav-sim fly`` there (which starts its own companion
process; both talk over UDP on the worker's 127.0.0.1), and returns the outcome together with the
flight folder packed as a ``.tar.gz`` (without the companion's restart checkpoint). The client
unpacks it into ``DIR/flights/POLICY/run-JJJ/``: the campaign folder looks exactly as after a local
run, so resumption (complete flights are not flown again), the report and the progress bar are the
same, and workers need no shared file system. Workers need dualnav installed (the same version).

Worker failures: a task whose worker dies is re-run elsewhere by the scheduler (Dask's
``distributed.scheduler.allowed-failures``, 3 by default); a flight that fails on its own (non-zero
exit, wall-clock limit) is a result, as locally, recorded in ``failed.json`` and flown again on
resume. Ctrl-C cancels the tasks not started and sets a Dask ``Event`` that the running tasks poll
every second to stop their flights.

Sizing: a task holds one worker thread and about one core (the companion's filter and solver and the
sim), so give workers ``--nthreads`` equal to their cores. Measured here (2 cores, lockstep detour,
30-run campaign): 90 flights in 23 min 52 s with 2 at a time, i.e. about 113 flights per core-hour for
the three policies (fisher-drift flights are the longest: ~750 s sim, ~60-100 s wall each).
"""

from __future__ import annotations

import io
import logging
import shutil
import tarfile
import tempfile
import time
import uuid
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from dualnav.campaign.flights import CampaignError, FlightResult, fly_task
from dualnav.missions import Mission, dump_mission, parse_mission

__all__ = ["fly_on_worker", "fly_on_cluster", "pack_folder", "unpack_folder"]

log = logging.getLogger(__name__)

#: Files a flight writes that the campaign does not need back (the companion's restart checkpoint).
NOT_RETURNED = ("checkpoint.npz", "checkpoint.npz.tmp")


def pack_folder(folder: Path) -> bytes:
    """A flight folder as ``.tar.gz`` bytes (paths relative to it, :data:`NOT_RETURNED` left out)."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as tar:
        for path in sorted(Path(folder).rglob("*")):
            if path.is_file() and path.name not in NOT_RETURNED:
                tar.add(path, arcname=str(path.relative_to(folder)))
    return buffer.getvalue()


def unpack_folder(data: bytes, folder: Path) -> None:
    """Replace ``folder``'s contents by the packed flight folder (refusing paths that leave it)."""
    folder = Path(folder)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    root = folder.resolve()
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        for member in tar.getmembers():
            target = (folder / member.name).resolve()
            if root not in target.parents or not (member.isfile() or member.isdir()):
                raise ValueError(f"refusing archive member {member.name!r}")
        tar.extractall(folder, filter="data")


def fly_on_worker(task, mission_text: str, plots: bool, wall_limit_s: float, stop_event: str | None = None):
    """The Dask task: fly ``task`` in a temporary folder on this worker; return ``(result, packed folder)``.

    ``result`` is a :class:`dualnav.campaign.flights.FlightResult` whose task points at the client's folder.
    Never raises for a failed flight (that is a result); raises only if the worker itself breaks.
    """
    mission = parse_mission(_toml(mission_text), source="campaign.toml")
    should_stop = None
    if stop_event is not None:
        from distributed import Event

        event = Event(stop_event)
        last_check = [0.0]

        def should_stop() -> bool:
            now = time.monotonic()
            if now - last_check[0] < 1.0:
                return False
            last_check[0] = now
            try:
                return event.is_set()
            except Exception:  # the scheduler is gone: stop rather than fly on unseen
                return True

    with tempfile.TemporaryDirectory(prefix="dualnav-flight-") as tmp:
        local = replace(task, out_dir=Path(tmp) / "flight")
        result = fly_task(local, mission, plots, wall_limit_s, should_stop=should_stop)
        packed = pack_folder(local.out_dir)
    return replace(result, task=task), packed


def _toml(text: str) -> dict:
    import tomllib

    return tomllib.loads(text)


def fly_on_cluster(scheduler: str, tasks: list, mission: Mission, plots: bool, wall_limit_s: float,
                   on_result: Callable) -> None:
    """Submit every task to the cluster at ``scheduler``, unpack each flight folder as it comes back and
    call ``on_result(result)``; on any exception (Ctrl-C) cancel and stop the flights, then re-raise."""
    from distributed import Client, Event, as_completed


    try:
        client = Client(scheduler, timeout=30)
    except (OSError, TimeoutError) as exc:
        raise CampaignError(f"--scheduler {scheduler}: cannot connect to the Dask scheduler ({exc})") from None
    workers = client.scheduler_info().get("workers", {})
    threads = sum(w.get("nthreads", 1) for w in workers.values())
    log.info("Dask cluster %s: %d workers, %d threads; %d flights to fly", scheduler, len(workers), threads,
             len(tasks))
    stop_name = f"dualnav-stop-{uuid.uuid4().hex[:8]}"
    stop = Event(stop_name, client=client)
    text = dump_mission(mission)
    futures = {}
    for task in tasks:
        key = f"dualnav-flight-{task.policy}-{task.run:03d}-{uuid.uuid4().hex[:6]}"
        futures[client.submit(fly_on_worker, task, text, plots, wall_limit_s, stop_name, key=key, pure=False,
                              retries=1)] = task
    try:
        for future in as_completed(futures):
            task = futures[future]
            try:
                result, packed = future.result()
                unpack_folder(packed, task.out_dir)
            except Exception as exc:  # the task itself broke (e.g. too many worker deaths)
                task.out_dir.mkdir(parents=True, exist_ok=True)
                result = FlightResult(task, "failed", reason=f"cluster task failed: {exc}")
                import json

                (task.out_dir / "failed.json").write_text(json.dumps(
                    {"run": task.run, "seed": task.seed, "policy": task.policy, "reason": result.reason}) + "\n")
            on_result(result)
    except BaseException:
        stop.set()
        client.cancel(list(futures))
        raise
    finally:
        client.close()
