"""Monte Carlo campaigns: many SITL flights, several policies, common random numbers, resumable.

A campaign of ``runs`` runs and a list of policies flies every (run, policy) pair as its own SITL
flight: a ``dualnav-sim fly`` OS process, which starts its own companion process on its own free UDP
ports on 127.0.0.1. Run ``j`` (0-based) uses the seed ``base_seed + j`` for every policy and draws the
true start from the prior with that seed's ``truth_start`` stream, so for a given run every policy
starts from the same true state and sees the same process-noise and sensor-noise streams
(:func:`missions.seed_streams`: the policy's own draws come from a separate stream and shift nothing).

Layout of the output folder::

    DIR/campaign.toml                 the base mission (a resumed campaign must match it)
    DIR/flights/POLICY/run-JJJ/       one flight folder each (see sim.runner), plus flight.log
    DIR/flights/POLICY/run-JJJ/failed.json   why a flight failed (it is flown again on resume)
    DIR/campaign.json, rmse.png, trajectory.png, errors.png   (sim.campaign_report)

A flight is complete when its ``summary.json`` is there and names its seed and policy; complete
flights are not flown again, so an interrupted campaign resumes where it stopped. A flight that fails
(non-zero exit, no summary, or a hung process past its wall-clock limit) is recorded and the others
go on.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from missions import Mission, dump_mission
from missions.schema import POLICY_NAMES
from sim.runner import die_with_parent, last_error_line

__all__ = ["CampaignError", "FlightTask", "FlightResult", "plan_tasks", "run_campaign", "flight_command", "fly_task",
           "is_complete", "check_campaign_folder", "parse_policies", "campaign_shape"]

log = logging.getLogger(__name__)


class CampaignError(ValueError):
    """A campaign that cannot start (one line for the user)."""


@dataclass(frozen=True)
class FlightTask:
    """One (run, policy) flight of a campaign."""

    run: int
    seed: int
    policy: str
    out_dir: Path

    @property
    def label(self) -> str:
        return f"{self.policy} run {self.run} (seed {self.seed})"


@dataclass(frozen=True)
class FlightResult:
    """How one flight of the campaign went: ``status`` is "done", "skipped" (complete already) or "failed"."""

    task: FlightTask
    status: str
    reason: str = ""
    wall_s: float = 0.0


def parse_policies(text: str) -> list[str]:
    """``"lq,fisher-drift"`` -> ``["lq", "fisher-drift"]``, each a known policy, no repeats."""
    names = [name.strip() for name in text.split(",") if name.strip()]
    if not names:
        raise CampaignError("--policies: give at least one policy")
    unknown = [name for name in names if name not in POLICY_NAMES]
    if unknown:
        raise CampaignError(f"--policies: unknown policy {unknown[0]!r} (known: {', '.join(POLICY_NAMES)})")
    if len(set(names)) != len(names):
        raise CampaignError("--policies: a policy is listed twice")
    return names


def plan_tasks(out_dir: Path, runs: int, policies: list[str], base_seed: int) -> list[FlightTask]:
    """Every (run, policy) pair, run-major, so the first results already compare the policies."""
    if runs < 1:
        raise CampaignError(f"--runs: must be at least 1 (got {runs})")
    return [FlightTask(j, base_seed + j, policy, Path(out_dir) / "flights" / policy / f"run-{j:03d}")
            for j in range(runs) for policy in policies]


def campaign_shape(out_dir: Path) -> tuple[int, list[str]]:
    """``(runs, policies)`` of the campaign folder: the highest ``run-JJJ`` + 1 and the policy folders
    (in the default order where they are default policies)."""
    flights = Path(out_dir) / "flights"
    policies = sorted((p.name for p in flights.iterdir() if p.is_dir() and p.name in POLICY_NAMES),
                      key=lambda name: (_ORDER.index(name) if name in _ORDER else len(_ORDER), name)) \
        if flights.is_dir() else []
    runs = [int(d.name.split("-", 1)[1]) for p in policies for d in (flights / p).glob("run-[0-9][0-9][0-9]")]
    if not policies or not runs:
        raise CampaignError(f"{out_dir}: no campaign flights there (flights/POLICY/run-JJJ)")
    return max(runs) + 1, policies


#: ``end_reason`` of a ``summary.json`` whose flight did not end (sim.runner): fly it again.
INCOMPLETE_END_REASONS = ("running", "interrupted", "error")

_ORDER = ("lq", "fisher-distance", "fisher-drift", "alpha")


def is_complete(task: FlightTask) -> bool:
    """The flight folder has a readable ``summary.json`` for this seed and policy, of a flight that ended
    (not one still ``running``, killed, ``interrupted`` or in ``error``)."""
    try:
        summary = json.loads((task.out_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return (summary.get("seed") == task.seed and summary.get("policy") == task.policy
            and summary.get("end_reason") not in INCOMPLETE_END_REASONS)


def check_campaign_folder(out_dir: Path, mission: Mission) -> None:
    """Write ``campaign.toml``, or check that a campaign already in ``out_dir`` flew this mission."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "campaign.toml"
    text = dump_mission(mission)
    if path.exists():
        if path.read_text() != text:
            raise CampaignError(f"{out_dir} holds a campaign of a different mission (see {path}); "
                                "use another --out, or the same mission and options to resume it")
        return
    path.write_text(text)


