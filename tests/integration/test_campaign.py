"""A real 2-run smoke campaign: every flight a ``dualnav-sim fly`` process with its own companion
process over UDP on 127.0.0.1, real JSBSim and CasADi; then a resume that flies nothing.

The flights are cut at 60 s of sim time to keep CI short; the full 30-run campaign is
``dualnav-campaign --runs 30 --jobs 2`` (docs/results.md).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from dualnav.sim.flight_report import read_truth_csv

POLICIES = ["lq", "fisher-distance", "fisher-drift"]


def campaign(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "dualnav.campaign.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("campaign")
    result = campaign("detour", "--runs", 2, "--policies", ",".join(POLICIES), "--out", out, "--jobs", 2,
                      "--time-limit", 60, "--seed", 5)
    return out, result


def test_smoke_campaign_writes_its_report(smoke):
    out, result = smoke
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads((out / "campaign.json").read_text())
    assert report["runs"] == 2 and report["policies"] == POLICIES and report["seeds"] == [5, 6]
    for policy in POLICIES:
        entry = report["per_policy"][policy]
        assert entry["completed"] == 2 and entry["failed"] == 0 and entry["crashes"] == 0
        assert entry["final_error_m"]["median"] > 0.0
        assert entry["horizontal_rmse_m_at_s"]["30"] > 0.0 and entry["horizontal_rmse_m_at_s"]["60"] > 0.0
        assert entry["control_steps"] >= 2 * 60
        assert entry["solve_time_ms"]["median"] > 0.0
        assert 0.0 <= entry["fallback_fraction"] <= 1.0
    assert len(report["flights"]) == 6
    for name in ("rmse.png", "trajectory.png", "errors.png"):
        assert (out / name).stat().st_size > 10_000, name
    assert "campaign report" in result.stderr


def test_common_random_numbers_give_every_policy_the_same_true_start(smoke):
    out, _ = smoke
    for run in ("run-000", "run-001"):
        starts = []
        for policy in POLICIES:
            truth = read_truth_csv(out / "flights" / policy / run / "truth.csv")
            starts.append([truth[k][0] for k in ("north_m", "east_m", "down_m")])
        assert np.ptp(np.array(starts), axis=0).max() == 0.0
    first = read_truth_csv(out / "flights" / "lq" / "run-000" / "truth.csv")
    second = read_truth_csv(out / "flights" / "lq" / "run-001" / "truth.csv")
    assert first["north_m"][0] != second["north_m"][0]  # runs differ from one another


def test_resuming_a_complete_campaign_flies_nothing(smoke):
    out, _ = smoke
    before = {p: (out / "flights" / p / "run-000" / "summary.json").stat().st_mtime_ns for p in POLICIES}
    result = campaign("detour", "--runs", 2, "--policies", ",".join(POLICIES), "--out", out, "--jobs", 2,
                      "--time-limit", 60, "--seed", 5, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "0 flights to fly (6 complete already)" in result.stderr
    assert before == {p: (out / "flights" / p / "run-000" / "summary.json").stat().st_mtime_ns for p in POLICIES}


def test_a_resume_with_other_options_is_refused(smoke):
    out, _ = smoke
    result = campaign("detour", "--runs", 2, "--out", out, "--time-limit", 90, timeout=120)
    assert result.returncode == 2
    assert "different mission" in result.stderr
    assert "Traceback" not in result.stderr


def _flight_files(out, name):
    return {(p, r): (out / "flights" / p / r / name).read_bytes() for p in POLICIES for r in ("run-000", "run-001")}


def test_a_campaign_on_a_dask_cluster_gives_the_local_results(smoke, tmp_path):
    """The smoke campaign again, every flight a task on a two-worker LocalCluster: the same truths."""
    from distributed import LocalCluster

    local, _ = smoke
    out = tmp_path / "cluster"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        result = campaign("detour", "--runs", 2, "--policies", ",".join(POLICIES), "--out", out, "--time-limit", 60,
                          "--seed", 5, "--scheduler", cluster.scheduler_address)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Dask cluster tcp://127.0.0.1" in result.stderr and "2 workers" in result.stderr
    assert _flight_files(out, "truth.csv") == _flight_files(local, "truth.csv")
    ours = json.loads((out / "campaign.json").read_text())["per_policy"]
    theirs = json.loads((local / "campaign.json").read_text())["per_policy"]
    for policy in POLICIES:
        assert ours[policy]["final_error_m"] == theirs[policy]["final_error_m"]
        assert ours[policy]["completed"] == 2
    assert not list(out.rglob("checkpoint.npz"))  # not brought back from the workers
    # and resuming through the cluster flies nothing
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        again = campaign("detour", "--runs", 2, "--policies", ",".join(POLICIES), "--out", out, "--time-limit", 60,
                         "--seed", 5, "--scheduler", cluster.scheduler_address, timeout=120)
    assert again.returncode == 0 and "0 flights to fly (6 complete already)" in again.stderr


def _flight_in_the_air(since_wall: float) -> bool:
    """A worker's flight folder (``$TMPDIR/dualnav-flight-*/flight``) written since ``since_wall`` holds truth rows."""
    for path in Path(tempfile.gettempdir()).glob("dualnav-flight-*/flight/truth.csv"):
        try:
            stat = path.stat()
        except FileNotFoundError:  # the flight ended and its folder went between the glob and the stat
            continue
        if stat.st_mtime >= since_wall and stat.st_size > 300:
            return True
    return False


def test_flights_of_a_lost_worker_are_flown_again(tmp_path):
    import os
    import signal
    import threading
    import time

    from distributed import Client, LocalCluster

    from dualnav.campaign.campaign_runner import run_campaign
    from dualnav.missions import load_mission

    mission = load_mission("detour").with_overrides(time_limit_s=120.0, seed=11)
    results = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        pids = client.run(os.getpid)
        runner = threading.Thread(target=lambda: results.extend(run_campaign(
            mission, tmp_path / "c", 2, ["lq"], scheduler=cluster.scheduler_address)))
        runner.start()
        victim, deadline, started_wall = None, time.monotonic() + 60, time.time()
        while victim is None and time.monotonic() < deadline:
            busy = [w for w, keys in client.processing().items() if keys]
            # kill a worker once a flight is in the air: a worker flies in a temporary folder of its own
            # (campaign.cluster), whose truth.csv gets a row a second of sim time
            if busy and _flight_in_the_air(started_wall):
                victim = busy[0]
            time.sleep(0.1)
        assert victim is not None, "no flight started on the cluster"
        os.kill(pids[victim], signal.SIGKILL)
        runner.join(300)
    assert not runner.is_alive()
    assert [r.status for r in results] == ["done", "done"]
    for r in results:
        assert (r.task.out_dir / "summary.json").exists()
