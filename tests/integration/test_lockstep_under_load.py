"""A lockstep flight does not depend on how busy the machine is.

The same fisher-drift flight (real sim and companion processes over UDP on 127.0.0.1) is flown on a
quiet machine and again while two busy loops hold both cores for the flight's duration. In lockstep
the MPC's budget is Ipopt's iteration limit, not wall time (``policy.solve_budget = "auto"``), so the
two ``truth.csv`` files must be byte-identical. The mission's solve deadline is cut to 30 ms so that,
were wall time still the budget, the loaded flight would fall back to alpha at many steps (its solves
take 15-50 ms here on a quiet machine) and fly another path.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from dualnav.missions import dump_mission, load_mission

BUSY_LOOP = "import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end:\n    pass\n"


def fly(mission_path: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dualnav.sim.cli", "fly", str(mission_path), "--out", str(out),
                           "--no-plots"],
                          capture_output=True, text=True, timeout=600)


def write_mission(tmp_path: Path, budget: str = "auto") -> Path:
    mission = load_mission("detour").with_overrides(time_limit_s=45.0, policy__name="fisher-drift",
                                                     policy__solve_deadline_s=0.03, policy__solve_budget=budget)
    path = tmp_path / f"mission-{budget}.toml"
    path.write_text(dump_mission(mission))
    return path


def fly_loaded(mission_path: Path, out: Path, seconds: float = 240.0) -> subprocess.CompletedProcess:
    """Fly while two busy loops (bounded: ``seconds`` at most, killed when the flight ends) load the cores."""
    loops = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP.format(seconds=seconds)]) for _ in range(2)]
    try:
        time.sleep(0.5)
        return fly(mission_path, out)
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()


def test_a_lockstep_flight_under_load_gives_a_byte_identical_truth(tmp_path):
    mission_path = write_mission(tmp_path)
    quiet = fly(mission_path, tmp_path / "quiet")
    assert quiet.returncode == 0, quiet.stderr[-3000:]
    loaded = fly_loaded(mission_path, tmp_path / "loaded")
    assert loaded.returncode == 0, loaded.stderr[-3000:]
    truth = (tmp_path / "quiet" / "truth.csv").read_bytes()
    assert truth.count(b"\n") > 40
    assert (tmp_path / "loaded" / "truth.csv").read_bytes() == truth
    for name in ("quiet", "loaded"):
        summary = json.loads((tmp_path / name / "summary.json").read_text())
        assert summary["solver_deadline_misses"] == 0 and summary["lockstep_timeouts"] == 0
        assert summary["control_steps"] > 40 and summary["solver_iterations_median"] > 0
