"""The flights of a Monte Carlo campaign: what each (run, policy) flight is, where its folder is, when it
is complete, and :func:`fly_task`, which flies one as a ``dualnav-sim fly`` OS process (which starts its
own companion process on its own free UDP ports on 127.0.0.1). :mod:`dualnav.campaign.campaign_runner`
flies a whole campaign of them.

Run ``j`` (0-based) uses the seed ``base_seed + j`` for every policy and draws the true start from the
prior with that seed's ``truth_start`` stream, so for a given run every policy starts from the same true
state and sees the same process-noise and sensor-noise streams (:func:`dualnav.missions.seed_streams`: the
policy's own draws come from a separate stream and shift nothing).

Layout of the output folder::

    DIR/campaign.toml                 the base mission (a resumed campaign must match it)
    DIR/flights/POLICY/run-JJJ/       one flight folder each (see dualnav.sim.runner), plus flight.log
    DIR/flights/POLICY/run-JJJ/failed.json   why a flight failed (it is flown again on resume)
    DIR/campaign.json, rmse.png, trajectory.png, errors.png   (dualnav.campaign.report)

A flight is complete when its ``summary.json`` is there and names its seed and policy (and its end
reason is not one of an unfinished flight); complete flights are not flown again, so an interrupted
campaign resumes where it stopped. A flight that fails (non-zero exit, no summary, or a hung process past
its wall-clock limit) is recorded and the others go on.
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
from dataclasses import dataclass
from pathlib import Path

from dualnav.missions import Mission, dump_mission
from dualnav.missions import POLICY_NAMES
from dualnav.sim.runner import die_with_parent, last_error_line

__all__ = ["CampaignError", "FlightTask", "FlightResult", "plan_tasks", "flight_command", "fly_task", "is_complete",
           "check_campaign_folder", "parse_policies", "campaign_shape", "RunningFlights"]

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
    command = [sys.executable, "-m", "dualnav.sim.cli", "fly", str(mission_path), "--out", str(task.out_dir)]
    if not plots:
        command.append("--no-plots")
    return command


class RunningFlights:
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
             command_for: Callable[[FlightTask, Path, bool], list[str]] | None = None,
             running: RunningFlights | None = None, should_stop: Callable[[], bool] | None = None) -> FlightResult:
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
