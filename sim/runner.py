"""The mission runner: one ``fly`` from a mission to a folder of logs, a summary and plots.

It starts the vehicle (:class:`sim.flight.Flight`), spawns ``dualnav-companion`` as a separate OS
process talking MAVLink over UDP on 127.0.0.1 (or waits for an external one), flies, stops the
companion, and writes into the output folder:

- ``flight.tlog``: every packet of the vehicle-companion link, both directions, sim-time stamps;
- ``truth.csv``: the true state at every control tick;
- ``estimates.csv``: the companion's published estimate (ODOMETRY) and its covariance, every period;
- ``diagnostics.csv``: the companion's NAMED_VALUE_FLOAT diagnostics (``t_s, name, value``);
- ``mission.toml``: the mission actually flown (after command-line overrides);
- ``summary.json``; ``trajectory.png``; ``errors.png``;
- ``companion.log``, ``companion.stderr`` and ``particles/`` from the companion.

No log is flight-critical (:mod:`link.log_files`): the CSVs are written row by row as the flight goes
(a SIGKILL keeps every row but the one being written), a write that fails (full disk, read-only
folder) is a warning counted in ``summary.json`` ``log_write_failures``, and the flight goes on.
``summary.json`` is written at the start with ``"end_reason": "running"`` into space held for the
final one, so a full disk cannot cost it and a killed sim leaves one that says it never finished;
SIGTERM or SIGINT (Ctrl-C) stop the companion and write the summary with ``"end_reason":
"interrupted"``. It is strict JSON: a figure that is not a finite number is ``null``, its reason in
``nulls``. A companion that dies on its own (not a scheduled fault) is in ``companion_died``, with the
last error line it wrote, and ``dualnav-sim fly`` exits with status 1.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import signal
import subprocess
import threading
import sys
import time
from collections import Counter
from pathlib import Path
from typing import IO

import numpy as np

from dualnav.link.diagnostics import MODE_CODES, fallback_cause_name
from dualnav.link.log_files import reserve_file, rewrite_reserved
from dualnav.missions import Mission, dump_mission
from dualnav.sim.flight import Flight
from dualnav.sim.flight_report import estimation_errors, read_particle_snapshots

__all__ = ["fly", "FlightError", "write_plots", "last_error_line", "die_with_parent", "CompanionProcess",
           "wait_until_ready", "strict_json", "SUMMARY_RESERVE_BYTES"]

#: Disk space held for ``summary.json`` from the start of a flight (a summary is a few kB).
SUMMARY_RESERVE_BYTES = 256 * 1024

log = logging.getLogger(__name__)


def die_with_parent() -> None:
    """``preexec_fn`` for a child process: on Linux, ask the kernel to send it SIGTERM when the thread
    that started it dies (``prctl(PR_SET_PDEATHSIG)``), so that a killed runner or campaign worker
    leaves no orphaned sim or companion behind. Elsewhere: nothing."""
    if _PRCTL is not None:
        _PRCTL(1, 15, 0, 0, 0)  # PR_SET_PDEATHSIG = 1, SIGTERM = 15


def _load_prctl():
    """libc's ``prctl``, loaded once in the parent: the child between fork and exec only calls it."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        return ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _load_prctl()


class FlightError(RuntimeError):
    """A flight that could not be flown (one line for the user; logs so far are kept)."""


def _companion_command(mission_path: Path, port: int, out_dir: Path, resume: bool = False,
                       signing_key_file: str | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "dualnav.companion.cli", "--mission", str(mission_path),
           "--connect", f"udpout:127.0.0.1:{port}", "--log-dir", str(out_dir)]
    if resume:
        cmd.append("--resume")
    if signing_key_file:
        cmd += ["--signing-key-file", signing_key_file]
    return cmd


