"""Mission files: a TOML schema read into frozen, validated dataclasses.

A mission states everything one flight needs: the map, the true start (the sim's side only), the
companion's prior, the target, plant and sensor parameters, filter and policy settings, the link and
the time limit. Both processes read the same file; the companion ignores ``[start]`` (truth never
reaches it except through MAVLink sensor messages).

Every unknown key and every bad value is a :class:`MissionError` whose one-line message names the
file and the dotted key, e.g. ``missions/x.toml: plant.u_max_m_s2: must be > 0 (got -1)``.

Usage::

    from dualnav.missions import load_mission
    mission = load_mission("detour")          # a built-in name, or a path to a .toml file
    mission.plant.damping_c                   # 0.1

Random streams (determinism): :func:`seed_streams` derives independent generators from the single
mission seed, one per consumer, so that run ``j`` of a campaign sees the same truth, process noise and
sensor noise whatever the policy.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # terrain is imported when a map is resolved, not with the schema
    from dualnav.terrain import MapSource

__all__ = [
    "MissionError",
    "Mission",
    "MapSpec",
    "StartSpec",
    "PriorSpec",
    "TargetSpec",
    "WaypointSpec",
    "PlantSpec",
    "SensorSpec",
    "FilterSpec",
    "PolicySpec",
    "LinkSpec",
    "ChannelFaultSpec",
    "LinkFaultSpec",
    "SimSpec",
    "load_mission",
    "parse_mission",
    "dump_mission",
    "builtin_missions",
    "seed_streams",
    "with_fault_settings",
    "STREAMS",
    "POLICY_NAMES",
]


#: Policies a mission may name; the companion's registry (``companion.policy``) implements each.
POLICY_NAMES = ("alpha", "lq", "fisher-drift", "fisher-distance")


#: How an MPC solve is budgeted (``policy.solve_budget``): ``"wall"``, Ipopt's ``max_wall_time`` =
#: ``policy.solve_deadline_s`` and a late solve applies alpha; ``"iterations"``, only Ipopt's iteration
#: limit, so that a lockstep flight does not depend on the machine's load; ``"auto"``, iterations in
#: lockstep and wall time in real time.
SOLVE_BUDGETS = ("auto", "wall", "iterations")


class MissionError(ValueError):
    """A mission file that cannot be flown; the message names the file and the key."""


# ----------------------------------------------------------------------------------------------
# Sections
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MapSpec:
    """``[map]``: a built-in map name or a file, and how to load it.

    ``file`` is a map file, a folder (of SRTM ``.hgt`` tiles, or an ArcInfo grid) or a glob pattern of
    SRTM tiles (a mosaic); relative paths are relative to the mission file. ``max_void_fraction``:
    refuse a map with more void cells than this (None: the loader's default, 0.5). ``sea_level_m``:
    the water surface the altimeter sees (None: no water).
    """

    name: str | None = None
    file: str | None = None
    max_void_fraction: float | None = None
    sea_level_m: float | None = None
    crop_north_m: tuple[float, float] | None = None  # keep the samples in [lo, hi] (local metres)
    crop_east_m: tuple[float, float] | None = None
    cell_m: float | None = None  # resample to square cells of this size (terrain.resample)

    @property
    def spec(self) -> str:
        """What :func:`terrain.load_map` takes."""
        return self.name if self.name is not None else str(self.file)


@dataclass(frozen=True)
class StartSpec:
    """``[start]``: the true initial state (sim only). Either explicit, or drawn from the prior."""

    position_ned_m: tuple[float, float, float] | None = None
    velocity_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sample_from_prior: bool = False


@dataclass(frozen=True)
class PriorSpec:
    """``[prior]``: the companion's initial belief, an independent Gaussian on the 6-D state."""

    position_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_std_m: tuple[float, float, float] = (300.0, 300.0, 20.0)
    velocity_std_m_s: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @property
    def mean(self) -> np.ndarray:
        """Prior mean, shape (6,)."""
        return np.array(self.position_ned_m + self.velocity_ned_m_s, dtype=float)

    @property
    def std(self) -> np.ndarray:
        """Prior standard deviations, shape (6,)."""
        return np.array(self.position_std_m + self.velocity_std_m_s, dtype=float)


@dataclass(frozen=True)
class TargetSpec:
    """``[target]``: the target position ``p*`` (velocity target is zero) and what "arrived" means.

    The flight ends "arrived" when the estimate is in the target set ``C`` and, with
    ``require_localised``, the filter's horizontal 2-sigma ``2 sqrt(P_nn + P_ee)`` is at most
    ``localised_2sigma_m``; a localised filter counts as lost again above ``relocalise_2sigma_m``
    (hysteresis of the dual policy's seek/progress switch, :mod:`companion.localisation`); with
    ``return_margin`` the switch to progress also leaves room for the flat way back; the search stops
    for good once the time left, ``time_limit_s - t``, is the time to the target plus ``return_reserve_s``.
    """

    position_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    require_localised: bool = True
    localised_2sigma_m: float = 50.0
    relocalise_2sigma_m: float = 100.0
    return_margin: bool = True  # localised only with room for the way back over flat ground (companion.localisation)
    return_reserve_s: float = 120.0  # stop seeking at time_limit_s - time to go - this (companion.localisation)


@dataclass(frozen=True)
class WaypointSpec:
    """``[[waypoints]]``: one item of the mission the vehicle starts with (it goes to the vehicle, which a
    companion downloads over MAVLink, as a ground station's upload would). ``kind`` ``"waypoint"``
    (``hold_s`` there once reached, ``acceptance_m`` its radius, 0: the target set's), ``"loiter"``
    (``hold_s``), ``"land"`` or ``"return"`` (no position). Positions in the map's NED frame; on the link
    they are latitude, longitude and altitude from the map's geodetic origin (:meth:`Mission.geodetic_origin`)."""

    position_ned_m: tuple[float, float, float] | None = None
    kind: str = "waypoint"
    hold_s: float = 0.0
    acceptance_m: float = 0.0


WAYPOINT_KINDS = ("waypoint", "loiter", "land", "return")


@dataclass(frozen=True)
class PlantSpec:
    """``[plant]``: the plant model (docs/design.md, 'Plant': ``p' = v``, ``v' = u - c v + w``)."""

    control_period_s: float = 1.0
    damping_c: float = 0.1
    u_max_m_s2: float = 2.0
    sigma_p_m: float = 1.0
    sigma_v_m_s: float = 0.1


@dataclass(frozen=True)
class SensorSpec:
    """``[sensors]``: radar altimeter and velocity sensor noise and rates."""

    altimeter_sigma_m: float = 2.0
    altimeter_rate_hz: float = 10.0
    velocity_sigma_m_s: float = 0.1
    velocity_rate_hz: float = 10.0


@dataclass(frozen=True)
class FilterSpec:
    """``[filter]``: particle filter settings (docs/design.md, 'Particle filter')."""

    n_particles: int = 5000
    resample_threshold: float = 0.5
    regularise: bool = True
    resampling: str = "systematic"
    jitter_cap: float = 16.0
    velocity_update: str = "local"
    n_particles_acquisition: int = 50000
    acquisition_radius_m: float = 30.0
    acquisition_max_s: float = 60.0
    marginalise_down: bool = True
    health_check: bool = True  # declare the filter lost and re-initialise it (companion/filter_health.py)
    health_degenerate_s: float = 3.0
    health_ess_floor: float = 0.002
    health_ess_collapse_s: float = 5.0
    health_nis_window_s: float = 10.0
    health_nis_threshold: float = 4.0
    health_nis_clip: float = 25.0
    health_cooldown_s: float = 10.0
    health_widen_factor: float = 3.0


@dataclass(frozen=True)
class PolicySpec:
    """``[policy]``: which policy flies and the stabilising feedback's parameters.

    ``r_m`` is the saturation radius of ``alpha(x) = -(1/b_z) sat_r(z)`` (needs ``r <= b_z U_max``);
    ``kappa_s`` weighs the velocity in ``s(x) = ||z|| + kappa ||v||`` (default ``0.5/c``);
    ``horizon`` is the MPC horizon ``T`` in control periods (``lq``, ``fisher-drift``); ``theta``
    (1/m), ``drift_lambda`` (``λ``), ``n_scenarios`` (``N_s``), ``n_drift_samples`` (``N_dr``),
    ``g_fish`` (``A``, ``D`` or ``T``) and ``w_eco`` (control-energy weight) set ``fisher-drift``.
    """

    name: str = "alpha"
    r_m: float = 20.0
    kappa_s: float | None = None
    horizon: int = 10
    theta: float = 0.2
    drift_lambda: float = 0.3
    n_scenarios: int = 20
    n_drift_samples: int = 50
    g_fish: str = "A"
    w_eco: float = 0.01
    stage_periods: int = 5
    fisher_weight: float = 1.0
    fisher_decay_s: float = 300.0
    information_blur: float = 1.0  # MPC information smoothing, in units of the cloud's horizontal std
    # or "criterion-horizontal", "information" (the paper): companion/mpc_fisher.py
    information_average: str = "criterion"
    solve_deadline_s: float = 0.5  # wall-clock budget of one MPC solve; a late solve applies alpha
    solve_budget: str = "auto"  # "wall" (the deadline), "iterations" (Ipopt's max_iter only); auto: by sim.mode
    seek_radius_m: float = 2000.0  # fisher-drift, not localised: no drift constraint while |p̂ - p*| <= this
    seek_radius_max_m: float = 8000.0  # ... or farther, to reach localising terrain within this (0: fixed radius)
    seek_speed_weight: float = 0.2  # reward for the plan's speed while seeking in the seek set
    localised_feedback: bool = True  # fisher-drift, localised: apply alpha (progress) instead of the MPC

    def resolved_solve_budget(self, sim_mode: str) -> str:
        """``"iterations"`` in lockstep, ``"wall"`` in real time, unless ``solve_budget`` names one."""
        if self.solve_budget != "auto":
            return self.solve_budget
        return "iterations" if sim_mode == "lockstep" else "wall"


@dataclass(frozen=True)
class ChannelFaultSpec:
    """Faults of one direction of the link (``[link.faults]`` for both, ``[link.faults.to_vehicle]`` or
    ``[link.faults.to_companion]`` for one); all zero: a perfect link. See :mod:`sim.link_faults`."""

    loss_pct: float = 0.0  # independent loss, % of packets
    burst_loss_pct: float = 0.0  # Gilbert-Elliott in time: % of the time the link is in a burst (all lost)
    burst_ms: float = 200.0  # mean burst duration
    latency_ms: float = 0.0  # one-way delay
    jitter_ms: float = 0.0  # delay uniform in latency ± jitter (order kept)
    duplicate_pct: float = 0.0  # % of packets delivered twice
    reorder_pct: float = 0.0  # % of packets held back reorder_ms so that later ones overtake them
    reorder_ms: float = 150.0
    corrupt_pct: float = 0.0  # % of packets with one bit flipped
    outages: tuple = ()  # ((start_s, duration_s), ...): nothing gets through

    @property
    def active(self) -> bool:
        return any((self.loss_pct, self.burst_loss_pct, self.latency_ms, self.jitter_ms, self.duplicate_pct,
                    self.reorder_pct, self.corrupt_pct, self.outages))


@dataclass(frozen=True)
class LinkFaultSpec:
    """``[link.faults]``: what the fault layer does to each direction, and scheduled companion crashes."""

    to_vehicle: ChannelFaultSpec = field(default_factory=ChannelFaultSpec)  # companion -> vehicle
    to_companion: ChannelFaultSpec = field(default_factory=ChannelFaultSpec)  # vehicle -> companion
    companion_kill_at_s: tuple = ()  # sim times at which the runner kills the companion (SIGKILL)
    companion_restart: bool = True  # restart a killed companion ...
    companion_restart_after_s: float = 3.0  # ... this much sim time later

    @property
    def active(self) -> bool:
        return self.to_vehicle.active or self.to_companion.active


@dataclass(frozen=True)
class LinkSpec:
    """``[link]``: the vehicle-companion MAVLink link, the vehicle's failsafes, faults and signing."""

    port: int = 0  # 0: the runner picks a free port on 127.0.0.1
    vehicle_system_id: int = 1
    vehicle_component_id: int = 1
    companion_system_id: int = 1
    companion_component_id: int = 191
    setpoint_timeout_s: float = 1.0
    heartbeat_timeout_s: float = 5.0  # companion-heartbeat loss: hold
    land_on_companion_loss: bool = True  # ... then land
    land_after_s: float = 60.0  # ... this long after the heartbeat loss
    land_speed_m_s: float = 1.0
    failsafe_recovery: bool = True  # leave a failsafe when setpoints and heartbeats return
    telemetry_timeout_s: float = 2.0  # companion: warn after this much wall time without telemetry
    lockstep_timeout_s: float = 5.0
    connect_timeout_s: float = 60.0
    signing_key_file: str | None = None  # MAVLink 2 signing: 32-byte key, 64 hex digits or a passphrase
    faults: LinkFaultSpec = field(default_factory=LinkFaultSpec)


@dataclass(frozen=True)
class SimSpec:
    """``[sim]``: how the vehicle side runs."""

    mode: str = "lockstep"  # or "realtime"
    realtime_factor: float = 1.0
    jsbsim_dt_s: float = 0.01
    origin_lat_deg: float | None = None  # geodetic origin override for maps without one
    origin_lon_deg: float | None = None


@dataclass(frozen=True)
class Mission:
    """A whole mission, validated."""

    name: str
    map: MapSpec
    start: StartSpec
    prior: PriorSpec
    target: TargetSpec
    plant: PlantSpec = field(default_factory=PlantSpec)
    sensors: SensorSpec = field(default_factory=SensorSpec)
    filter: FilterSpec = field(default_factory=FilterSpec)
    policy: PolicySpec = field(default_factory=PolicySpec)
    link: LinkSpec = field(default_factory=LinkSpec)
    sim: SimSpec = field(default_factory=SimSpec)
    description: str = ""
    seed: int = 0
    time_limit_s: float = 900.0
    waypoints: tuple = ()  # WaypointSpec, in order ([[waypoints]])
    source: str = "<memory>"  # where it was read from; not a TOML key

    def geodetic_origin(self, terrain=None):
        """The :class:`terrain.GeodeticOrigin` that MAVLink's latitudes and longitudes are taken from:
        ``[sim] origin_lat_deg, origin_lon_deg`` if given, else the map's own origin, else 45° N 6° E at 0 m.
        The vehicle and the companion both use it (the companion with the map it loaded)."""
        from dualnav.terrain import GeodeticOrigin

        if self.sim.origin_lat_deg is not None:
            return GeodeticOrigin(self.sim.origin_lat_deg, self.sim.origin_lon_deg, 0.0)
        origin = getattr(terrain, "origin", None)
        return origin if origin is not None else GeodeticOrigin(45.0, 6.0, 0.0)

    def with_overrides(self, **changes: Any) -> Mission:
        """A copy with top-level fields or ``section__field`` entries replaced, validated again.

        ``mission.with_overrides(seed=3, policy__name="alpha", sim__mode="realtime")``; a value of
        ``None`` means "keep" (so command-line options that were not given can be passed as they are).
        """
        top: dict[str, Any] = {}
        sections: dict[str, dict[str, Any]] = {}
        for key, value in changes.items():
            if value is None:
                continue
            if "__" in key:
                sec, fld = key.split("__", 1)
                sections.setdefault(sec, {})[fld] = value
            else:
                top[key] = value
        for sec, fields in sections.items():
            top[sec] = dataclasses.replace(getattr(self, sec), **fields)
        new = dataclasses.replace(self, **top)
        _validate(new, self.source)
        return new

    def for_campaign_run(self, seed: int, policy: str) -> Mission:
        """The mission of one campaign flight: this seed and policy, the true start drawn from the prior
        (the sim's ``truth_start`` stream of ``seed``, so every policy of run ``seed`` starts at the same
        true state), and a map file path made absolute so the mission can be written anywhere."""
        start = StartSpec(position_ned_m=None, velocity_ned_m_s=self.start.velocity_ned_m_s, sample_from_prior=True)
        map_spec = self.map if self.map.file is None else dataclasses.replace(
            self.map, file=str(Path(self.resolve_map_path()).resolve()))
        new = dataclasses.replace(self, start=start, map=map_spec, seed=int(seed),
                                  policy=dataclasses.replace(self.policy, name=policy))
        _validate(new, self.source)
        return new

    def resolve_signing_key_path(self) -> str | None:
        """``link.signing_key_file`` with a relative path made relative to the mission file (None: no signing)."""
        if self.link.signing_key_file is None:
            return None
        path = Path(self.link.signing_key_file).expanduser()
        if not path.is_absolute() and self.source not in ("<memory>",) and not self.source.startswith("builtin:"):
            path = Path(self.source).parent / path
        return str(path.resolve())

    def resolve_map_path(self) -> MapSource:
        """What :func:`terrain.load_map` takes: the map (a relative file path made relative to the mission
        file) with its load options, ``[map] max_void_fraction``, ``sea_level_m`` and the local origin
        ``[sim] origin_lat_deg, origin_lon_deg`` if given. A path-like object (``os.fspath`` gives the path
        or built-in name), so ``load_map(mission.resolve_map_path())`` loads the map as the mission says."""
        from dualnav.terrain import GeodeticOrigin, MapSource

        if self.map.file is None:
            spec = str(self.map.name)
        else:
            path = Path(self.map.file).expanduser()
            if not path.is_absolute() and self.source not in ("<memory>",) and not self.source.startswith("builtin:"):
                path = Path(self.source).parent / path
            spec = str(path)
        origin = None
        if self.sim.origin_lat_deg is not None:
            origin = GeodeticOrigin(self.sim.origin_lat_deg, self.sim.origin_lon_deg, 0.0)
        return MapSource(spec, origin=origin, max_void_fraction=self.map.max_void_fraction,
                         sea_level_m=self.map.sea_level_m, crop_north_m=self.map.crop_north_m,
                         crop_east_m=self.map.crop_east_m, cell_m=self.map.cell_m)


# ----------------------------------------------------------------------------------------------
# Parsing
# ----------------------------------------------------------------------------------------------

_SECTIONS: dict[str, type] = {
    "map": MapSpec,
    "start": StartSpec,
    "prior": PriorSpec,
    "target": TargetSpec,
    "plant": PlantSpec,
    "sensors": SensorSpec,
    "filter": FilterSpec,
    "policy": PolicySpec,
    "link": LinkSpec,
    "sim": SimSpec,
}
_TOP_LEVEL = {"name", "description", "seed", "time_limit_s", "waypoints"}


def _err(source: str, key: str, problem: str) -> MissionError:
    return MissionError(f"{source}: {key}: {problem}")


def _coerce(source: str, key: str, value: Any, annotation: str) -> Any:
    """Convert one TOML value to the dataclass field's type, or raise naming the key."""
    optional = annotation.endswith("| None")
    base = annotation.replace("| None", "").strip()
    if value is None:
        if optional:
            return None
        raise _err(source, key, "must be given")
    if base == "bool":
        if not isinstance(value, bool):
            raise _err(source, key, f"must be true or false (got {value!r})")
        return value
    if base == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise _err(source, key, f"must be an integer (got {value!r})")
        return value
    if base == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _err(source, key, f"must be a number (got {value!r})")
        value = float(value)
        if not math.isfinite(value):
            raise _err(source, key, f"must be finite (got {value!r})")
        return value
    if base == "str":
        if not isinstance(value, str):
            raise _err(source, key, f"must be a string (got {value!r})")
        return value
    if base.startswith("tuple[float"):
        count = base.count("float")
        if not isinstance(value, list) or len(value) != count:
            raise _err(source, key, f"must be a list of {count} numbers (got {value!r})")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
                raise _err(source, key, f"must be a list of {count} finite numbers (got {value!r})")
            out.append(float(v))
        return tuple(out)
    raise AssertionError(f"unhandled annotation {annotation}")  # programming error, not user input


def _number_list(source: str, key: str, value: Any) -> tuple:
    """A TOML list of finite numbers -> tuple of floats."""
    if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, (int, float))
                                          or not math.isfinite(float(v)) for v in value):
        raise _err(source, key, f"must be a list of finite numbers (got {value!r})")
    return tuple(float(v) for v in value)


