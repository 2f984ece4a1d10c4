"""Mission files (TOML) and their schema, shared by the vehicle side and the companion.

The package by job:

- :mod:`missions.schema`: the sections as frozen dataclasses, with their defaults;
- :mod:`missions.mission`: the whole :class:`Mission` and the operations on it;
- :mod:`missions.parsing`: a TOML table to a :class:`Mission` (types, unknown keys);
- :mod:`missions.validation`: the value checks;
- :mod:`missions.overrides`: ``--set`` and ``--fault`` settings;
- :mod:`missions.dumping`: a mission back to TOML;
- :mod:`missions.loading`: built-in missions by name, files by path;
- :mod:`missions.random_streams`: the seeded random streams of a flight;
- :mod:`missions.retired_keys`: keys that were removed or moved, and what to say about them;
- :mod:`missions.errors`: :class:`MissionError`, whose one-line message names the file and the key.
"""

from dualnav.missions.dumping import dump_mission
from dualnav.missions.errors import MissionError
from dualnav.missions.loading import builtin_missions, load_mission
from dualnav.missions.mission import Mission
from dualnav.missions.overrides import with_fault_settings, with_settings
from dualnav.missions.parsing import parse_mission
from dualnav.missions.random_streams import STREAMS, seed_streams
from dualnav.missions.schema import (POLICY_NAMES, SOLVE_BUDGETS, ChannelFaultSpec, CompanionSpec, FilterSpec,
                                     LinkFaultSpec, LinkSpec, MapSpec, PlantSpec, PolicySpec, PriorSpec, SensorSpec,
                                     SimSpec, StartSpec, TargetSpec, WaypointSpec)

__all__ = [
    "POLICY_NAMES",
    "SOLVE_BUDGETS",
    "STREAMS",
    "ChannelFaultSpec",
    "FilterSpec",
    "LinkFaultSpec",
    "LinkSpec",
    "MapSpec",
    "Mission",
    "MissionError",
    "PlantSpec",
    "PolicySpec",
    "PriorSpec",
    "SensorSpec",
    "SimSpec",
    "CompanionSpec",
    "StartSpec",
    "TargetSpec",
    "WaypointSpec",
    "builtin_missions",
    "dump_mission",
    "load_mission",
    "parse_mission",
    "seed_streams",
    "with_fault_settings",
    "with_settings",
]