class CompanionProcess:
    """The spawned ``dualnav-companion`` and the crashes the mission schedules for it.

    ``link.faults.companion_kill_at_s`` lists sim times at which it is killed (SIGKILL: no clean-up,
    as a real crash); with ``companion_restart`` a new process is started
    ``companion_restart_after_s`` of sim time later with ``--resume`` (it re-initialises its filter
    from the checkpoint the previous one wrote). In lockstep the sim waits (wall time, up to
    ``link.connect_timeout_s``) for the new process's first heartbeat, so that the flight does not
    depend on how long the process takes to start.
    """

    def __init__(self, mission: Mission, mission_path: Path, out_dir: Path, signing_key_file: str | None = None):
        self.mission = mission
        self.mission_path = mission_path
        self.out_dir = out_dir
        self.signing_key_file = signing_key_file
        self.proc: subprocess.Popen | None = None
        self.stderr_file: IO[str] | None = None
        self.kills = sorted(mission.link.faults.companion_kill_at_s)
        self.restart_at_s: float | None = None
        self.killed_at_s: list[float] = []
        self.restarted_at_s: list[float] = []
        self.port: int | None = None
        self._killed: set[int] = set()  # pids this runner killed on schedule
        #: a companion that exited on its own during the flight: t_s, exit_code, last_error
        self.died: dict | None = None

    def start(self, port: int, resume: bool = False) -> None:
        self.port = port
        if self.stderr_file is None:
            self.stderr_file = open(self.out_dir / "companion.stderr", "w")
        self.proc = subprocess.Popen(_companion_command(self.mission_path, port, self.out_dir, resume,
                                                        self.signing_key_file),
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self.stderr_file,
                                     preexec_fn=die_with_parent)
        log.info("companion started (pid %d) on udp 127.0.0.1:%d%s", self.proc.pid, port,
                 " (resuming from its checkpoint)" if resume else "")

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def note_death(self, t_s: float) -> None:
        """Record (once) a companion that exited by itself: its status (and signal), and the last error it
        wrote (its last ERROR log line, else the last line of a traceback)."""
        if self.died is not None or self.proc is None or self.proc.poll() is None or self.proc.pid in self._killed:
            return
        if self.stderr_file is not None:
            self.stderr_file.flush()
        code = self.proc.returncode
        reason = companion_error(self.out_dir / "companion.stderr")
        status = f"{code}" + (f" ({signal.Signals(-code).name})" if code < 0 and -code in _SIGNALS else "")
        self.died = {"t_s": round(t_s, 3), "exit_code": code, "status": status, "last_error": reason}
        log.error("t=%.1f s: the companion exited with status %s%s", t_s, status, f": {reason}" if reason else "")

    def on_frame(self, flight: Flight, t_s: float) -> None:
        """Kill and restart on schedule, note a death (called by the flight loop at every frame)."""
        self.note_death(t_s)
        if self.kills and t_s >= self.kills[0] - 1e-9:
            self.kills.pop(0)
            if self.alive():
                assert self.proc is not None  # alive
                self._killed.add(self.proc.pid)
                self.proc.kill()
                self.proc.wait(10)
                self.killed_at_s.append(t_s)
                flight.vehicle.send_statustext(t_s, f"fault injection: companion killed at t={t_s:.1f} s", severity=4)
                faults = self.mission.link.faults
                if faults.companion_restart:
                    self.restart_at_s = t_s + faults.companion_restart_after_s
        if self.restart_at_s is not None and t_s >= self.restart_at_s - 1e-9:
            self.restart_at_s = None
            heard = flight.vehicle.companion.ready_count
            assert self.port is not None  # a restart follows a kill of a started companion
            self.start(self.port, resume=True)
            self.restarted_at_s.append(t_s)
            flight.vehicle.send_statustext(t_s, f"fault injection: companion restarted at t={t_s:.1f} s", severity=5)
            if self.mission.sim.mode == "lockstep":
                reason = wait_until_ready(flight, self.mission.link.connect_timeout_s, self.alive, ready_before=heard)
                if reason is not None:
                    log.warning("restarted companion not ready: %s", reason)

    def stop(self) -> int | None:
        code = _stop(self.proc)
        if self.stderr_file is not None:
            self.stderr_file.close()
            self.stderr_file = None
        return code


