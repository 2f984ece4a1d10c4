"""The companion's CPU share per control period, and the budget's excursions."""

import pytest

from dualnav.companion.cpu_share import CpuBudget, CpuMeter, cpu_share_pct


def test_share_is_cpu_over_wall_in_percent_of_a_core():
    assert cpu_share_pct(0.25, 1.0) == pytest.approx(25.0)
    assert cpu_share_pct(1.5, 1.0) == pytest.approx(150.0)  # two threads busy
    assert cpu_share_pct(0.1, 0.0) is None


def test_the_meter_measures_between_ticks_with_its_clocks():
    cpu, wall = iter([0.0, 0.2, 0.9]), iter([10.0, 11.0, 12.0])
    meter = CpuMeter(cpu_clock=lambda: next(cpu), wall_clock=lambda: next(wall))
    assert meter.tick() is None
    assert meter.tick() == pytest.approx(20.0)
    assert meter.tick() == pytest.approx(70.0)


def test_the_budget_reports_each_excursion_once():
    budget = CpuBudget(50.0)
    starts = [budget.observe(s) for s in (10.0, 60.0, 70.0, 40.0, 55.0, 50.0)]
    assert starts == [False, True, False, False, True, False]  # 50 is not over 50
    assert (budget.periods, budget.over, budget.excursions) == (6, 3, 2)


def test_a_real_process_share_is_between_zero_and_the_cores():
    import os
    import time

    meter = CpuMeter()
    meter.tick()
    end = time.monotonic() + 0.2
    while time.monotonic() < end:  # busy: about one core
        pass
    share = meter.tick()
    assert 0.0 < share <= 100.0 * (os.cpu_count() or 1) + 5.0


def test_the_companion_runs_its_native_thread_pools_on_one_thread():
    import numpy as np
    from threadpoolctl import threadpool_info, threadpool_limits

    from dualnav.companion.cli import one_thread_per_pool

    np.ones((64, 64)) @ np.ones((64, 64))  # numpy's BLAS loaded
    with threadpool_limits(limits=None):  # restored at the end, whatever one_thread_per_pool set
        one_thread_per_pool()
        pools = threadpool_info()
        assert pools and all(pool["num_threads"] == 1 for pool in pools), pools
