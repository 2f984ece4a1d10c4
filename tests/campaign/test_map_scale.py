"""The map-scale campaign's command lines and table (the flights themselves are dualnav-campaigns)."""

from pathlib import Path

from dualnav.campaign.map_scale import campaign_command, grid_label, main, scale_table


def test_each_grid_is_a_campaign_of_the_same_route_with_its_cell_size():
    native = campaign_command("lake-front", "native", 5, "fisher-drift,lq", Path("out"), 2)
    coarse = campaign_command("lake-front", "600", 5, "fisher-drift,lq", Path("out"), None)
    assert native[2:] == ["dualnav.campaign.cli", "lake-front", "--runs", "5", "--policies", "fisher-drift,lq",
                          "--out", "out", "--jobs", "2"]
    assert coarse[-2:] == ["--set", "map.cell_m=600.0"] and "--jobs" not in coarse
    assert grid_label("native") == "native" and grid_label("2000") == "2000 m"


def entry(arrived, median, fallbacks, steps, causes=None):
    return {"runs": 3, "reached_target": arrived, "final_error_m": {"median": median},
            "fallbacks": fallbacks, "fallback_fraction": fallbacks / steps, "fallback_causes": causes or {}}


def test_the_table_gives_the_ratio_of_medians_and_the_fallback_share():
    results = {"lake-front": {"native": {"per_policy": {"fisher-drift": entry(3, 10.0, 2, 1000, {"iteration_limit": 2}),
                                                         "lq": entry(0, 250.0, 0, 1000)}}}}
    lines = scale_table(results, ["fisher-drift", "lq"]).strip().splitlines()
    assert len(lines) == 3
    assert lines[2] == ("| `lake-front` | native | 3/3 | 0/3 | 10.0 | 250.0 | 0.04 | 2 (0.20 %): iteration_limit 2 | "
                        "0 (0.00 %) |")


def test_a_bad_cell_size_is_one_line_and_exit_2(caplog):
    assert main(["--cells", "native,-5", "--runs", "1", "--out", "/nonexistent/never-written"]) == 2
    assert "--cells" in caplog.text