def wait_until_ready(flight: Flight, timeout_s: float, alive=lambda: True, ready_before: int = 0) -> str | None:
    """Wait (wall time, up to ``timeout_s``) until the companion sends a HEARTBEAT that is not MAV_STATE_BOOT
    (more than ``ready_before`` of them: a restarted companion's first), logging what it says meanwhile.

    A companion heart-beats with MAV_STATE_BOOT and announces each long start-up step by STATUSTEXT
    ("loading map ...", "building fisher-drift MPC ..."), so that a slow start is told from a dead link.
    Returns None once it is ready, else why not, in one line: the companion exited, or it was heard but
    not ready (naming the last thing it said and when), or nothing was heard at all.
    """
    view = flight.vehicle.companion
    started = time.monotonic()
    deadline = started + timeout_s
    booting_logged = False
    while view.ready_count <= ready_before:
        if not alive():
            return "the companion exited"
        if view.heartbeat_count and not booting_logged:
            booting_logged = True
            log.info("companion heard after %.1f s, starting up (MAV_STATE_BOOT)", time.monotonic() - started)
        now = time.monotonic()
        if now > deadline:
            if view.texts:
                wall, text = view.texts[-1]
                return (f"the companion was still starting up after {timeout_s:.0f} s (link.connect_timeout_s); "
                        f"its last message, {now - wall:.1f} s before: {text!r}")
            if view.heartbeat_count:
                return f"the companion heart-beats but was still starting up after {timeout_s:.0f} s " \
                       "(link.connect_timeout_s)"
            return (f"no companion heartbeat on udp 127.0.0.1:{flight.port} within {timeout_s:.0f} s "
                    "(link.connect_timeout_s): nothing heard from it")
        flight.poll(0.05)
    log.info("companion ready after %.1f s", time.monotonic() - started)
    return None


