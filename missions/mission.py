"""The whole mission, :class:`Mission`: its sections (:mod:`missions.schema`), the top-level keys, and the
operations on a validated mission (overrides, a campaign run's mission, paths relative to the file).

Usage::

    from dualnav.missions import load_mission
    mission = load_mission("detour")          # a built-in name, or a path to a .toml file
    mission.plant.damping_c                   # 0.1
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dualnav.missions.schema import (CompanionSpec, FilterSpec, LinkSpec, MapSpec, PlantSpec, PolicySpec, PriorSpec,
                                     SensorSpec, SimSpec, StartSpec, TargetSpec, setting)
from dualnav.missions.validation import validate_mission

if TYPE_CHECKING:  # terrain is imported when a map is resolved, not with the schema
    from dualnav.terrain import MapSource

__all__ = ["Mission"]


@dataclass(frozen=True)
class Mission:
    """A whole mission, validated."""

    name: str = field(metadata={"doc": "label (none: the file's name)"})  # no default: parsing gives the file's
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
    companion: CompanionSpec = field(default_factory=CompanionSpec)
    description: str = setting("", "label")
    seed: int = setting(
        0, "one seed for every random draw (truth start, process noise, each sensor, the companion's filter), split "
        "with `numpy.random.SeedSequence.spawn`")
    time_limit_s: float = setting(900.0, "sim seconds before the flight ends")
    waypoints: tuple = setting((), "`[[waypoints]]`: the mission the vehicle starts with, in order")
    source: str = "<memory>"  # where it was read from; not a TOML key

    def geodetic_origin(self, terrain=None):
        """The :class:`terrain.GeodeticOrigin` that MAVLink's latitudes and longitudes are taken from:
        ``[sim] origin_lat_deg, origin_lon_deg`` if given, else the map's own origin, else 45° N 6° E at 0 m.
        The vehicle and the companion both use it (the companion with the map it loaded)."""
        from dualnav.terrain import GeodeticOrigin

        if self.sim.origin_lat_deg is not None and self.sim.origin_lon_deg is not None:  # both or neither
            return GeodeticOrigin(self.sim.origin_lat_deg, self.sim.origin_lon_deg, 0.0)
        origin = getattr(terrain, "origin", None)
        return origin if origin is not None else GeodeticOrigin(45.0, 6.0, 0.0)

    def with_overrides(self, **changes: Any) -> Mission:
        """A copy with top-level fields or ``section__field`` entries replaced (``section__table__field`` for
        a sub-table's, e.g. ``policy__fisher_drift__theta``), validated again.

        ``mission.with_overrides(seed=3, policy__name="alpha", sim__mode="realtime")``; a value of
        ``None`` means "keep" (so command-line options that were not given can be passed as they are).
        """
        nested: dict[str, Any] = {}
        for key, value in changes.items():
            if value is None:
                continue
            *path, last = key.split("__")
            table = nested
            for part in path:
                table = table.setdefault(part, {})
            table[last] = value
        new = _replaced(self, nested)
        validate_mission(new, self.source)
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
        validate_mission(new, self.source)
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
        if self.sim.origin_lat_deg is not None and self.sim.origin_lon_deg is not None:  # both or neither
            origin = GeodeticOrigin(self.sim.origin_lat_deg, self.sim.origin_lon_deg, 0.0)
        return MapSource(spec, origin=origin, max_void_fraction=self.map.max_void_fraction,
                         sea_level_m=self.map.sea_level_m, crop_north_m=self.map.crop_north_m,
                         crop_east_m=self.map.crop_east_m, cell_m=self.map.cell_m)


def _replaced(spec, changes: dict[str, Any]):
    """``dataclasses.replace`` of ``spec`` with ``changes``, a dict's value replacing inside that field's dataclass."""
    return dataclasses.replace(spec, **{key: _replaced(getattr(spec, key), value) if isinstance(value, dict) else value
                                        for key, value in changes.items()})
