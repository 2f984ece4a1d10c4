"""Campaign report mathematics: carrying ended flights forward, RMSE over runs, quantiles, the bound."""

import numpy as np
import pytest

from dualnav.campaign.report import carry_forward, pcrb_of_trajectory, quantiles, rmse_over_runs
from dualnav.missions import load_mission
from dualnav.terrain import load_map


def test_carry_forward_holds_the_last_value_and_is_nan_before_the_first():
    t = np.array([1.0, 2.0, 4.0])
    values = np.array([10.0, 20.0, 40.0])
    grid = np.array([0.0, 1.0, 1.5, 2.0, 3.0, 4.0, 9.0])
    out = carry_forward(t, values, grid)
    assert np.isnan(out[0])
    assert out[1:].tolist() == [10.0, 10.0, 20.0, 20.0, 40.0, 40.0]


def test_carry_forward_of_rows():
    out = carry_forward(np.array([0.0, 1.0]), np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([0.5, 5.0]))
    assert out.tolist() == [[1.0, 2.0], [3.0, 4.0]]


def test_rmse_over_runs_uses_the_runs_with_a_value():
    errors = np.array([[3.0, np.nan, 1.0], [4.0, 2.0, np.nan]])
    rmse = rmse_over_runs(errors)
    assert rmse[0] == pytest.approx(np.sqrt((9 + 16) / 2))
    assert rmse[1] == pytest.approx(2.0)
    assert rmse[2] == pytest.approx(1.0)
    assert np.isnan(rmse_over_runs(np.full((2, 1), np.nan))[0])


def test_quantiles_ignore_missing_values():
    q = quantiles([1.0, None, 3.0, float("nan"), 2.0])
    assert q == {"median": 2.0, "p90": pytest.approx(2.8)}
    assert quantiles([]) == {"median": None, "p90": None}


def test_pcrb_starts_at_the_prior_and_falls_over_rough_terrain_but_not_over_flat():
    mission = load_mission("detour")
    terrain = load_map("detour")
    grid = np.arange(0.0, 200.0)
    def line(east):
        states = np.zeros((grid.size, 6))
        states[:, 0] = 1000.0 + 10.0 * grid
        states[:, 1] = east
        states[:, 2] = -600.0
        states[:, 3] = 10.0
        return states
    flat = pcrb_of_trajectory(line(4000.0), mission, terrain)  # along the plateau's centre line
    rough = pcrb_of_trajectory(line(6500.0), mission, terrain)
    prior = np.sqrt(2) * 300.0
    assert flat[0] == pytest.approx(prior) and rough[0] == pytest.approx(prior)
    assert flat[-1] > 0.9 * prior  # no horizontal information over flat ground (only process noise)
    assert rough[-1] < 30.0  # metres, from 424 m


def test_markdown_table_has_a_row_per_policy_and_dashes_for_missing_values():
    from dualnav.campaign.report import markdown_table

    entry = {"runs": 2, "completed": 2, "reached_target": 2, "crashes": 0,
             "final_error_m": {"median": 12.34, "p90": 20.0}, "miss_distance_m": {"median": 100.0, "p90": 120.0},
             "time_to_target_s": {"median": None, "p90": None},
             "horizontal_rmse_m_at_s": {"60": 300.0, "300": 20.5, "600": None},
             "fallbacks": 3, "fallback_fraction": 0.0015, "solve_time_ms": None, "final_error_under_50_m": 2,
             "time_to_localised_s": {"median": 88.0, "p90": 90.0}, "fallback_causes": {"iteration_limit": 3}}
    table = markdown_table({"per_policy": {"lq": entry,
                                           "fisher-drift": dict(entry, solve_time_ms={"median": 30.0, "p95": 90.0})}})
    lines = table.strip().splitlines()
    assert len(lines) == 4
    assert "RMSE at 600 s" not in lines[0]  # no policy has a value there
    assert lines[2] == ("| `lq` | 2/2 | 2 | 0 | 12.3 | 20.0 | 2 | 100 | – | 88 | 300.0 | 20.5 | "
                        "3 (0.15 %): iteration_limit 3 | – | – |")
    assert lines[3].endswith("| 30.0 | 90.0 |")
