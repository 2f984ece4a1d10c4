"""Mission files (TOML) and their schema, shared by the vehicle side and the companion."""

from dualnav.missions.schema import (POLICY_NAMES, STREAMS, ChannelFaultSpec, LinkFaultSpec, Mission, MissionError,
                                      builtin_missions, dump_mission, load_mission, parse_mission, seed_streams,
                                      with_fault_settings, with_settings)

__all__ = [
    "POLICY_NAMES",
    "STREAMS",
    "ChannelFaultSpec",
    "LinkFaultSpec",
    "Mission",
    "MissionError",
    "builtin_missions",
    "dump_mission",
    "load_mission",
    "parse_mission",
    "seed_streams",
    "with_fault_settings",
    "with_settings",
]
