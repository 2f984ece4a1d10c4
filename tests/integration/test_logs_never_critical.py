"""Logs can never stop a flight, and a stopped flight keeps its logs (real processes, real files).

A read-only snapshot folder, a folder made read-only mid-flight and a full disk (a 1 MiB tmpfs) cost
records, counted in ``summary.json``, never the flight; SIGKILL, SIGTERM and SIGINT of the sim and a
companion that dies on its own leave readable logs and say what happened. Read-only and full disks
need a mount (root, as in CI) or, for read-only folders, file permissions (any other user)."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from test_sitl_flight import run_sim

IS_ROOT = os.geteuid() == 0


def _mount(*args) -> None:
    subprocess.run(["mount", *map(str, args)], check=True, capture_output=True, timeout=10)


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], check=False, capture_output=True, timeout=10)


def _can_mount(tmp_path: Path) -> bool:
    if not IS_ROOT or shutil.which("mount") is None:
        return False
    probe = tmp_path / "mount-probe"
    probe.mkdir()
    try:
        _mount("-t", "tmpfs", "-o", "size=64k", "tmpfs", probe)
    except (subprocess.CalledProcessError, OSError):
        return False
    _umount(probe)
    return True


@contextlib.contextmanager
def read_only(path: Path, tmp_path: Path):
    """``path`` (a folder) refuses new files while inside: a read-only tmpfs mounted over it as root
    (root ignores permissions), mode 0555 otherwise."""
    if IS_ROOT:
        if not _can_mount(tmp_path):
            pytest.skip("root without mount(8): cannot make a folder read-only")
        _mount("-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", path)
        try:
            yield
        finally:
            _umount(path)
    else:
        path.chmod(0o555)
        try:
            yield
        finally:
            path.chmod(0o755)


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _rows(path: Path) -> np.ndarray:
    return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def _spawn(out: Path, *args) -> tuple[subprocess.Popen, Path]:
    out.mkdir(parents=True, exist_ok=True)
    err = out.parent / f"{out.name}.sim.stderr"
    proc = subprocess.Popen([sys.executable, "-m", "dualnav.sim.cli", "fly", "detour", "--out", str(out), *map(str,
                             args)],
                            stdout=subprocess.DEVNULL, stderr=open(err, "w"), text=True)
    return proc, err


def _wait_for_rows(proc: subprocess.Popen, path: Path, rows: int, timeout_s: float = 90.0) -> None:
    """Until ``path`` (a CSV with a header) has ``rows`` data rows."""
    deadline = time.monotonic() + timeout_s
    while True:
        assert proc.poll() is None, "the flight ended early"
        assert time.monotonic() < deadline, f"{path.name}: not {rows} rows within {timeout_s:.0f} s"
        if path.exists() and path.read_bytes().count(b"\n") > rows:
            return
        time.sleep(0.01)


def _wait_for_progress(proc: subprocess.Popen, stderr: Path, sim_time_s: int, timeout_s: float = 90.0) -> None:
    """Until the sim's progress line for ``sim_time_s`` (``t=    30/60 s  distance to target ...``, every 30 s of
    sim time) is in its ``stderr``: a sign of the flight's progress outside its output folder."""
    deadline = time.monotonic() + timeout_s
    pattern = re.compile(rf"t=\s*{sim_time_s}/\d+ s  distance to target")
    while not pattern.search(stderr.read_text()):
        assert proc.poll() is None, "the flight ended early"
        assert time.monotonic() < deadline, f"no progress line for t = {sim_time_s} s within {timeout_s:.0f} s"
        time.sleep(0.01)


def _companion_pid(stderr: Path) -> int:
    for _ in range(200):
        found = re.search(r"companion started \(pid (\d+)\)", stderr.read_text())
        if found:
            return int(found.group(1))
        time.sleep(0.05)
    raise AssertionError("no companion pid in the sim's log")


