"""Fly a whole Monte Carlo campaign: every (run, policy) flight not yet complete in the campaign folder,
``jobs`` at a time on this machine (a pool of :func:`dualnav.campaign.flights.fly_task` threads, each
waiting on its ``dualnav-sim fly`` process), or as tasks of a Dask distributed cluster
(:mod:`dualnav.campaign.cluster`), with a progress bar and Ctrl-C stopping every flight in the air.
"""

from __future__ import annotations

import logging
import os
import resource
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from pathlib import Path

from dualnav.campaign.cluster import fly_on_cluster
from dualnav.campaign.flights import (FlightResult, FlightTask, RunningFlights, check_campaign_folder, flight_command,
                                      fly_task, is_complete, plan_tasks)
from dualnav.missions import Mission

__all__ = ["run_campaign", "ProgressBar", "flights_per_hour"]

log = logging.getLogger(__name__)


def flights_per_hour(flights: int, hours: float) -> float | None:
    """Throughput ``n / h`` (flights per core-hour with ``h`` = wall hours x cores in use, per CPU-hour with ``h`` =
    the flights' CPU time); None when no time passed."""
    return flights / hours if hours > 0.0 else None


def _children_cpu_s() -> float:
    """CPU time (user + system) of every finished child process and their finished children, s."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _log_throughput(flown: int, wall_s: float, cores: int, cpu_s: float) -> None:
    """The campaign's pace: flights per core-hour (wall time x the cores its flights could use) and per
    CPU-hour (the CPU time the flights' processes, sims and companions, actually took)."""
    if flown == 0:
        return
    per_core_hour = flights_per_hour(flown, wall_s * cores / 3600.0)
    per_cpu_hour = flights_per_hour(flown, cpu_s / 3600.0)
    log.info("flew %d flights in %.0f s of wall time on %d cores: %s flights per core-hour; their processes took "
             "%.0f s of CPU time: %s flights per CPU-hour", flown, wall_s, cores,
             "-" if per_core_hour is None else f"{per_core_hour:.0f}", cpu_s,
             "-" if per_cpu_hour is None else f"{per_cpu_hour:.0f}")


class ProgressBar:
    """``[#####.....] 12/90 flights  1 failed  elapsed 5:02  eta 19:40`` on a terminal; a log line per
    flight otherwise (CI logs, files)."""

    def __init__(self, total: int, stream=None, width: int = 30):
        self.total = total
        self.done = 0
        self.failed = 0
        self.flown_wall = 0.0
        self.flown = 0
        self.stream = stream or sys.stderr
        self.width = width
        self.started = time.monotonic()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._lock = threading.Lock()

    @staticmethod
    def _clock(seconds: float) -> str:
        seconds = int(max(seconds, 0))
        return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}" if seconds >= 3600 else \
            f"{seconds // 60}:{seconds % 60:02d}"

    def update(self, result: FlightResult, remaining: int, jobs: int) -> None:
        with self._lock:
            self.done += 1
            self.failed += result.status == "failed"
            if result.status != "skipped":
                self.flown += 1
                self.flown_wall += result.wall_s
            elapsed = time.monotonic() - self.started
            eta = (self.flown_wall / self.flown) * remaining / max(jobs, 1) if self.flown else float("nan")
            eta_text = self._clock(eta) if eta == eta else "?"
            line = (f"{self.done}/{self.total} flights  {self.failed} failed  elapsed {self._clock(elapsed)}  "
                    f"eta {eta_text}")
            if result.status == "failed":
                log.warning("%s failed: %s", result.task.label, result.reason)
            if self.tty:
                filled = int(self.width * self.done / max(self.total, 1))
                self.stream.write(f"\r[{'#' * filled}{'.' * (self.width - filled)}] {line}   ")
                if self.done == self.total:
                    self.stream.write("\n")
                self.stream.flush()
            elif result.status != "skipped":
                log.info("%s: %s in %.0f s  (%s)", result.task.label, result.status, result.wall_s, line)


def run_campaign(mission: Mission, out_dir: Path, runs: int, policies: list[str], jobs: int | None = None,
                 plots: bool = False, wall_limit_s: float | None = None,
                 command_for: Callable[[FlightTask, Path, bool], list[str]] = flight_command,
                 progress_stream=None, scheduler: str | None = None) -> list[FlightResult]:
    """Fly every (run, policy) flight not yet complete in ``out_dir``, ``jobs`` at a time, on this
    machine, or with ``scheduler`` (``tcp://HOST:PORT``) as tasks of a Dask distributed cluster
    (:mod:`campaign.cluster`; ``jobs`` is then ignored: the cluster's worker threads set the pace).

    Args:
        mission: the base mission (its seed is run 0's seed).
        out_dir: the campaign folder (created; resumed if it holds the same mission).
        runs, policies: the campaign's size.
        jobs: flights at once (default: the number of cores).
        plots: also write each flight's own PNGs.
        wall_limit_s: a flight still running after this much wall time is killed and recorded as
            failed (default: the mission's time limit plus two minutes, at least 10 min).
        command_for: builds a flight's command line (tests use it to inject failures).

    Returns:
        one :class:`FlightResult` per task, in task order.
    """
    out_dir = Path(out_dir)
    check_campaign_folder(out_dir, mission)
    tasks = plan_tasks(out_dir, runs, policies, mission.seed)
    jobs = max(1, jobs or os.cpu_count() or 1)
    if wall_limit_s is None:
        wall_limit_s = max(600.0, mission.time_limit_s + 120.0)
    todo = [task for task in tasks if not is_complete(task)]
    results: dict[FlightTask, FlightResult] = {
        task: FlightResult(task, "skipped") for task in tasks if is_complete(task)}
    log.info("campaign %s: %d runs x %d policies (%s), seeds %d-%d; %d flights to fly (%d complete already), "
             "%d at a time", out_dir, runs, len(policies), ",".join(policies), mission.seed, mission.seed + runs - 1,
             len(todo), len(results), jobs)
    bar = ProgressBar(len(tasks), stream=progress_stream)
    for result in results.values():
        bar.update(result, len(todo), jobs)
    if scheduler is not None:
        left = [len(todo)]  # flights not yet back from the cluster

        def on_result(result: FlightResult) -> None:
            results[result.task] = result
            left[0] -= 1
            bar.update(result, left[0], jobs)

        fly_on_cluster(scheduler, todo, mission, plots, wall_limit_s, on_result)
        return [results[task] for task in tasks]
    remaining = len(todo)
    started, cpu_before = time.monotonic(), _children_cpu_s()
    running = RunningFlights()
    pool = ThreadPoolExecutor(max_workers=jobs)
    futures: dict[Future, FlightTask] = {
        pool.submit(fly_task, task, mission, plots, wall_limit_s, command_for, running): task for task in todo}
    pending = set(futures)
    try:
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                result = future.result()
                results[futures[future]] = result
                remaining -= 1
                bar.update(result, remaining, jobs)
    except BaseException:
        # Ctrl-C (or anything else): cancel what has not started, stop what is flying; the folders of
        # the stopped flights hold no summary, so a resumed campaign flies them again.
        for future in pending:
            future.cancel()
        running.stop_all()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    flown = sum(results[task].status == "done" for task in todo)
    _log_throughput(flown, time.monotonic() - started, min(jobs, os.cpu_count() or jobs),
                    _children_cpu_s() - cpu_before)
    return [results[task] for task in tasks]
