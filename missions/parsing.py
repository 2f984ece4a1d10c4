"""A parsed TOML table -> a validated :class:`Mission`: unknown keys refused, every value converted to its
field's type, ``[link.faults]`` expanded to both directions; each failure a :class:`MissionError`
naming the file and the dotted key."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from dualnav.missions.errors import mission_error as _err
from dualnav.missions.mission import Mission
from dualnav.missions.retired_keys import retired_key_problem
from dualnav.missions.schema import (FAULT_DIRECTIONS, POLICY_TABLES, SECTIONS, TOP_LEVEL_KEYS, ChannelFaultSpec,
                                     LinkFaultSpec, LinkSpec, PolicySpec, WaypointSpec)
from dualnav.missions.validation import validate_mission

__all__ = ["parse_mission", "link_faults"]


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



def link_faults(source: str, table: Any) -> LinkFaultSpec:
    """``[link.faults]``: keys of :class:`ChannelFaultSpec` apply to both directions, and the
    ``to_vehicle`` / ``to_companion`` sub-tables override them for one direction."""
    if not isinstance(table, dict):
        raise _err(source, "link.faults", "must be a table")
    both = {k: v for k, v in table.items()
            if k not in FAULT_DIRECTIONS + ("companion_kill_at_s", "companion_restart", "companion_restart_after_s")}
    common = _channel_fields(source, "link.faults", both)
    kwargs: dict[str, Any] = {}
    for direction in FAULT_DIRECTIONS:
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
    subtables = POLICY_TABLES if cls is PolicySpec else {}  # TOML name -> (attribute, dataclass)
    attributes = {attribute for attribute, _ in subtables.values()}
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in attributes}
    kwargs = {}
    for key, value in table.items():
        if key in subtables:
            attribute, sub_cls = subtables[key]
            kwargs[attribute] = _section(source, f"{name}.{key}", sub_cls, value)
            continue
        if key not in fields:
            retired = retired_key_problem(f"{name}.{key}")
            if retired is not None:
                raise _err(source, f"{name}.{key}", retired)
            known = ", ".join(sorted([*fields, *(f"[{name}.{sub}]" for sub in subtables)]))
            raise _err(source, f"{name}.{key}", f"unknown key (known: {known})")
        if cls is LinkSpec and key == "faults":
            kwargs[key] = link_faults(source, value)
        else:
            kwargs[key] = _coerce(source, f"{name}.{key}", value, str(fields[key].type))
    return cls(**kwargs)


def parse_mission(data: dict[str, Any], source: str = "<memory>") -> Mission:
    """Build a validated :class:`Mission` from a parsed TOML table."""
    for key in data:
        if key not in TOP_LEVEL_KEYS and key not in SECTIONS:
            known = ", ".join(sorted(set(TOP_LEVEL_KEYS) | set(SECTIONS)))
            raise _err(source, key, f"unknown key (known: {known})")
    for required in ("map", "prior", "target"):
        if required not in data:
            raise _err(source, required, "section is required")
    sections = {name: _section(source, name, cls, data.get(name, {})) for name, cls in SECTIONS.items()}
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
    validate_mission(mission, source)
    return mission

