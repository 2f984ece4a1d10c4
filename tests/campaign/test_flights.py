"""Campaign orchestration: the task plan, resumption, failure tolerance, and the folder check.

The flight command is injected (a tiny Python process that writes a summary or fails), so these run
in a second; the real flights are in tests/integration/test_campaign.py.
"""

import json
import sys
from pathlib import Path

import pytest

from dualnav.campaign.campaign_runner import run_campaign
from dualnav.campaign.flights import CampaignError, is_complete, parse_policies, plan_tasks
from dualnav.missions import load_mission


def fake_flight(fail_seeds=(), hang_seeds=()):
    """A command builder whose 'flight' writes a summary.json for its seed and policy (or exits 3)."""

    def command(task, mission_path, plots):
        script = (
            "import json, sys, time, pathlib\n"
            f"seed, policy, out = {task.seed}, {task.policy!r}, pathlib.Path({str(task.out_dir)!r})\n"
            f"if seed in {tuple(hang_seeds)!r}: time.sleep(60)\n"
            f"if seed in {tuple(fail_seeds)!r}:\n"
            "    print('12:00:00 ERROR the map is broken', file=sys.stderr); sys.exit(3)\n"
            "assert pathlib.Path(sys.argv[1]).exists()\n"
            "(out / 'summary.json').write_text(json.dumps({'seed': seed, 'policy': policy}))\n"
        )
        return [sys.executable, "-c", script, str(mission_path)]

    return command


@pytest.fixture
def mission():
    return load_mission("detour").with_overrides(seed=10)


def test_plan_is_run_major_with_common_seeds(tmp_path):
    tasks = plan_tasks(tmp_path, 3, ["lq", "fisher-drift"], 10)
    assert [(t.run, t.policy, t.seed) for t in tasks[:4]] == [(0, "lq", 10), (0, "fisher-drift", 10),
                                                            (1, "lq", 11), (1, "fisher-drift", 11)]
    assert tasks[-1].out_dir == tmp_path / "flights" / "fisher-drift" / "run-002"


def test_policies_are_checked():
    assert parse_policies("lq, fisher-drift") == ["lq", "fisher-drift"]
    with pytest.raises(CampaignError, match="unknown policy 'pid'"):
        parse_policies("lq,pid")
    with pytest.raises(CampaignError, match="twice"):
        parse_policies("lq,lq")


def test_campaign_mission_of_a_run_samples_the_start_from_the_prior(mission):
    run = mission.for_campaign_run(13, "lq")
    assert run.seed == 13 and run.policy.name == "lq"
    assert run.start.sample_from_prior and run.start.position_ned_m is None
    assert run.prior == mission.prior and run.target == mission.target


def test_failed_flights_are_recorded_and_the_rest_complete(tmp_path, mission):
    results = run_campaign(mission, tmp_path, 3, ["alpha", "lq"], jobs=2, command_for=fake_flight(fail_seeds=(11,)))
    status = {(r.task.seed, r.task.policy): r.status for r in results}
    assert status == {(10, "alpha"): "done", (10, "lq"): "done", (11, "alpha"): "failed", (11, "lq"): "failed",
                      (12, "alpha"): "done", (12, "lq"): "done"}
    failed = json.loads((tmp_path / "flights" / "lq" / "run-001" / "failed.json").read_text())
    assert failed["reason"] == "exit status 3: the map is broken"
    # every flight folder has the mission it flew
    written = load_mission(str(tmp_path / "flights" / "lq" / "run-002" / "mission.toml"))
    assert written.seed == 12 and written.start.sample_from_prior


