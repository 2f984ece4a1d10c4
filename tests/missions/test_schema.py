"""Mission schema: built-ins load, round trips, and every bad value names its key."""

import os
import tomllib

import pytest

from dualnav.missions import MissionError, builtin_missions, dump_mission, load_mission, parse_mission, seed_streams


def _base() -> dict:
    return tomllib.loads(dump_mission(load_mission("detour")))


def test_builtin_missions_load():
    names = builtin_missions()
    assert "detour" in names and "jacksboro" in names
    for name in names:
        mission = load_mission(name)
        assert mission.map.spec
        assert mission.time_limit_s > 0


def test_default_mission_is_detour_with_the_dual_controller():
    mission = load_mission(None)
    assert mission.map.name == "detour"
    assert mission.policy.name == "fisher-drift"
    assert mission.target.require_localised and mission.target.localised_2sigma_m == 50.0


def test_arrival_and_budget_keys_are_checked():
    for section, key, value, message in (("target", "localised_2sigma_m", 0.0, "must be > 0"),
                                         ("target", "relocalise_2sigma_m", 10.0, "must be >= target.localised"),
                                         ("policy", "solve_budget", "cpu", "must be one of"),
                                         ("policy.fisher-drift", "seek_radius_m", -1.0, "must be >= 0")):
        data = tomllib.loads(dump_mission(load_mission("detour")))
        table = data
        for part in section.split("."):
            table = table[part]
        table[key] = value
        with pytest.raises(MissionError, match=f"{section}.{key}: {message}"):
            parse_mission(data, source="m.toml")


def test_dump_round_trip():
    mission = load_mission("detour")
    again = parse_mission(tomllib.loads(dump_mission(mission)), source=mission.source)
    assert again == mission


@pytest.mark.parametrize("section,key,value,expected", [
    (None, "bogus", 1, "bogus: unknown key"),
    ("plant", "u_max_m_s2", -1.0, "plant.u_max_m_s2: must be > 0"),
    ("plant", "dampnig_c", 0.1, "plant.dampnig_c: unknown key"),
    ("filter", "n_particles", 2.5, "filter.n_particles: must be an integer"),
    ("filter", "resampling", "residual", "filter.resampling"),
    ("filter", "jitter_cap", -1.0, "filter.jitter_cap: must be > 0"),
    ("filter", "jitter_cap", 0.0, "filter.jitter_cap: must be > 0 (0, the uncapped kernel, was removed"),
    ("prior", "position_std_m", [1.0, 2.0], "prior.position_std_m: must be a list of 3 numbers"),
    ("prior", "position_std_m", [1.0, -2.0, 3.0], "prior.position_std_m: must be > 0"),
    ("policy", "name", "magic", "policy.name: unknown policy 'magic'"),
    ("policy", "r_m", 50.0, "policy.r_m: must be <= b_z U_max = 20"),
    ("sensors", "altimeter_rate_hz", 3.0, "sensors.altimeter_rate_hz"),
    ("sensors", "velocity_rate_hz", 0.8, "must divide plant.control_period_s"),
    ("link", "setpoint_timeout_s", 0.3, "link.setpoint_timeout_s: must be >= plant.control_period_s"),
    ("sim", "mode", "fast", "sim.mode"),
    ("link", "port", 70000, "link.port"),
    (None, "time_limit_s", "long", "time_limit_s: must be a number"),
    ("filter", "regularise", "yes", "filter.regularise: must be true or false"),
    ("map", "max_void_fraction", 1.0, "map.max_void_fraction: must be in [0, 1) (got 1.0)"),
    ("map", "max_void_fraction", -0.1, "map.max_void_fraction: must be in [0, 1)"),
    ("map", "max_void_fraction", "half", "map.max_void_fraction: must be a number"),
    ("map", "sea_level_m", "low", "map.sea_level_m: must be a number"),
    ("map", "sea_level_m", 2e4, "map.sea_level_m: must be within"),
    ("map", "sealevel_m", 0.0, "map.sealevel_m: unknown key"),
])
def test_bad_values_name_the_key(section, key, value, expected):
    data = _base()
    (data if section is None else data[section])[key] = value
    with pytest.raises(MissionError) as info:
        parse_mission(data, source="m.toml")
    message = str(info.value)
    assert message.startswith("m.toml: ")
    assert expected in message
    assert "\n" not in message