def _outages(source: str, key: str, value: Any) -> tuple:
    """``[[start_s, duration_s], ...]`` -> tuple of (start, duration) float pairs."""
    if not isinstance(value, list):
        raise _err(source, key, f"must be a list of [start_s, duration_s] pairs (got {value!r})")
    pairs = []
    for item in value:
        if not isinstance(item, list) or len(item) != 2:
            raise _err(source, key, f"must be a list of [start_s, duration_s] pairs (got {value!r})")
        pairs.append(_number_list(source, key, item))
    return tuple(pairs)


def _channel_fields(source: str, prefix: str, table: dict) -> dict:
    fields = {f.name: f for f in dataclasses.fields(ChannelFaultSpec)}
    kwargs = {}
    for key, value in table.items():
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise _err(source, f"{prefix}.{key}", f"unknown key (known: {known})")
        if key == "outages":
            kwargs[key] = _outages(source, f"{prefix}.{key}", value)
        else:
            kwargs[key] = _coerce(source, f"{prefix}.{key}", value, str(fields[key].type))
    return kwargs


_DIRECTIONS = ("to_vehicle", "to_companion")


def _link_faults(source: str, table: Any) -> LinkFaultSpec:
    """``[link.faults]``: keys of :class:`ChannelFaultSpec` apply to both directions, and the
    ``to_vehicle`` / ``to_companion`` sub-tables override them for one direction."""
    if not isinstance(table, dict):
        raise _err(source, "link.faults", "must be a table")
    both = {k: v for k, v in table.items()
            if k not in _DIRECTIONS + ("companion_kill_at_s", "companion_restart", "companion_restart_after_s")}
    common = _channel_fields(source, "link.faults", both)
    kwargs: dict[str, Any] = {}
    for direction in _DIRECTIONS:
        sub = table.get(direction, {})
        if not isinstance(sub, dict):
            raise _err(source, f"link.faults.{direction}", "must be a table")
        kwargs[direction] = ChannelFaultSpec(**{**common, **_channel_fields(source, f"link.faults.{direction}", sub)})
    if "companion_kill_at_s" in table:
        kwargs["companion_kill_at_s"] = _number_list(source, "link.faults.companion_kill_at_s",
                                                     table["companion_kill_at_s"])
    for key, kind in (("companion_restart", "bool"), ("companion_restart_after_s", "float")):
        if key in table:
            kwargs[key] = _coerce(source, f"link.faults.{key}", table[key], kind)
    return LinkFaultSpec(**kwargs)