def test_resume_flies_only_what_is_not_complete(tmp_path, mission):
    run_campaign(mission, tmp_path, 2, ["alpha"], jobs=1, command_for=fake_flight(fail_seeds=(11,)))
    complete_before = (tmp_path / "flights" / "alpha" / "run-000" / "summary.json").stat().st_mtime_ns
    results = run_campaign(mission, tmp_path, 2, ["alpha"], jobs=1, command_for=fake_flight())
    assert [r.status for r in results] == ["skipped", "done"]
    assert (tmp_path / "flights" / "alpha" / "run-000" / "summary.json").stat().st_mtime_ns == complete_before
    assert not (tmp_path / "flights" / "alpha" / "run-001" / "failed.json").exists()
    assert all(is_complete(r.task) for r in results)


def test_a_hung_flight_is_killed_at_its_wall_limit(tmp_path, mission):
    results = run_campaign(mission, tmp_path, 1, ["alpha"], jobs=1, wall_limit_s=1.0,
                           command_for=fake_flight(hang_seeds=(10,)))
    assert results[0].status == "failed" and "wall time" in results[0].reason
    assert results[0].wall_s < 30


def test_a_folder_of_another_mission_is_refused(tmp_path, mission):
    run_campaign(mission, tmp_path, 1, ["alpha"], jobs=1, command_for=fake_flight())
    with pytest.raises(CampaignError, match="different mission"):
        run_campaign(mission.with_overrides(time_limit_s=100.0), tmp_path, 1, ["alpha"], command_for=fake_flight())


def test_run_count_is_checked(tmp_path):
    with pytest.raises(CampaignError, match="--runs"):
        plan_tasks(Path(tmp_path), 0, ["lq"], 0)


def test_sigterm_stops_the_campaign_and_its_flights(tmp_path):
    """A terminated campaign stops the flights it started (they run in their own sessions) and exits 130."""
    import signal
    import subprocess
    import time

    script = (
        "import sys\n"
        "from dualnav.campaign.campaign_runner import run_campaign\n"
        "from dualnav.campaign.cli import _terminate_like_interrupt\n"
        "import signal\n"
        "signal.signal(signal.SIGTERM, _terminate_like_interrupt)\n"
        "from dualnav.missions import load_mission\n"
        "def command(task, mission_path, plots):\n"
        "    return [sys.executable, '-c', 'import time, pathlib; pathlib.Path(%r).write_text(\"x\"); time.sleep(120)'"
        " % str(task.out_dir / 'started')]\n"
        "try:\n"
        f"    run_campaign(load_mission('detour'), {str(tmp_path)!r}, 2, ['alpha'], jobs=2, "
        "command_for=command)\n"
        "except KeyboardInterrupt:\n"
        "    sys.exit(130)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    started = [tmp_path / "flights" / "alpha" / f"run-00{j}" / "started" for j in (0, 1)]
    deadline = time.monotonic() + 60
    while not all(p.exists() for p in started) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert all(p.exists() for p in started)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 130
    result = subprocess.run(["pgrep", "-f", str(tmp_path / "flights")], capture_output=True, text=True)
    assert result.stdout.strip() == ""  # no flight left behind
    assert not any((tmp_path / "flights" / "alpha" / f"run-00{j}" / "summary.json").exists() for j in (0, 1))


def test_campaign_shape_is_read_from_the_folder(tmp_path, mission):
    from dualnav.campaign.flights import campaign_shape

    run_campaign(mission, tmp_path, 3, ["fisher-drift", "lq"], jobs=2, command_for=fake_flight(fail_seeds=(12,)))
    assert campaign_shape(tmp_path) == (3, ["lq", "fisher-drift"])
    with pytest.raises(CampaignError, match="no campaign flights"):
        campaign_shape(tmp_path / "elsewhere")


def test_flights_per_hour_is_flights_over_hours():
    from dualnav.campaign.campaign_runner import _children_cpu_s, flights_per_hour

    # the figure of campaign/cluster.py's docstring: 90 flights in 23 min 52 s on 2 cores
    assert flights_per_hour(90, (23 * 60 + 52) * 2 / 3600) == pytest.approx(113.1, abs=0.1)
    assert flights_per_hour(3, 0.0) is None
    assert _children_cpu_s() >= 0.0
