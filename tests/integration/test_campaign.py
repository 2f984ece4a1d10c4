"""A real 2-run smoke campaign: every flight a ``dualnav-sim fly`` process with its own companion
process over UDP on 127.0.0.1, real JSBSim and CasADi; then a resume that flies nothing.

The flights are cut at 60 s of sim time to keep CI short; the full 30-run campaign is
``dualnav-sim campaign --runs 30 --jobs 2`` (README, "Results").
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from sim.flight_report import read_truth_csv

POLICIES = ["lq", "fisher-distance", "fisher-drift"]


def campaign(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "sim.cli", "campaign", *map(str, args)], capture_output=True,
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