@pytest.mark.parametrize("key, value", [("filter.velocity_update", '"local"'),
                                        ("filter.velocity_update", '"ensemble"')])
def test_a_removed_key_is_refused_in_one_line_saying_so(tmp_path, key, value):
    """Even at its old default: a removed setting is never silently ignored."""
    from dualnav.missions import with_settings

    section, name = key.split(".")
    path = tmp_path / "old.toml"
    path.write_text(dump_mission(load_mission("detour")).replace(f"[{section}]\n", f"[{section}]\n{name} = {value}\n"))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    message = str(info.value)
    assert message.startswith(f"{path}: {key}: removed: ") and "measured worse" in message and "\n" not in message
    with pytest.raises(MissionError, match=f"{key}: removed: "):
        with_settings(load_mission("detour"), [f"{key}={value}"])


@pytest.mark.parametrize("key, table", [("theta", "fisher-drift"), ("seek_radius_m", "fisher-drift"),
                                        ("localised_feedback", "fisher-drift"), ("fisher_weight", "fisher-distance")])
def test_a_moved_key_is_refused_in_one_line_naming_its_new_place(tmp_path, key, table):
    from dualnav.missions import with_settings

    mission = load_mission("detour")
    value = getattr(getattr(mission.policy, table.replace("-", "_")), key)
    path = tmp_path / "old.toml"
    path.write_text(dump_mission(mission).replace("[policy]\n", f"[policy]\n{key} = {str(value).lower()}\n"))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert str(info.value) == (f"{path}: policy.{key}: moved to [policy.{table}] {key} "
                               f"(--set policy.{table}.{key}=...)")
    with pytest.raises(MissionError, match=f"policy.{key}: moved to \\[policy.{table}\\]"):
        with_settings(mission, [f"policy.{key}={str(value).lower()}"])


def test_policy_sub_tables_parse_set_and_round_trip():
    from dualnav.missions import with_settings

    mission = with_settings(load_mission("detour"), ["policy.fisher-drift.theta=0.25",
                                                     "policy.fisher-distance.fisher_decay_s=120"])
    assert mission.policy.fisher_drift.theta == 0.25 and mission.policy.fisher_distance.fisher_decay_s == 120.0
    text = dump_mission(mission)
    assert "[policy.fisher-drift]\ntheta = 0.25\n" in text
    assert parse_mission(tomllib.loads(text), source=mission.source) == mission
    assert mission.with_overrides(policy__fisher_drift__theta=0.3).policy.fisher_drift.theta == 0.3
    for setting, message in (("policy.fisher-drift.thetaa=1", "policy.fisher-drift.thetaa: unknown key (known: "),
                             ("policy.fisher_drift.theta=1", "policy.fisher_drift: unknown key (known: "
                                                             "[policy.fisher-distance], [policy.fisher-drift], "),
                             ("policy.fisher-drift.theta=-1", "policy.fisher-drift.theta: must be > 0")):
        with pytest.raises(MissionError) as info:
            with_settings(mission, [setting])
        assert message in str(info.value)


def test_g_fish_is_refused_where_it_would_be_ignored():
    data = _base()
    data["policy"]["g_fish"] = "D"
    with pytest.raises(MissionError, match="m.toml: policy.g_fish: is used only with policy.information_average = "
                                           "'information'.*got 'D' with 'criterion'"):
        parse_mission(data, source="m.toml")
    data["policy"]["information_average"] = "information"
    assert parse_mission(data, source="m.toml").policy.g_fish == "D"


def test_missing_required_section():
    data = _base()
    del data["target"]
    with pytest.raises(MissionError, match="target: section is required"):
        parse_mission(data, source="m.toml")