def _pid_gone(pid: int, timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        if Path(f"/proc/{pid}/stat").exists() and Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z":
            return True  # a zombie: dead, waiting for its parent's init to reap it
        time.sleep(0.1)
    return False


def test_a_read_only_snapshot_folder_costs_the_snapshots_only(tmp_path):
    out = tmp_path / "ro-snapshots"
    (out / "particles").mkdir(parents=True)
    with read_only(out / "particles", tmp_path):
        proc = run_sim("fly", "detour", "--out", out, "--time-limit", 20, "--no-plots")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in (out / "companion.stderr").read_text()
    s = _summary(out)
    assert s["end_reason"] == "time_limit" and s["failsafes"] == 0 and s["companion_died"] is None
    assert s["control_steps"] >= 20 and s["companion_exit_code"] == 0
    assert s["log_write_failures"]["companion"] >= 1 and s["log_write_failures"]["sim"] == {}
    assert "cannot write particles/" in (out / "companion.log").read_text()
    assert not list((out / "particles").iterdir())


def test_a_folder_made_read_only_mid_flight_costs_checkpoints_then_they_resume(tmp_path):
    out = tmp_path / "ro-mid-flight"
    proc, err = _spawn(out, "--time-limit", 60, "--no-plots")
    try:
        _wait_for_rows(proc, out / "truth.csv", 6)  # t = 5 s
        with read_only(out, tmp_path):  # as root a mount over it: the open files write on, unseen
            # Until t = 30 s of sim time (a wall-clock second was ~10 s of it once, and all 35 s once the filter
            # got faster): read-only from t = 5 s to t = 30 s, then 30 s of flight to write in again.
            _wait_for_progress(proc, err, 30)
        assert proc.wait(120) == 0, err.read_text()[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
    s = _summary(out)
    assert s["end_reason"] == "time_limit" and s["failsafes"] == 0 and s["companion_died"] is None
    assert s["control_steps"] >= 60
    assert s["log_write_failures"]["companion"] >= 3  # checkpoints, one per control step while read-only
    assert s["log_write_failures"]["sim"] == {}  # the sim's files were open before: they write on
    with np.load(out / "checkpoint.npz") as checkpoint:  # written again once the folder was writable
        assert float(checkpoint["filter_time_s"]) >= 59.0
    assert len(_rows(out / "truth.csv")) == 61


def test_a_full_disk_is_counted_and_the_flight_completes(tmp_path):
    if not _can_mount(tmp_path):
        pytest.skip("a full disk needs a small tmpfs (root and mount(8))")
    out = tmp_path / "full"
    out.mkdir()
    _mount("-t", "tmpfs", "-o", "size=1m", "tmpfs", out)
    try:
        proc = run_sim("fly", "detour", "--out", out, "--time-limit", 40)  # with plots: they do not fit
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert "Traceback" not in proc.stderr
        s = _summary(out)  # written into the space held for it from the start
        failed = s["log_write_failures"]
        assert s["end_reason"] == "time_limit" and s["failsafes"] == 0 and s["companion_died"] is None
        assert s["control_steps"] >= 40
        # which writes fail first depends on timing; the plots (about 0.5 MB) never fit
        assert failed["companion"] >= 1 and failed["sim"].get("plots") == 1
        assert "log writes failed during the flight" in proc.stderr
        truth = _rows(out / "truth.csv")  # every row that fitted is whole
        assert 1 <= len(truth) <= 41 and truth.shape[1] == 12
    finally:
        _umount(out)


def test_sigkill_of_the_sim_keeps_every_row_and_a_summary_that_says_running(tmp_path):
    out = tmp_path / "killed"
    proc, err = _spawn(out, "--time-limit", 120, "--no-plots")
    try:
        companion = _companion_pid(err)
        _wait_for_rows(proc, out / "truth.csv", 21)  # t = 20 s
        proc.kill()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    truth = _rows(out / "truth.csv")
    assert len(truth) >= 21 and np.all(np.diff(truth[:, 0]) == 1.0)  # every row whole, none missing
    assert len(_rows(out / "estimates.csv")) >= 18
    diagnostics = (out / "diagnostics.csv").read_text().splitlines()
    assert len(diagnostics) > 100 and all(len(line.split(",")) == 3 for line in diagnostics)
    assert _summary(out) == {"mission": "detour", "policy": "fisher-drift", "seed": 1, "end_reason": "running"}
    assert _pid_gone(companion)  # the companion does not outlive a killed sim


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_sigint_write_an_interrupted_summary(tmp_path, sig):
    out = tmp_path / sig.name
    proc, err = _spawn(out, "--time-limit", 120)
    try:
        _wait_for_rows(proc, out / "truth.csv", 11)
        proc.send_signal(sig)
        code = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 130, err.read_text()[-3000:]
    assert "Traceback" not in err.read_text()
    s = _summary(out)
    assert s["end_reason"] == "interrupted" and 10.0 <= s["sim_time_s"] < 120.0
    assert s["companion_exit_code"] == 0 and s["companion_died"] is None  # stopped cleanly, not dead
    assert len(_rows(out / "truth.csv")) >= 11 and len(_rows(out / "estimates.csv")) >= 8
    assert (out / "companion_profile.json").exists()
    assert not (out / "trajectory.png").exists()  # an interrupted flight is not plotted: it stops at once


def test_a_companion_that_dies_mid_flight_makes_the_sim_exit_1_saying_so(tmp_path):
    out = tmp_path / "dead-companion"
    proc, err = _spawn(out, "--time-limit", 30, "--no-plots")
    try:
        companion = _companion_pid(err)
        _wait_for_rows(proc, out / "truth.csv", 6)
        os.kill(companion, signal.SIGKILL)  # not a scheduled fault: the runner did not do it
        code = proc.wait(120)
    finally:
        if proc.poll() is None:
            proc.kill()
    stderr = err.read_text()
    assert code == 1, stderr[-3000:]
    assert "Traceback" not in stderr
    assert re.search(r"ERROR the companion exited with status -9 \(SIGKILL\) at t=\d+\.\d s$", stderr.splitlines()[-1])
    s = _summary(out)
    assert s["companion_died"]["exit_code"] == -9 and 5.0 <= s["companion_died"]["t_s"] < 30.0
    assert s["companion_died"]["last_error"] == ""  # killed: it wrote no error, and no info line passes for one
    assert s["end_reason"] == "time_limit" and s["failsafes"] >= 1  # the vehicle held on its own
