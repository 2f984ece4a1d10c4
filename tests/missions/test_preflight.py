"""The flight plan against the map: start, waypoints and target on it, the start above the terrain."""

import dataclasses

import numpy as np
import pytest

from dualnav.missions import MissionError, load_mission
from dualnav.missions.preflight import START_CLEARANCE_M, check_flight_plan, flight_plan_positions, is_on_map
from dualnav.missions.schema import StartSpec, TargetSpec, WaypointSpec
from dualnav.terrain import TerrainMap


@pytest.fixture(scope="module")
def slope():
    """A 10 km square plane rising 0.1 m per metre east from 100 m: elevation 100 + 0.1 e."""
    north = east = np.linspace(0.0, 10000.0, 11)
    return TerrainMap(north, east, 100.0 + 0.1 * np.tile(east, (11, 1)), name="slope")


def mission(start=(5000.0, 5000.0, -1000.0), target=(6000.0, 6000.0, -1000.0), waypoints=(), from_prior=False):
    base = load_mission("detour")
    start_spec = StartSpec(position_ned_m=None, sample_from_prior=True) if from_prior else StartSpec(start)
    return dataclasses.replace(base, start=start_spec, target=TargetSpec(position_ned_m=target),
                               waypoints=tuple(waypoints), source="m.toml",
                               prior=dataclasses.replace(base.prior, position_ned_m=start))


def test_a_plan_on_the_map_above_the_terrain_passes(slope):
    plan = mission(waypoints=[WaypointSpec((1000.0, 9000.0, -1500.0)), WaypointSpec(kind="return")])
    assert check_flight_plan(plan, slope) is None
    # what was checked: the start, the waypoint with a position (not the return), the target
    assert [key for key, _ in flight_plan_positions(plan)] == ["start.position_ned_m", "waypoints[0].position_ned_m",
                                                               "target.position_ned_m"]
    corner = mission(start=(0.0, 10000.0, -1100.0 - START_CLEARANCE_M))  # the corner (ground 1100 m), 10 m up
    assert check_flight_plan(corner, slope) is None
    with pytest.raises(MissionError, match="9.9 m above the terrain"):  # 10 cm lower: refused
        check_flight_plan(mission(start=(0.0, 10000.0, -1100.0 - START_CLEARANCE_M + 0.1)), slope)


def test_every_built_in_mission_passes():
    from dualnav.missions import builtin_missions
    from dualnav.terrain import load_map

    for name in builtin_missions():
        m = load_mission(name)
        terrain = load_map(m.resolve_map_path())
        assert check_flight_plan(m, terrain) is None, name
        assert all(is_on_map(p[0], p[1], terrain.extent) for _, p in flight_plan_positions(m)), name


def test_a_start_below_the_terrain_names_the_height(slope):
    with pytest.raises(MissionError) as info:
        check_flight_plan(mission(start=(5000.0, 5000.0, -500.0)), slope)
    assert str(info.value) == ("m.toml: start.position_ned_m = [5000, 5000, -500] is 100.0 m below the terrain "
                               "(elevation 600.0 m there, so down must be <= -610); "
                               "the start must be at least 10 m above it")


def test_a_start_just_above_the_terrain_is_refused(slope):
    with pytest.raises(MissionError, match="is 5.0 m above the terrain"):
        check_flight_plan(mission(start=(5000.0, 5000.0, -605.0)), slope)


def test_a_start_off_the_map_names_the_extent(slope):
    with pytest.raises(MissionError) as info:
        check_flight_plan(mission(start=(-50.0, 5000.0, -1000.0)), slope)
    assert str(info.value) == ("m.toml: start.position_ned_m = [-50, 5000, -1000] is off the map "
                               "(slope covers north 0..10000 m, east 0..10000 m)")


def test_a_start_drawn_from_the_prior_is_checked_at_the_prior_mean(slope):
    with pytest.raises(MissionError, match=r"prior.position_ned_m \(the start's mean, start.sample_from_prior = "
                                           r"true\) = \[5000, 20000, -1000\] is off the map"):
        check_flight_plan(mission(start=(5000.0, 20000.0, -1000.0), from_prior=True), slope)
    with pytest.raises(MissionError, match="the start's mean.* below the terrain"):
        check_flight_plan(mission(start=(5000.0, 5000.0, 0.0), from_prior=True), slope)


def test_a_target_1400_km_off_the_map_is_refused(slope):
    with pytest.raises(MissionError, match=r"target.position_ned_m = \[1.4e\+06, 5000, -1000\] is off the map"):
        check_flight_plan(mission(target=(1.4e6, 5000.0, -1000.0)), slope)


def test_a_waypoint_off_the_map_is_named_by_its_index(slope):
    waypoints = [WaypointSpec((1000.0, 1000.0, -1000.0)), WaypointSpec((1000.0, 10001.0, -1000.0))]
    with pytest.raises(MissionError, match=r"waypoints\[1\].position_ned_m = \[1000, 10001, -1000\] is off the map"):
        check_flight_plan(mission(waypoints=waypoints), slope)


def test_positions_are_listed_in_mission_order():
    m = mission(waypoints=[WaypointSpec((1.0, 2.0, 3.0)), WaypointSpec(kind="return")])
    assert [key for key, _ in flight_plan_positions(m)] == ["start.position_ned_m", "waypoints[0].position_ned_m",
                                                           "target.position_ned_m"]


def test_on_the_map_is_the_closed_rectangle():
    extent = (0.0, 10.0, -5.0, 5.0)
    assert is_on_map(0.0, -5.0, extent) and is_on_map(10.0, 5.0, extent)
    assert not is_on_map(10.001, 0.0, extent) and not is_on_map(5.0, -5.001, extent)
    assert not is_on_map(float("nan"), 0.0, extent)