def _section(source: str, name: str, cls: type, table: Any) -> Any:
    if not isinstance(table, dict):
        raise _err(source, name, "must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in table.items():
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise _err(source, f"{name}.{key}", f"unknown key (known: {known})")
        if cls is LinkSpec and key == "faults":
            kwargs[key] = _link_faults(source, value)
        else:
            kwargs[key] = _coerce(source, f"{name}.{key}", value, str(fields[key].type))
    return cls(**kwargs)


def parse_mission(data: dict[str, Any], source: str = "<memory>") -> Mission:
    """Build a validated :class:`Mission` from a parsed TOML table."""
    for key in data:
        if key not in _TOP_LEVEL and key not in _SECTIONS:
            known = ", ".join(sorted(_TOP_LEVEL | set(_SECTIONS)))
            raise _err(source, key, f"unknown key (known: {known})")
    for required in ("map", "prior", "target"):
        if required not in data:
            raise _err(source, required, "section is required")
    sections = {name: _section(source, name, cls, data.get(name, {})) for name, cls in _SECTIONS.items()}
    top = {}
    for key, annotation in (("name", "str"), ("description", "str"), ("seed", "int"), ("time_limit_s", "float")):
        if key in data:
            top[key] = _coerce(source, key, data[key], annotation)
    top.setdefault("name", Path(source).stem if source != "<memory>" else "mission")
    if "waypoints" in data:
        if not isinstance(data["waypoints"], list):
            raise _err(source, "waypoints", "must be an array of tables ([[waypoints]])")
        top["waypoints"] = tuple(_section(source, f"waypoints[{i}]", WaypointSpec, table)
                                 for i, table in enumerate(data["waypoints"]))
    mission = Mission(**top, **sections, source=source)
    _validate(mission, source)
    return mission


def _check(cond: bool, source: str, key: str, problem: str) -> None:
    if not cond:
        raise _err(source, key, problem)


def _validate(m: Mission, source: str) -> None:
    """Value checks that need more than a type; each names the offending key."""
    for name in _SECTIONS:  # overrides bypass the TOML coercion: check finiteness again
        spec = getattr(m, name)
        for fld in dataclasses.fields(spec):
            value = getattr(spec, fld.name)
            values = value if isinstance(value, tuple) else (value,)
            if any(isinstance(v, float) and not math.isfinite(v) for v in values):
                raise _err(source, f"{name}.{fld.name}", f"must be finite (got {value!r})")
    _check(math.isfinite(m.time_limit_s), source, "time_limit_s", f"must be finite (got {m.time_limit_s})")
    for i, w in enumerate(m.waypoints):
        key = f"waypoints[{i}]"
        _check(w.kind in WAYPOINT_KINDS, source, f"{key}.kind", f"must be one of {', '.join(WAYPOINT_KINDS)} "
               f"(got {w.kind!r})")
        _check((w.position_ned_m is None) == (w.kind == "return"), source, f"{key}.position_ned_m",
               "a return has no position" if w.kind == "return" else "must be given")
        _check(w.hold_s >= 0 and w.acceptance_m >= 0, source, key, "hold_s and acceptance_m must be >= 0")
    _check((m.map.name is None) != (m.map.file is None), source, "map", "give exactly one of name or file")
    _check(m.map.file is None or m.map.file.strip() != "", source, "map.file", "must name a file, folder or pattern")
    _check(m.map.max_void_fraction is None or 0 <= m.map.max_void_fraction < 1, source, "map.max_void_fraction",
           f"must be in [0, 1) (got {m.map.max_void_fraction})")
    _check(m.map.sea_level_m is None or abs(m.map.sea_level_m) <= 11000, source, "map.sea_level_m",
           f"must be within ±11000 m (got {m.map.sea_level_m})")
    _check(m.map.cell_m is None or m.map.cell_m > 0, source, "map.cell_m", f"must be > 0 (got {m.map.cell_m})")
    for key in ("crop_north_m", "crop_east_m"):
        crop = getattr(m.map, key)
        _check(crop is None or crop[0] < crop[1], source, f"map.{key}", f"must be [low, high] with low < high "
               f"(got {None if crop is None else list(crop)})")
    if m.start.sample_from_prior:
        _check(m.start.position_ned_m is None, source, "start.position_ned_m",
               "give either position_ned_m or sample_from_prior = true, not both")
    else:
        _check(m.start.position_ned_m is not None, source, "start.position_ned_m",
               "must be given (or set sample_from_prior = true)")
    _check(0 <= m.seed < 2**63, source, "seed", f"must be a non-negative integer (got {m.seed})")
    _check(m.time_limit_s > 0, source, "time_limit_s", f"must be > 0 (got {m.time_limit_s})")
    for key, value in (("prior.position_std_m", m.prior.position_std_m),
                       ("prior.velocity_std_m_s", m.prior.velocity_std_m_s)):
        _check(all(v > 0 for v in value), source, key, f"must be > 0 (got {list(value)})")
    p = m.plant
    _check(p.control_period_s > 0, source, "plant.control_period_s", f"must be > 0 (got {p.control_period_s})")
    _check(p.damping_c > 0, source, "plant.damping_c", f"must be > 0 (got {p.damping_c})")
    _check(p.u_max_m_s2 > 0, source, "plant.u_max_m_s2", f"must be > 0 (got {p.u_max_m_s2})")
    _check(p.sigma_p_m >= 0, source, "plant.sigma_p_m", f"must be >= 0 (got {p.sigma_p_m})")
    _check(p.sigma_v_m_s >= 0, source, "plant.sigma_v_m_s", f"must be >= 0 (got {p.sigma_v_m_s})")
    s = m.sensors
    _check(s.altimeter_sigma_m > 0, source, "sensors.altimeter_sigma_m", f"must be > 0 (got {s.altimeter_sigma_m})")
    _check(s.velocity_sigma_m_s > 0, source, "sensors.velocity_sigma_m_s", f"must be > 0 (got {s.velocity_sigma_m_s})")
    dt_ms = round(m.sim.jsbsim_dt_s * 1000)
    _check(m.sim.jsbsim_dt_s > 0 and abs(dt_ms - m.sim.jsbsim_dt_s * 1000) < 1e-9 and dt_ms >= 1, source,
           "sim.jsbsim_dt_s", f"must be a positive whole number of milliseconds (got {m.sim.jsbsim_dt_s})")
    for key, rate in (("sensors.altimeter_rate_hz", s.altimeter_rate_hz),
                      ("sensors.velocity_rate_hz", s.velocity_rate_hz)):
        _check(rate > 0, source, key, f"must be > 0 (got {rate})")
        period_ms = 1000.0 / rate
        _check(abs(period_ms - round(period_ms)) < 1e-6 and round(period_ms) % dt_ms == 0, source, key,
               f"its period ({period_ms:g} ms) must be a whole multiple of sim.jsbsim_dt_s ({dt_ms} ms)")
    ctrl_ms = p.control_period_s * 1000
    _check(abs(ctrl_ms - round(ctrl_ms)) < 1e-6 and round(ctrl_ms) % dt_ms == 0, source, "plant.control_period_s",
           f"must be a whole multiple of sim.jsbsim_dt_s ({dt_ms} ms)")
    for key, rate in (("sensors.altimeter_rate_hz", s.altimeter_rate_hz),
                      ("sensors.velocity_rate_hz", s.velocity_rate_hz)):
        # Every control tick needs a reading of each sensor: the companion decides on them, and in
        # lockstep the vehicle waits for that decision.
        _check(round(ctrl_ms) % round(1000.0 / rate) == 0, source, key,
               f"its period ({1000.0 / rate:g} ms) must divide plant.control_period_s ({ctrl_ms:g} ms)")
    f = m.filter
    _check(f.n_particles >= 10, source, "filter.n_particles", f"must be >= 10 (got {f.n_particles})")
    _check(0 < f.resample_threshold <= 1, source, "filter.resample_threshold",
           f"must be in (0, 1] (got {f.resample_threshold})")
    _check(f.resampling in ("systematic", "multinomial", "stratified"), source, "filter.resampling",
           f"must be 'systematic', 'multinomial' or 'stratified' (got {f.resampling!r})")
    _check(f.jitter_cap >= 0, source, "filter.jitter_cap", f"must be >= 0 (got {f.jitter_cap})")
    _check(f.n_particles_acquisition >= 1, source, "filter.n_particles_acquisition",
           f"must be >= 1 (got {f.n_particles_acquisition})")
    _check(f.acquisition_radius_m > 0, source, "filter.acquisition_radius_m",
           f"must be > 0 (got {f.acquisition_radius_m})")
    _check(f.acquisition_max_s >= 0, source, "filter.acquisition_max_s", f"must be >= 0 (got {f.acquisition_max_s})")
    _check(f.velocity_update in ("local", "ensemble", "weights"), source, "filter.velocity_update",
           f"must be 'local', 'ensemble' or 'weights' (got {f.velocity_update!r})")
    for key, ok, rule in (("health_degenerate_s", f.health_degenerate_s > 0, "> 0"),
                          ("health_ess_floor", 0 < f.health_ess_floor < 1, "in (0, 1)"),
                          ("health_ess_collapse_s", f.health_ess_collapse_s > 0, "> 0"),
                          ("health_nis_window_s", f.health_nis_window_s > 0, "> 0"),
                          ("health_nis_threshold", f.health_nis_threshold > 1, "> 1"),
                          ("health_nis_clip", f.health_nis_clip >= f.health_nis_threshold, ">= health_nis_threshold"),
                          ("health_cooldown_s", f.health_cooldown_s >= 0, ">= 0"),
                          ("health_widen_factor", f.health_widen_factor >= 0, ">= 0")):
        _check(ok, source, f"filter.{key}", f"must be {rule} (got {getattr(f, key)})")
    pol = m.policy
    _check(pol.name in POLICY_NAMES, source, "policy.name",
           f"unknown policy {pol.name!r} (known: {', '.join(POLICY_NAMES)})")
    b_z = p.control_period_s / p.damping_c
    _check(pol.r_m > 0, source, "policy.r_m", f"must be > 0 (got {pol.r_m})")
    _check(1 <= pol.horizon <= 100, source, "policy.horizon", f"must be in 1..100 (got {pol.horizon})")
    _check(pol.theta > 0, source, "policy.theta", f"must be > 0 (got {pol.theta})")
    _check(0 < pol.drift_lambda < 1, source, "policy.drift_lambda", f"must be in (0, 1) (got {pol.drift_lambda})")
    _check(1 <= pol.n_scenarios <= 500, source, "policy.n_scenarios", f"must be in 1..500 (got {pol.n_scenarios})")
    _check(1 <= pol.n_drift_samples <= 5000, source, "policy.n_drift_samples",
           f"must be in 1..5000 (got {pol.n_drift_samples})")
    _check(pol.g_fish in ("A", "D", "T"), source, "policy.g_fish", f"must be 'A', 'D' or 'T' (got {pol.g_fish!r})")
    _check(pol.w_eco >= 0, source, "policy.w_eco", f"must be >= 0 (got {pol.w_eco})")
    _check(1 <= pol.stage_periods <= 60, source, "policy.stage_periods", f"must be in 1..60 (got {pol.stage_periods})")
    _check(pol.fisher_weight >= 0, source, "policy.fisher_weight", f"must be >= 0 (got {pol.fisher_weight})")
    _check(pol.fisher_decay_s > 0, source, "policy.fisher_decay_s", f"must be > 0 (got {pol.fisher_decay_s})")
    _check(pol.information_average in ("information", "criterion", "criterion-horizontal"), source,
           "policy.information_average",
           f"must be 'information', 'criterion' or 'criterion-horizontal' (got {pol.information_average!r})")
    _check(0 < pol.solve_deadline_s < p.control_period_s, source, "policy.solve_deadline_s",
           f"must be in (0, plant.control_period_s = {p.control_period_s:g}) (got {pol.solve_deadline_s})")
    _check(pol.solve_budget in SOLVE_BUDGETS, source, "policy.solve_budget",
           f"must be one of {', '.join(repr(b) for b in SOLVE_BUDGETS)} (got {pol.solve_budget!r})")
    _check(pol.seek_radius_m >= 0, source, "policy.seek_radius_m", f"must be >= 0 (got {pol.seek_radius_m})")
    _check(pol.seek_speed_weight >= 0, source, "policy.seek_speed_weight",
           f"must be >= 0 (got {pol.seek_speed_weight})")
    _check(pol.seek_radius_max_m >= 0, source, "policy.seek_radius_max_m",
           f"must be >= 0 (got {pol.seek_radius_max_m})")
    t = m.target
    _check(t.localised_2sigma_m > 0, source, "target.localised_2sigma_m",
           f"must be > 0 (got {t.localised_2sigma_m})")
    _check(t.relocalise_2sigma_m >= t.localised_2sigma_m, source, "target.relocalise_2sigma_m",
           f"must be >= target.localised_2sigma_m = {t.localised_2sigma_m:g} (got {t.relocalise_2sigma_m})")
    _check(math.isfinite(t.return_reserve_s) and t.return_reserve_s >= 0, source, "target.return_reserve_s",
           f"must be a number >= 0 (got {t.return_reserve_s})")
    _check(0 <= pol.information_blur <= 10, source, "policy.information_blur",
           f"must be in [0, 10] (got {pol.information_blur})")
    _check(pol.r_m <= b_z * p.u_max_m_s2 + 1e-9, source, "policy.r_m",
           f"must be <= b_z U_max = {b_z * p.u_max_m_s2:g} m so that alpha is admissible "
           f"(lower policy.r_m or raise plant.u_max_m_s2) (got {pol.r_m:g})")
    if pol.kappa_s is not None:
        a = math.exp(-p.damping_c * p.control_period_s)
        d_u = (1 - a) / p.damping_c
        _check(0 < pol.kappa_s < b_z / d_u, source, "policy.kappa_s",
               f"must be in (0, b_z/d_u = {b_z / d_u:.4g}) (got {pol.kappa_s})")
    lk = m.link
    _check(0 <= lk.port <= 65535, source, "link.port", f"must be in 0..65535 (got {lk.port})")
    for key in ("vehicle_system_id", "companion_system_id"):
        v = getattr(lk, key)
        _check(1 <= v <= 255, source, f"link.{key}", f"must be in 1..255 (got {v})")
    for key in ("vehicle_component_id", "companion_component_id"):
        v = getattr(lk, key)
        _check(1 <= v <= 255, source, f"link.{key}", f"must be in 1..255 (got {v})")
    _check((lk.vehicle_system_id, lk.vehicle_component_id) != (lk.companion_system_id, lk.companion_component_id),
           source, "link.companion_component_id", "the companion needs ids distinct from the vehicle's")
    for key in ("setpoint_timeout_s", "lockstep_timeout_s", "connect_timeout_s"):
        v = getattr(lk, key)
        _check(v > 0, source, f"link.{key}", f"must be > 0 (got {v})")
    _check(lk.setpoint_timeout_s >= p.control_period_s, source, "link.setpoint_timeout_s",
           f"must be >= plant.control_period_s ({p.control_period_s:g} s): setpoints are new once per period "
           f"(got {lk.setpoint_timeout_s:g})")
    for key in ("heartbeat_timeout_s", "land_speed_m_s", "telemetry_timeout_s"):
        v = getattr(lk, key)
        _check(v > 0, source, f"link.{key}", f"must be > 0 (got {v})")
    _check(lk.land_after_s >= 0, source, "link.land_after_s",
           f"must be >= 0 (got {lk.land_after_s})")
    _check(lk.signing_key_file is None or lk.signing_key_file.strip() != "", source, "link.signing_key_file",
           "must name a file")
    _validate_faults(lk.faults, source)
    _check(m.sim.mode in ("lockstep", "realtime"), source, "sim.mode",
           f"must be 'lockstep' or 'realtime' (got {m.sim.mode!r})")
    _check(m.sim.realtime_factor > 0, source, "sim.realtime_factor", f"must be > 0 (got {m.sim.realtime_factor})")
    _check((m.sim.origin_lat_deg is None) == (m.sim.origin_lon_deg is None), source, "sim.origin_lat_deg",
           "give both origin_lat_deg and origin_lon_deg or neither")
    if m.sim.origin_lat_deg is not None:
        _check(-89 <= m.sim.origin_lat_deg <= 89, source, "sim.origin_lat_deg", "must be in [-89, 89]")


def _validate_faults(faults: LinkFaultSpec, source: str) -> None:
    for direction in _DIRECTIONS:
        ch: ChannelFaultSpec = getattr(faults, direction)
        key = f"link.faults.{direction}"
        for pct in ("loss_pct", "burst_loss_pct", "duplicate_pct", "reorder_pct", "corrupt_pct"):
            v = getattr(ch, pct)
            _check(isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 100, source, f"{key}.{pct}",
                   f"must be in [0, 100] (got {v})")
        for ms in ("latency_ms", "jitter_ms", "reorder_ms", "burst_ms"):
            v = getattr(ch, ms)
            _check(isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 60_000, source, f"{key}.{ms}",
                   f"must be in [0, 60000] (got {v})")
        _check(ch.burst_ms > 0, source, f"{key}.burst_ms", f"must be > 0 (got {ch.burst_ms})")
        _check(ch.burst_loss_pct < 100, source, f"{key}.burst_loss_pct",
               f"must be below 100 (a link always in a burst is an outage) (got {ch.burst_loss_pct:g})")
        for start, duration in ch.outages:
            _check(start >= 0 and duration > 0, source, f"{key}.outages",
                   f"need start_s >= 0 and duration_s > 0 (got [{start:g}, {duration:g}])")
    _check(all(t > 0 for t in faults.companion_kill_at_s), source, "link.faults.companion_kill_at_s",
           f"must be sim times > 0 (got {list(faults.companion_kill_at_s)})")
    r = faults.companion_restart_after_s
    _check(math.isfinite(r) and r >= 0, source, "link.faults.companion_restart_after_s",
           f"must be >= 0 (got {r})")


def _plain(value: Any) -> Any:
    """Tuples (as the dataclasses hold them) back to TOML-like lists."""
    return [_plain(v) for v in value] if isinstance(value, (tuple, list)) else value


def with_settings(mission: Mission, settings: list[str], source: str = "command line") -> Mission:
    """The mission with any keys set from ``"SECTION.KEY=VALUE"`` strings (a TOML value), e.g.
    ``policy.horizon=8``, ``target.localised_2sigma_m=30``, ``time_limit_s=600``. The result is
    validated as a mission file is (a bad key or value raises :class:`MissionError` naming it);
    ``[link.faults]`` keys go through :func:`with_fault_settings`."""
    if not settings:
        return mission
    data = tomllib.loads(dump_mission(mission))
    for item in settings:
        key, sep, text = item.partition("=")
        key = key.strip()
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"] if sep and key else None
        except tomllib.TOMLDecodeError:
            value = None
        if value is None:
            raise MissionError(f"{source}: {item!r}: expected SECTION.KEY=VALUE with a TOML value, e.g. "
                               f"policy.horizon=8")
        parts = key.split(".")
        if parts[:2] == ["link", "faults"]:
            raise MissionError(f"{source}: {key!r}: set link faults with --fault KEY=VALUE")
        table = data
        for part in parts[:-1]:
            table = table.setdefault(part, {})
            if not isinstance(table, dict):
                raise MissionError(f"{source}: {key!r}: {part!r} is not a section")
        table[parts[-1]] = value
        if parts[0] == "start" and parts[-1] == "sample_from_prior" and value is True:
            data["start"].pop("position_ned_m", None)
        if parts[0] == "map" and parts[-1] in ("name", "file"):
            data["map"].pop("file" if parts[-1] == "name" else "name", None)
    return parse_mission(data, source=mission.source)


def with_fault_settings(mission: Mission, settings: list[str], source: str = "command line") -> Mission:
    """The mission with ``[link.faults]`` settings applied, each ``"KEY=VALUE"`` with a TOML value:
    ``loss_pct=20`` (both directions), ``to_vehicle.latency_ms=100`` (one direction),
    ``outages=[[60, 5]]``, ``companion_kill_at_s=[120]``. A bad setting raises :class:`MissionError`
    naming it."""
    faults = mission.link.faults
    table: dict[str, Any] = {d: {f.name: _plain(getattr(getattr(faults, d), f.name))
                                 for f in dataclasses.fields(ChannelFaultSpec)} for d in _DIRECTIONS}
    for key in ("companion_kill_at_s", "companion_restart", "companion_restart_after_s"):
        table[key] = _plain(getattr(faults, key))
    channel_keys = {f.name for f in dataclasses.fields(ChannelFaultSpec)}
    for item in settings:
        key, sep, text = item.partition("=")
        key = key.strip()
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"] if sep else None
        except tomllib.TOMLDecodeError:
            value = None
        if value is None:
            raise MissionError(f"{source}: {item!r}: expected KEY=VALUE with a TOML value, e.g. loss_pct=20")
        parts = key.split(".")
        if len(parts) == 1 and key in channel_keys:
            for direction in _DIRECTIONS:
                table[direction][key] = value
        elif len(parts) == 2 and parts[0] in _DIRECTIONS and parts[1] in channel_keys:
            table[parts[0]][parts[1]] = value
        elif len(parts) == 1 and key in table and key not in _DIRECTIONS:
            table[key] = value
        else:
            known = ", ".join(sorted(channel_keys | {"companion_kill_at_s", "companion_restart",
                                                     "companion_restart_after_s"}))
            raise MissionError(f"{source}: {key!r}: unknown fault setting (known: {known}; prefix to_vehicle. or "
                               f"to_companion. for one direction)")
    return mission.with_overrides(link__faults=_link_faults(source, table))


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------


def builtin_missions() -> dict[str, str]:
    """Built-in mission names and their package resource file names."""
    names = {}
    for entry in resources.files("dualnav.missions").iterdir():
        if entry.name.endswith(".toml"):
            names[entry.name[: -len(".toml")]] = entry.name
    return dict(sorted(names.items()))


def load_mission(spec: str | Path | None = None) -> Mission:
    """Load a mission by built-in name (``"detour"``, ``"jacksboro"``) or from a ``.toml`` path.

    ``None`` gives the default mission (``detour``).
    """
    spec = "detour" if spec is None else spec
    builtin = builtin_missions()
    if isinstance(spec, str) and spec in builtin:
        text = resources.files("dualnav.missions").joinpath(builtin[spec]).read_text(encoding="utf-8")
        source = f"builtin:{spec}"
    else:
        path = Path(spec)
        if not path.exists():
            raise MissionError(f"{path}: no such mission file (built-in missions: {', '.join(builtin)})")
        if path.is_dir():
            raise MissionError(f"{path}: is a directory, not a mission file")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise MissionError(f"{path}: cannot read ({exc})") from None
        source = str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MissionError(f"{source}: not valid TOML ({exc})") from None
    return parse_mission(data, source)


# ----------------------------------------------------------------------------------------------
# Random streams
# ----------------------------------------------------------------------------------------------

STREAMS = ("truth_start", "process_noise", "altimeter", "velocity_sensor", "companion", "link", "policy")


def seed_streams(seed: int) -> dict[str, np.random.Generator]:
    """Independent generators for each consumer, derived from the mission seed.

    ``numpy.random.SeedSequence(seed).spawn(len(STREAMS))``: the sim uses ``truth_start``,
    ``process_noise``, ``altimeter``, ``velocity_sensor`` and ``link``; the companion uses
    ``companion``. A consumer's stream does not depend on how many draws the others make, which is
    what gives common random numbers across policies.
    """
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {name: np.random.default_rng(child) for name, child in zip(STREAMS, children)}


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------


def _toml_char(c: str) -> str:
    """One character of a TOML basic string: quote, backslash and control characters escaped."""
    if c in ('"', "\\"):
        return "\\" + c
    if ord(c) < 0x20 or ord(c) == 0x7F:
        return f"\\u{ord(c):04X}"
    return c


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + "".join(_toml_char(c) for c in value) + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def dump_mission(mission: Mission) -> str:
    """The mission as TOML text that :func:`load_mission` reads back to an equal mission.

    A map file is written as an absolute path so the text stands on its own (the runner writes the
    mission it actually flew next to the flight's logs and hands that file to the companion).
    """
    lines = [f"# mission flown, as read from {mission.source}"]
    for key in ("name", "description", "seed", "time_limit_s"):
        lines.append(f"{key} = {_toml_value(getattr(mission, key))}")
    for section in _SECTIONS:
        spec = getattr(mission, section)
        lines.append("")
        lines.append(f"[{section}]")
        for fld in dataclasses.fields(spec):
            value = getattr(spec, fld.name)
            if section == "map" and fld.name == "file" and value is not None:
                value = str(Path(mission.resolve_map_path()).resolve())
            if isinstance(value, LinkFaultSpec):
                continue
            if section == "link" and fld.name == "signing_key_file" and value is not None:
                value = mission.resolve_signing_key_path()
            if value is not None:
                lines.append(f"{fld.name} = {_toml_value(value)}")
    faults = mission.link.faults
    if faults != LinkFaultSpec():
        lines += ["", "[link.faults]"]
        for key in ("companion_kill_at_s", "companion_restart", "companion_restart_after_s"):
            lines.append(f"{key} = {_toml_value(getattr(faults, key))}")
        for direction in _DIRECTIONS:
            lines += ["", f"[link.faults.{direction}]"]
            channel = getattr(faults, direction)
            for fld in dataclasses.fields(channel):
                lines.append(f"{fld.name} = {_toml_value(getattr(channel, fld.name))}")
    for waypoint in mission.waypoints:
        lines += ["", "[[waypoints]]"]
        for fld in dataclasses.fields(waypoint):
            value = getattr(waypoint, fld.name)
            if value is not None:
                lines.append(f"{fld.name} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"