def last_error_line(path: Path, fallback_to_last_line: bool = False) -> str:
    """A process's one-line reason from its log: the last ERROR line's message (else, optionally, the
    last line), or ''."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    errors = [line.split(" ERROR ", 1)[1] for line in lines if " ERROR " in line]
    if errors:
        return errors[-1]
    return lines[-1] if fallback_to_last_line and lines else ""


_SIGNALS = {int(sig) for sig in signal.Signals}


def companion_error(stderr_path: Path) -> str:
    """The companion's last error from its stderr: the last ERROR log line's message, else the last line
    if it is not a log line (the exception line that ends a traceback), else ''."""
    reason = last_error_line(stderr_path)
    if reason:
        return reason
    last = last_error_line(stderr_path, fallback_to_last_line=True)
    return "" if " companion " in last else last.strip()


def _stop(proc: subprocess.Popen | None) -> int | None:
    if proc is None:
        return None
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


class _Progress:
    """Logs a progress line every ``every_s`` of sim time (and a tty line when interactive)."""

    def __init__(self, mission: Mission, every_s: float = 30.0):
        self.mission = mission
        self.every_s = every_s
        self.next_t = 0.0

    def __call__(self, flight: Flight, t: float, state: np.ndarray) -> None:
        if t + 1e-9 < self.next_t:
            return
        self.next_t = t + self.every_s
        distance = float(np.linalg.norm(state[:2] - flight.final_target()[:2]))
        diag = flight.vehicle.companion.diagnostics
        estimates = flight.vehicle.companion.estimates
        err = float(np.linalg.norm(estimates[-1][1][:2] - state[:2])) if estimates else float("nan")
        log.info("t=%6.0f/%0.f s  distance to target %7.0f m  filter 1σ %6.1f m  true error %6.1f m  ESS %6.0f",
                 t, self.mission.time_limit_s, distance, diag.get("sigma_h_m", float("nan")), err,
                 diag.get("ess", float("nan")))


@contextlib.contextmanager
def _signals_held():
    """SIGINT and SIGTERM ignored while the logs are closed and the summary written (main thread only:
    elsewhere signals are not ours to handle)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def fly(mission: Mission, out_dir: str | Path, terrain, gcs_url: str | None = None,
        external_companion: bool = False, port: int | None = None, plots: bool = True) -> dict:
    """Fly one mission; return the summary (also written to ``out_dir/summary.json``).

    Raises :class:`FlightError` if the flight could not be flown (``summary.json`` then says
    ``"end_reason": "error"`` and why) and ``KeyboardInterrupt`` after writing the summary of an
    interrupted one (``"end_reason": "interrupted"``)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mission_path = out_dir / "mission.toml"
    mission_path.write_text(dump_mission(mission))
    summary_path = out_dir / "summary.json"
    identity = {"mission": mission.name, "policy": mission.policy.name, "seed": mission.seed}
    reserve_file(summary_path, json.dumps({**identity, "end_reason": "running"}), SUMMARY_RESERVE_BYTES)
    port = mission.link.port if port is None else port
    try:
        flight = Flight(mission, terrain, out_dir, port=port, gcs_url=gcs_url)
    except BaseException as exc:
        _write_summary(summary_path, {**identity, "end_reason": "error", "error": str(exc)})
        raise
    companion = None
    companion_exit = None
    interrupted = False
    error: BaseException | None
    try:
        try:
            if external_companion:
                log.info("waiting for a companion on udp 127.0.0.1:%d (mission file for it: %s)", flight.port,
                         mission_path)
                alive = lambda: True  # noqa: E731
                on_frame = None
            else:
                companion = CompanionProcess(mission, mission_path, out_dir)
                companion.start(flight.port)
                alive, on_frame = companion.alive, companion.on_frame
            not_ready = wait_until_ready(flight, mission.link.connect_timeout_s, alive)
            if not_ready is not None:
                if companion is not None and not companion.alive():
                    assert companion.stderr_file is not None and companion.proc is not None  # started above
                    companion.stderr_file.flush()
                    reason = last_error_line(out_dir / "companion.stderr")
                    raise FlightError(f"the companion exited with status {companion.proc.returncode} before "
                                      "connecting" + (f": {reason}" if reason else
                                                      f" (see {out_dir / 'companion.stderr'})"))
                raise FlightError(not_ready)
            log.info("companion connected; flying %s (%s, policy %s, seed %d)", mission.name, mission.sim.mode,
                     mission.policy.name, mission.seed)
            flight.run(alive=alive, progress=_Progress(mission), on_frame=on_frame)
        except KeyboardInterrupt:
            interrupted = True
            outcome = flight.outcome
            outcome.end_reason = "interrupted"
            outcome.sim_time_s = flight.t_s
            if flight._wall_start is not None:
                outcome.wall_time_s = time.monotonic() - flight._wall_start
            log.warning("interrupted at t=%.1f s: stopping the companion, writing the logs", flight.t_s)
    except BaseException as exc:
        error = exc
    else:
        error = None
    with _signals_held():  # one way out, whatever happened: logs closed, companion stopped, a summary written
        if companion is not None and error is None:
            companion.note_death(flight.t_s)
        flight.close()
        if companion is not None:
            companion_exit = companion.stop()
        if error is not None:
            _write_summary(summary_path, {**identity, "end_reason": "error", "error": str(error)})
            raise error
        if plots and not interrupted:
            flight.write_failures.attempt("plots", write_plots, out_dir, mission, terrain, flight)
        summary = build_summary(mission, flight, flight.outcome, companion_exit, companion)
        _write_summary(summary_path, summary)
    if interrupted:
        raise KeyboardInterrupt
    return summary


def _write_summary(path: Path, summary: dict) -> None:
    """Strict JSON into the space :func:`fly` reserved (raises :class:`FlightError` if it cannot)."""
    try:
        rewrite_reserved(path, json.dumps(strict_json(summary), indent=2, allow_nan=False) + "\n")
    except OSError as exc:
        raise FlightError(f"cannot write {path} ({exc.strerror or exc})") from None


#: Why a summary figure can be null, where something more specific than "not finite" is known.
_NULL_REASONS = {"min_height_above_terrain_m": "the vehicle was never over the map (no terrain height under it)"}


def strict_json(summary: dict) -> dict:
    """A copy of ``summary`` whose floats are all finite: each NaN or infinity becomes ``None`` and its
    dotted path goes into ``summary["nulls"]`` with the reason, so that the file is strict JSON
    (RFC 8259 has no NaN) and a reader learns why a figure is missing."""
    nulls: dict[str, str] = {}

    def clean(value, path: str):
        if isinstance(value, float) and not math.isfinite(value):
            nulls[path] = _NULL_REASONS.get(path, f"not a finite number ({value!r})")
            return None
        if isinstance(value, dict):
            return {k: clean(v, f"{path}.{k}" if path else str(k)) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(v, f"{path}[{i}]") for i, v in enumerate(value)]
        return value

    cleaned = clean(summary, "")
    if nulls:
        cleaned["nulls"] = {**cleaned.get("nulls", {}), **nulls}
    return cleaned


def _errors_of(flight: Flight):
    truth = np.array(flight.outcome.truth, dtype=float).reshape(-1, 12)
    est = flight.vehicle.companion.estimates
    est_t = np.array([e[0] for e in est])
    est_mean = np.array([e[1] for e in est]).reshape(-1, 6)
    est_cov = np.array([e[2] for e in est]).reshape(-1, 6, 6)
    return truth, est_mean, estimation_errors(truth[:, 0], truth[:, 1:3], est_t, est_mean, est_cov)


def first_time(diag_log, name: str, default: float | None = None) -> float | None:
    """Sim time of the first ``name`` diagnostic at 1 (``in_c``, ``localised``), else ``default``."""
    for t, n, v in diag_log:
        if n == name and v >= 0.5:
            return round(t, 3)
    return None if default is None else round(default, 3)


def last_value(diag_log, name: str) -> float | None:
    """The last published value of diagnostic ``name`` (None if never published)."""
    for _, n, v in reversed(diag_log):
        if n == name:
            return v
    return None


def end_detail(mission: Mission, outcome, diag_log) -> str:
    """Why the flight ended, in words: for a time limit, whether the estimate was in ``C`` and how far
    the filter was from localised (``sigma_h_m`` is ``sqrt(P_nn + P_ee)``, so 2σ is twice it)."""
    if outcome.end_reason == "target_set":
        return "estimate in the target set" + (" with the filter localised" if mission.target.require_localised else "")
    if outcome.end_reason != "time_limit":
        return outcome.end_reason
    sigma_h = last_value(diag_log, "sigma_h_m")
    two_sigma = "unknown" if sigma_h is None else f"{2 * sigma_h:.0f} m"
    bound = mission.target.localised_2sigma_m
    returned = first_time(diag_log, "returning")
    after = "" if returned is None else f", back after the return deadline at {returned:.0f} s"
    if last_value(diag_log, "in_c") == 1.0:
        return f"time limit: estimate in the target set, filter not localised (2σ {two_sigma} > {bound:g} m){after}"
    if first_time(diag_log, "in_c") is not None:
        return f"time limit: estimate left the target set unlocalised and had not returned (2σ {two_sigma})"
    return f"time limit: estimate never reached the target set (2σ {two_sigma})"


#: ``summary.json`` ``companion_counts``: the companion's counters and the diagnostics that carry them
COMPANION_COUNTS = {"rejected_readings": "refused", "held_readings": "held", "stale_measurements": "stale",
                    "bad_packets": "bad_pkts"}


def counter_total(values) -> int:
    """Total of a counter published over time that restarts from 0 when its process restarts:
    the sum of its increases, a drop counting as a fresh start."""
    total, previous = 0.0, 0.0
    for v in values:
        total += v - previous if v >= previous else v
        previous = v
    return int(round(total))


def companion_cpu(diag_log, budget_pct: float) -> dict | None:
    """``summary.json`` ``companion_cpu_pct``: the companion's CPU share per control period (its ``cpu_pct``
    diagnostic, % of one core): median, p95, max, and the periods over ``companion.cpu_budget_pct``."""
    shares = np.array([v for _, name, v in diag_log if name == "cpu_pct"])
    if not shares.size:
        return None
    return {"median": round(float(np.median(shares)), 1), "p95": round(float(np.percentile(shares, 95)), 1),
            "max": round(float(np.max(shares)), 1), "periods": int(shares.size), "budget": budget_pct,
            "periods_over_budget": int(np.count_nonzero(shares > budget_pct))}


def build_summary(mission: Mission, flight: Flight, outcome, companion_exit: int | None,
                  companion: CompanionProcess | None = None) -> dict:
    """The ``summary.json`` fields (figures of merit named as in docs/design.md, 'Figures of merit')."""
    truth, est_mean, series = _errors_of(flight)
    target = flight.final_target()
    final_state = flight.plant.state
    est = flight.vehicle.companion.estimates
    final_err = float(np.linalg.norm(est[-1][1][:2] - final_state[:2])) if est else None
    diag_log = flight.vehicle.companion.diagnostics_log
    ess = [v for _, name, v in diag_log if name == "ess"]
    solve_ms = np.array([v for _, name, v in diag_log if name == "solve_ms"])
    modes = [v for _, name, v in diag_log if name == "mode"]
    iters = [v for _, name, v in diag_log if name == "iters" and v > 0]
    return {
        "mission": mission.name,
        "policy": mission.policy.name,
        "seed": mission.seed,
        "map": mission.map.spec,
        "mode": mission.sim.mode,
        "end_reason": outcome.end_reason,
        "reached_target": bool(outcome.reached_target),
        "crashed": bool(outcome.crashed),
        "sim_time_s": round(outcome.sim_time_s, 3),
        "wall_time_s": round(outcome.wall_time_s, 3),
        "realtime_factor": round(outcome.sim_time_s / outcome.wall_time_s, 2) if outcome.wall_time_s > 0 else None,
        "time_to_target_s": first_time(diag_log, "in_c", outcome.sim_time_s if outcome.reached_target else None),
        "time_to_localised_s": first_time(diag_log, "localised"),
        "return_deadline_s": first_time(diag_log, "returning"),
        "localised_at_end": last_value(diag_log, "localised") == 1.0,
        "end_detail": end_detail(mission, outcome, diag_log),
        "final_horizontal_error_m": None if final_err is None else round(final_err, 3),
        "horizontal_rmse_m": None if not len(series.t_s) else round(series.rmse_m, 3),
        "final_miss_distance_m": round(float(np.linalg.norm(final_state[:2] - target[:2])), 3),
        "final_filter_2sigma_m": None if not len(series.t_s) else round(float(series.sigma2_m[-1]), 3),
        "min_height_above_terrain_m": round(float(np.nanmin(truth[:, 11])), 3) if len(truth) else None,
        "min_ess": round(min(ess), 1) if ess else None,
        "landed": bool(outcome.landed),
        "failsafes": flight.autopilot.failsafe_count,
        "failsafe_modes": dict(sorted(flight.autopilot.mode_counts.items())),
        "control_steps": len(modes),
        "fallbacks": int(sum(1 for v in modes if v == MODE_CODES["fallback"])),  # α(x̂) after a failed solve
        "fallback_causes": dict(sorted(Counter(fallback_cause_name(v) for _, name, v in diag_log
                                               if name == "fb_cause").items())),
        "solver_failures": int(sum(1 for _, name, v in diag_log if name == "solver_ok" and v == 0.0)),
        "solver_deadline_misses": counter_total(v for _, name, v in diag_log if name == "late"),
        "filter_resets": counter_total(v for _, name, v in diag_log if name == "pf_resets"),
        "solver_iterations_median": (float(np.median(iters)) if iters else None),
        "solve_time_ms": ({"median": round(float(np.median(solve_ms)), 3),
                           "p95": round(float(np.percentile(solve_ms, 95)), 3),
                           "max": round(float(np.max(solve_ms)), 3)} if solve_ms.size else None),
        "companion_cpu_pct": companion_cpu(diag_log, mission.companion.cpu_budget_pct),
        "lockstep_timeouts": outcome.lockstep_timeouts,
        "mission_items": len(flight.vehicle.mission),
        "mission_items_reached": [{"t_s": round(t, 3), "seq": seq} for t, seq in flight.vehicle.items_reached],
        "companion_lost_s": outcome.companion_lost_s,
        "rejected_setpoints": dict(flight.vehicle.rejections),
        # messages with the companion's ids from a second endpoint while the bound one was alive, by type
        "second_endpoint_refused": dict(sorted(flight.vehicle.foreign_endpoint.items())),
        "second_endpoint_refused_by_sender": {sender: dict(sorted(kinds.items())) for sender, kinds
                                              in sorted(flight.vehicle.foreign_senders.items())},
        # the companion's own counters, from its diagnostics (CompanionService._control_step)
        "companion_counts": {key: counter_total(v for _, name, v in diag_log if name == diagnostic)
                             for key, diagnostic in COMPANION_COUNTS.items()},
        "signing": {"enabled": flight.signing_key is not None,
                    "state_file_problems": 0 if flight.signing_state is None else flight.signing_state.problems,
                    "rejected": {f"{reason} {kind}": n for (reason, kind), n
                                 in sorted(flight.link.signature_rejections.items())},
                    "rejected_on_gcs": ({} if flight.gcs is None else
                                        {f"{reason} {kind}": n for (reason, kind), n
                                         in sorted(flight.gcs.signature_rejections.items())})},
        "bad_packets": flight.link.bad_packets,
        "link_faults": (None if flight.faults_to_vehicle is None or flight.faults_to_companion is None else
                        {"to_companion": flight.faults_to_companion.summary(),
                         "to_vehicle": flight.faults_to_vehicle.summary()}),
        "companion_killed_at_s": [] if companion is None else companion.killed_at_s,
        "companion_restarted_at_s": [] if companion is None else companion.restarted_at_s,
        "companion_exit_code": companion_exit,
        "companion_died": None if companion is None else companion.died,
        # failed writes by file (sim) and in all (companion): warnings, the flight flew on (link.log_files)
        "log_write_failures": {"sim": dict(sorted(flight.write_failures.counts.items())),
                               "companion": counter_total(v for _, name, v in diag_log if name == "log_fail")},
        "messages": {"sent": dict(sorted(flight.link.sent.items())),
                     "received": dict(sorted(flight.link.received.items()))},
        "events": [{"t_s": round(t, 3), "text": text} for t, text in flight.vehicle.statustexts],
        "profile_s": {"sim": {k: round(v, 3) for k, v in flight.profile_s.items()},
                      "companion": _read_json(flight.out_dir / "companion_profile.json")},
        "peak_rss_mb": peak_rss_mb(),
    }


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def peak_rss_mb() -> dict:
    """Peak resident memory of this process (the sim) and of its largest finished child (the
    companion), MB: ``getrusage(...).ru_maxrss`` (KiB on Linux)."""
    import resource

    return {"sim": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "companion": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1)}


def write_plots(out_dir: Path, mission: Mission, terrain, flight: Flight) -> None:
    """``trajectory.png`` and ``errors.png`` of one flight."""
    # matplotlib only when there are plots to draw: its import cost a flight without plots 0.4-0.8 s of CPU
    from dualnav.sim.plots import plot_errors, plot_trajectory

    truth, est_mean, series = _errors_of(flight)
    snapshots = read_particle_snapshots(out_dir / "particles")
    title = f"{mission.name}: policy {mission.policy.name}, seed {mission.seed}"
    plot_trajectory(out_dir / "trajectory.png", terrain, truth[:, 1:3], est_mean[:, :2], snapshots,
                    flight.final_target(), prior_ne=np.array(mission.prior.position_ned_m[:2]), title=title,
                    waypoints_ne=flight.mission_positions()[:, :2])
    plot_errors(out_dir / "errors.png", series, title=title)
