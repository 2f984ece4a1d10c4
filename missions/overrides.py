"""Settings from the command line: ``--set SECTION.KEY=VALUE`` (:func:`with_settings`) and
``--fault KEY=VALUE`` (:func:`with_fault_settings`), each validated as a mission file is."""

from __future__ import annotations

import dataclasses
import tomllib
from typing import Any

from dualnav.missions.dumping import dump_mission
from dualnav.missions.errors import MissionError
from dualnav.missions.mission import Mission
from dualnav.missions.parsing import link_faults, parse_mission
from dualnav.missions.schema import FAULT_DIRECTIONS, ChannelFaultSpec

__all__ = ["with_settings", "with_fault_settings"]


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
                                 for f in dataclasses.fields(ChannelFaultSpec)} for d in FAULT_DIRECTIONS}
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
            for direction in FAULT_DIRECTIONS:
                table[direction][key] = value
        elif len(parts) == 2 and parts[0] in FAULT_DIRECTIONS and parts[1] in channel_keys:
            table[parts[0]][parts[1]] = value
        elif len(parts) == 1 and key in table and key not in FAULT_DIRECTIONS:
            table[key] = value
        else:
            known = ", ".join(sorted(channel_keys | {"companion_kill_at_s", "companion_restart",
                                                     "companion_restart_after_s"}))
            raise MissionError(f"{source}: {key!r}: unknown fault setting (known: {known}; prefix to_vehicle. or "
                               f"to_companion. for one direction)")
    return mission.with_overrides(link__faults=link_faults(source, table))

