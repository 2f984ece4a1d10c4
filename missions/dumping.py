"""A mission written back as TOML text (:func:`dump_mission`), which :func:`missions.load_mission` reads back to
an equal mission: the runner writes the mission it flew next to the flight's logs and hands that file
to the companion; campaigns write one per flight."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from dualnav.missions.mission import Mission
from dualnav.missions.schema import FAULT_DIRECTIONS, POLICY_TABLES, SECTIONS, LinkFaultSpec

__all__ = ["dump_mission", "toml_value"]


def _toml_char(c: str) -> str:
    """One character of a TOML basic string: quote, backslash and control characters escaped."""
    if c in ('"', "\\"):
        return "\\" + c
    if ord(c) < 0x20 or ord(c) == 0x7F:
        return f"\\u{ord(c):04X}"
    return c


def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + "".join(_toml_char(c) for c in value) + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def dump_mission(mission: Mission) -> str:
    """The mission as TOML text that :func:`load_mission` reads back to an equal mission.

    A map file is written as an absolute path so the text stands on its own (the runner writes the
    mission it actually flew next to the flight's logs and hands that file to the companion).
    """
    lines = [f"# mission flown, as read from {mission.source}"]
    for key in ("name", "description", "seed", "time_limit_s"):
        lines.append(f"{key} = {toml_value(getattr(mission, key))}")
    for section in SECTIONS:
        spec = getattr(mission, section)
        lines.append("")
        lines.append(f"[{section}]")
        for fld in dataclasses.fields(spec):
            value = getattr(spec, fld.name)
            if section == "map" and fld.name == "file" and value is not None:
                value = str(Path(mission.resolve_map_path()).resolve())
            if dataclasses.is_dataclass(value):  # a sub-table: [link.faults] below, [policy.<name>] next
                continue
            if section == "link" and fld.name == "signing_key_file" and value is not None:
                value = mission.resolve_signing_key_path()
            if value is not None:
                lines.append(f"{fld.name} = {toml_value(value)}")
        if section == "policy":
            for table, (attribute, _) in POLICY_TABLES.items():
                sub = getattr(spec, attribute)
                lines += ["", f"[policy.{table}]"]
                lines += [f"{fld.name} = {toml_value(getattr(sub, fld.name))}" for fld in dataclasses.fields(sub)]
    faults = mission.link.faults
    if faults != LinkFaultSpec():
        lines += ["", "[link.faults]"]
        for key in ("companion_kill_at_s", "companion_restart", "companion_restart_after_s"):
            lines.append(f"{key} = {toml_value(getattr(faults, key))}")
        for direction in FAULT_DIRECTIONS:
            lines += ["", f"[link.faults.{direction}]"]
            channel = getattr(faults, direction)
            for fld in dataclasses.fields(channel):
                lines.append(f"{fld.name} = {toml_value(getattr(channel, fld.name))}")
    for waypoint in mission.waypoints:
        lines += ["", "[[waypoints]]"]
        for fld in dataclasses.fields(waypoint):
            value = getattr(waypoint, fld.name)
            if value is not None:
                lines.append(f"{fld.name} = {toml_value(value)}")
    return "\n".join(lines) + "\n"
