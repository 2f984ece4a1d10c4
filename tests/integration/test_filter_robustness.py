"""Slow: the jacksboro mission over ten seeds, the robustness figure docs/results.md reports.

Run with ``python -m pytest --runslow tests/integration/test_filter_robustness.py`` (about 2.5 minutes
here). Each seed changes the process and sensor noise and the filter's draws; the true start and the
300 m prior stay the mission's.
"""

import json
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_jacksboro_localises_over_ten_seeds(tmp_path):
    errors = []
    for seed in range(1, 11):
        out = tmp_path / f"s{seed}"
        proc = subprocess.run([sys.executable, "-m", "dualnav.sim.cli", "fly", "jacksboro", "--out", str(out), "--seed",
                               str(seed), "--no-plots"], capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, proc.stderr[-3000:]
        summary = json.loads((out / "summary.json").read_text())
        assert summary["reached_target"] and not summary["crashed"]
        errors.append(summary["final_horizontal_error_m"])
    localised = sum(e < 30.0 for e in errors)
    assert localised >= 9, errors