def test_start_needs_position_or_sampling():
    data = _base()
    del data["start"]["position_ned_m"]
    with pytest.raises(MissionError, match="start.position_ned_m"):
        parse_mission(data, source="m.toml")
    data["start"]["sample_from_prior"] = True
    assert parse_mission(data, source="m.toml").start.sample_from_prior


def test_file_errors(tmp_path):
    with pytest.raises(MissionError, match="no such mission file"):
        load_mission(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant\nx = 1\n")
    with pytest.raises(MissionError, match="bad.toml: not valid TOML"):
        load_mission(bad)


def test_map_file_relative_to_mission(tmp_path):
    data = _base()
    data["map"] = {"file": "maps/m.npz"}
    mission = parse_mission(data, source=str(tmp_path / "x.toml"))
    assert os.fspath(mission.resolve_map_path()) == str(tmp_path / "maps" / "m.npz")


def test_dump_round_trip_with_control_characters():
    mission = load_mission("detour").with_overrides(description='two\nlines, a "quote", a tab\t, a \\ and \x7f')
    again = parse_mission(tomllib.loads(dump_mission(mission)), source=mission.source)
    assert again.description == mission.description


def test_overrides_are_validated():
    mission = load_mission("detour")
    with pytest.raises(MissionError, match="time_limit_s: must be finite"):
        mission.with_overrides(time_limit_s=float("inf"))
    with pytest.raises(MissionError, match="sim.realtime_factor: must be finite"):
        mission.with_overrides(sim__realtime_factor=float("inf"))
    assert mission.with_overrides(seed=5, policy__name="alpha").seed == 5
    assert mission.with_overrides(seed=None, sim__mode=None) == mission  # None keeps the value
    with pytest.raises(MissionError, match="sim.mode"):
        mission.with_overrides(sim__mode="warp")
    with pytest.raises(MissionError, match=r"sim.lockstep_max_speed: must be > 0 or none \(got 0.0\)"):
        mission.with_overrides(sim__lockstep_max_speed=0.0)
    assert mission.with_overrides(sim__lockstep_max_speed=10.0).sim.lockstep_max_speed == 10.0


def test_seed_streams_are_independent_and_reproducible():
    a, b = seed_streams(7), seed_streams(7)
    assert a["process_noise"].normal() == b["process_noise"].normal()
    # Draws on one stream do not shift another.
    a["altimeter"].normal(size=1000)
    assert a["velocity_sensor"].normal() == b["velocity_sensor"].normal()
    assert seed_streams(8)["process_noise"].normal() != seed_streams(7)["process_noise"].normal()


FAULTS_TOML = """
[link.faults]
loss_pct = 20
latency_ms = 100
jitter_ms = 50
companion_kill_at_s = [120]
[link.faults.to_vehicle]
outages = [[60, 5]]
"""


def test_link_faults_parse_per_direction_and_round_trip():
    data = tomllib.loads(dump_mission(load_mission("detour")) + FAULTS_TOML)
    mission = parse_mission(data, source="m.toml")
    f = mission.link.faults
    assert f.to_vehicle.loss_pct == 20.0 and f.to_companion.loss_pct == 20.0
    assert f.to_vehicle.outages == ((60.0, 5.0),) and f.to_companion.outages == ()
    assert f.companion_kill_at_s == (120.0,) and f.active
    assert parse_mission(tomllib.loads(dump_mission(mission)), source="m.toml") == mission
    assert not load_mission("detour").link.faults.active


@pytest.mark.parametrize("extra,expected", [
    ("[link.faults]\nloss_pct = 120", "link.faults.to_vehicle.loss_pct: must be in [0, 100]"),
    ("[link.faults]\nlos_pct = 1", "link.faults.los_pct: unknown key"),
    ("[link.faults.to_vehicle]\noutages = [[60]]", "link.faults.to_vehicle.outages: must be a list of"),
    ("[link.faults]\noutages = [[-1, 5]]", "need start_s >= 0"),
    ("[link.faults]\nburst_loss_pct = 100", "burst_loss_pct: must be below 100"),
    ("[link.faults]\nburst_ms = 0", "burst_ms: must be > 0"),
    ("[link.faults]\ncompanion_kill_at_s = [0]", "companion_kill_at_s: must be sim times > 0"),
])
def test_bad_fault_settings_name_the_key(extra, expected):
    data = tomllib.loads(dump_mission(load_mission("detour")) + extra)
    with pytest.raises(MissionError, match=expected.replace("[", r"\[").replace("]", r"\]")):
        parse_mission(data, source="m.toml")


def test_fault_settings_from_the_command_line():
    from dualnav.missions import with_fault_settings

    m = with_fault_settings(load_mission("detour"), ["loss_pct=20", "to_vehicle.latency_ms=100",
                                                     "outages=[[60, 5]]", "companion_kill_at_s=[30.5]"])
    f = m.link.faults
    assert f.to_vehicle.loss_pct == f.to_companion.loss_pct == 20.0
    assert f.to_vehicle.latency_ms == 100.0 and f.to_companion.latency_ms == 0.0
    assert f.to_companion.outages == ((60.0, 5.0),) and f.companion_kill_at_s == (30.5,)
    with pytest.raises(MissionError, match="'bogus': unknown fault setting"):
        with_fault_settings(m, ["bogus=1"])
    with pytest.raises(MissionError, match="expected KEY=VALUE"):
        with_fault_settings(m, ["loss_pct"])
    with pytest.raises(MissionError, match="loss_pct: must be in"):
        with_fault_settings(m, ["loss_pct=-3"])


def test_signing_key_path_is_relative_to_the_mission_file(tmp_path):
    text = dump_mission(load_mission("detour")).replace("[link]\n", '[link]\nsigning_key_file = "keys/k.key"\n')
    path = tmp_path / "m.toml"
    path.write_text(text)
    mission = load_mission(path)
    assert mission.resolve_signing_key_path() == str((tmp_path / "keys" / "k.key").resolve())
    assert str(tmp_path / "keys" / "k.key") in dump_mission(mission)


def test_any_key_can_be_set_from_the_command_line_and_bad_ones_are_named():
    from dualnav.missions import with_settings

    mission = load_mission("detour")
    changed = with_settings(mission, ["policy.horizon=8", "target.localised_2sigma_m=30", "time_limit_s=600",
                                      "start.sample_from_prior=true", "map.name='jacksboro'"])
    assert changed.policy.horizon == 8 and changed.target.localised_2sigma_m == 30.0
    assert changed.time_limit_s == 600.0 and changed.start.sample_from_prior and changed.map.name == "jacksboro"
    assert changed.prior == mission.prior and changed.source == mission.source
    assert with_settings(mission, []) is mission
    for bad, message in (("policy.horizon=0", "policy.horizon: must be in 1..100"),
                         ("policy.nope=1", "policy.nope: unknown key"),
                         ("policy.horizon", "expected SECTION.KEY=VALUE"),
                         ("link.faults.loss_pct=5", "--fault")):
        with pytest.raises(MissionError, match=message):
            with_settings(mission, [bad])

# ------------------------------------------------------------------------------------------------
# [map]: files, mosaics, load options, reaching terrain.load_map
# ------------------------------------------------------------------------------------------------


def _write_geotiff(path, lat_north=46.0, lon_west=7.0, step=0.001, size=40):
    import numpy as np
    import rasterio
    from rasterio.transform import from_origin

    r, c = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    values = (300.0 * np.sin(r / 6.0) * np.cos(c / 9.0) + 50.0).astype("float32")  # below 0 in places
    with rasterio.open(path, "w", driver="GTiff", height=size, width=size, count=1, dtype="float32",
                       crs="EPSG:4326", transform=from_origin(lon_west, lat_north, step, step)) as dst:
        dst.write(values[None])
    return values


def test_map_options_reach_load_map_geotiff_sea_level_and_origin(tmp_path):
    import numpy as np

    from dualnav.terrain import GeodeticOrigin, MapSource, load_map

    (tmp_path / "maps").mkdir()
    _write_geotiff(tmp_path / "maps" / "dem.tif")
    data = _base()
    data["map"] = {"file": "maps/dem.tif", "sea_level_m": 0.0, "max_void_fraction": 0.1}
    mission = parse_mission(data, source=str(tmp_path / "m.toml"))
    source = mission.resolve_map_path()
    assert isinstance(source, MapSource) and source.sea_level_m == 0.0 and source.max_void_fraction == 0.1
    terrain = load_map(source)
    assert terrain.sea_level_m == 0.0 and terrain.elevation_m.min() == 0.0
    assert terrain.origin.lat_deg == pytest.approx(46.0 - 39.5 * 0.001)
    # the [sim] origin moves the local frame of a geodetic map
    data["sim"] = {**data.get("sim", {}), "origin_lat_deg": 45.98, "origin_lon_deg": 7.02}
    centred = load_map(parse_mission(data, source=str(tmp_path / "m.toml")).resolve_map_path())
    assert centred.origin == GeodeticOrigin(45.98, 7.02)
    assert centred.extent[0] < 0.0 < centred.extent[1]
    # the options survive the mission the runner writes for the companion, and a campaign run
    again = parse_mission(tomllib.loads(dump_mission(mission)), source=str(tmp_path / "elsewhere" / "m.toml"))
    assert again.map.sea_level_m == 0.0 and again.map.max_void_fraction == 0.1
    assert os.fspath(again.resolve_map_path()) == str((tmp_path / "maps" / "dem.tif").resolve())
    run = mission.for_campaign_run(3, "alpha")
    assert run.map.sea_level_m == 0.0 and os.path.isabs(run.map.file)
    np.testing.assert_array_equal(load_map(again.resolve_map_path()).elevation_m, terrain.elevation_m)


def test_map_mosaic_folder_and_glob_through_the_mission(tmp_path):
    import numpy as np

    from dualnav.terrain import load_map

    tiles = tmp_path / "srtm"
    tiles.mkdir()
    for lon in (6, 7):
        (np.full((1201, 1201), 400 + lon, dtype=">i2")).tofile(tiles / f"N45E{lon:03d}.hgt")
    for spec in ("srtm", "srtm/N45E00*.hgt"):
        data = _base()
        data["map"] = {"file": spec}
        terrain = load_map(parse_mission(data, source=str(tmp_path / "m.toml")).resolve_map_path())
        assert terrain.elevation_m.shape == (1201, 2401)
        assert terrain.elevation_m[0, 0] == 406 and terrain.elevation_m[0, -1] == 407


def test_map_void_limit_from_the_mission_refuses_naming_the_file(tmp_path):
    from dualnav.terrain import TerrainError, load_map

    (tmp_path / "holes.asc").write_text("ncols 4\nnrows 4\nxllcorner 0\nyllcorner 0\ncellsize 10\n"
                                        "NODATA_value -1\n" + "\n".join(["-1 2 3 4"] * 4) + "\n")
    data = _base()
    data["map"] = {"file": "holes.asc", "max_void_fraction": 0.2}
    with pytest.raises(TerrainError, match=r"holes.asc: 25.0 % of the cells are void \(at most 20 % allowed\)"):
        load_map(parse_mission(data, source=str(tmp_path / "m.toml")).resolve_map_path())
    data["map"]["max_void_fraction"] = 0.3
    assert load_map(parse_mission(data, source=str(tmp_path / "m.toml")).resolve_map_path()).elevation_m.shape == (4, 4)


def test_builtin_map_with_sea_level():
    from dualnav.terrain import load_map

    data = _base()
    data["map"] = {"name": "jacksboro", "sea_level_m": 500.0}
    terrain = load_map(parse_mission(data, source="m.toml").resolve_map_path())
    assert terrain.elevation_m.min() == 500.0 and terrain.sea_level_m == 500.0
    assert load_map("jacksboro").sea_level_m is None  # the cached built-in is not touched
