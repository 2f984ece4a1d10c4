"""summary.json's companion_cpu_pct, from the companion's cpu_pct diagnostics."""

from dualnav.sim.runner import companion_cpu


def test_the_summary_of_the_companions_cpu_share():
    log = [(1.0, "cpu_pct", 10.0), (1.0, "ess", 3.0), (2.0, "cpu_pct", 30.0), (3.0, "cpu_pct", 20.0)]
    summary = companion_cpu(log, 25.0)
    assert summary == {"median": 20.0, "p95": 29.0, "max": 30.0, "periods": 3, "budget": 25.0,
                       "periods_over_budget": 1}
    assert companion_cpu([(1.0, "ess", 3.0)], 25.0) is None