def flight_command(task: FlightTask, mission_path: Path, plots: bool) -> list[str]:
    """The ``dualnav-sim fly`` command line of one campaign flight."""
    command = [sys.executable, "-m", "sim.cli", "fly", str(mission_path), "--out", str(task.out_dir)]
    if not plots:
        command.append("--no-plots")
    return command


class _RunningFlights:
    """The flight processes in the air, so an interrupted campaign can stop them all."""

    def __init__(self):
        self._lock = threading.Lock()
        self._procs: set[subprocess.Popen] = set()
        self.stopping = False

    def add(self, proc: subprocess.Popen) -> None:
        with self._lock:
            self._procs.add(proc)

    def discard(self, proc: subprocess.Popen) -> None:
        with self._lock:
            self._procs.discard(proc)

    def stop_all(self) -> None:
        self.stopping = True
        with self._lock:
            procs = list(self._procs)
        for proc in procs:
            _kill_group(proc)


def fly_task(task: FlightTask, mission: Mission, plots: bool, wall_limit_s: float,
             command_for: Callable[[FlightTask, Path, bool], list[str]] = None,
             running: _RunningFlights | None = None, should_stop: Callable[[], bool] | None = None) -> FlightResult:
    """Fly one task in its own process group; never raises (a failure is a result).

    ``should_stop()`` is polled every second while the flight runs (a Dask worker uses it to stop the
    flight when the campaign is interrupted); ``running`` collects the processes of a local pool.
    """
    command_for = command_for or flight_command
    started = time.monotonic()
    task.out_dir.mkdir(parents=True, exist_ok=True)
    (task.out_dir / "failed.json").unlink(missing_ok=True)
    (task.out_dir / "summary.json").unlink(missing_ok=True)
    mission_path = task.out_dir / "mission.toml"
    mission_path.write_text(dump_mission(mission.for_campaign_run(task.seed, task.policy)))
    log_path = task.out_dir / "flight.log"
    reason = ""
    try:
        with open(log_path, "w") as log_file:
            proc = subprocess.Popen(command_for(task, mission_path, plots), stdin=subprocess.DEVNULL,
                                    stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True,
                                    preexec_fn=die_with_parent)
            if running is not None:
                running.add(proc)
            deadline = started + wall_limit_s
            code = None
            try:
                while True:
                    try:
                        code = proc.wait(timeout=max(0.01, min(1.0, deadline - time.monotonic())))
                        break
                    except subprocess.TimeoutExpired:
                        pass
                    if time.monotonic() >= deadline:
                        _kill_group(proc)
                        reason = f"no result within {wall_limit_s:.0f} s of wall time (killed)"
                        break
                    if should_stop is not None and should_stop():
                        _kill_group(proc)
                        reason = "campaign interrupted"
                        break
            finally:
                if running is not None:
                    running.discard(proc)
            if running is not None and running.stopping:
                reason = "campaign interrupted"
    except OSError as exc:
        code, reason = None, f"could not start the flight: {exc}"
    wall = time.monotonic() - started
    if code == 0 and is_complete(task):
        return FlightResult(task, "done", wall_s=wall)
    if not reason:
        detail = last_error_line(log_path, fallback_to_last_line=True)
        reason = f"exit status {code}" + (f": {detail}" if detail else "")
    (task.out_dir / "failed.json").write_text(json.dumps(
        {"run": task.run, "seed": task.seed, "policy": task.policy, "reason": reason, "wall_s": round(wall, 1)},
        indent=2) + "\n")
    return FlightResult(task, "failed", reason=reason, wall_s=wall)


def _kill_group(proc: subprocess.Popen) -> None:
    """Stop a flight and the companion it started (its own process group)."""
    import signal

    for sig, grace in ((signal.SIGTERM, 10), (signal.SIGKILL, 5)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(grace)
            return
        except subprocess.TimeoutExpired:
            continue


class _ProgressBar:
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
    bar = _ProgressBar(len(tasks), stream=progress_stream)
    for result in results.values():
        bar.update(result, len(todo), jobs)
    if scheduler is not None:
        from campaign.cluster import fly_on_cluster

        remaining = [len(todo)]

        def on_result(result: FlightResult) -> None:
            results[result.task] = result
            remaining[0] -= 1
            bar.update(result, remaining[0], jobs)

        fly_on_cluster(scheduler, todo, mission, plots, wall_limit_s, on_result)
        return [results[task] for task in tasks]
    remaining = len(todo)
    running = _RunningFlights()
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
    return [results[task] for task in tasks]
