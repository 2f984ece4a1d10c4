"""Checks of a mission against its loaded map, before anything flies.

:func:`check_flight_plan` refuses, with one line naming the key, the value and the map's extent or
terrain height:

- a true start (``start.position_ned_m``, or the prior mean ``prior.position_ned_m`` when
  ``start.sample_from_prior``), a target (``target.position_ned_m``) or a ``[[waypoints]]`` position
  outside the map's extent (the closed rectangle where :meth:`terrain.TerrainMap.elevation` is defined;
  off it the altimeter truth and the filter's likelihood are NaN and ``summary.json`` gets NaN);
- a start less than :data:`START_CLEARANCE_M` above the terrain (the map's bicubic surface at the start's
  north and east, :meth:`terrain.TerrainMap.elevation`, sea level included): a start below the ground, or
  so near it that the first metres of a descent or of the altimeter's noise (2 m) hit it.

Pure: the terrain is anything with ``extent`` ``(north_min, north_max, east_min, east_max)`` and
``elevation(north, east)`` (numpy arrays in, NaN off the map); nothing is read or written.
"""

from __future__ import annotations

import math

import numpy as np

from dualnav.missions.errors import MissionError
from dualnav.missions.mission import Mission

START_CLEARANCE_M = 10.0
"""Least height of the true start above the terrain, metres (five altimeter sigmas of the missions' 2 m)."""


def _format_position(position) -> str:
    return "[" + ", ".join(f"{float(v):g}" for v in position) + "]"


def _extent_text(terrain) -> str:
    n0, n1, e0, e1 = terrain.extent
    name = getattr(terrain, "name", "") or "the map"
    return f"{name} covers north {n0:.0f}..{n1:.0f} m, east {e0:.0f}..{e1:.0f} m"


def is_on_map(north_m: float, east_m: float, extent) -> bool:
    """Whether ``(north_m, east_m)`` lies in the closed rectangle ``extent = (n0, n1, e0, e1)``."""
    n0, n1, e0, e1 = extent
    return n0 <= north_m <= n1 and e0 <= east_m <= e1


def flight_plan_positions(mission: Mission) -> list[tuple[str, tuple[float, float, float]]]:
    """``(key, position NED)`` of every point the flight must reach or start from, in mission order: the
    start (its key says where it came from), the ``[[waypoints]]`` with a position, the target."""
    if mission.start.sample_from_prior:
        start = ("prior.position_ned_m (the start's mean, start.sample_from_prior = true)",
                 mission.prior.position_ned_m)
    else:
        assert mission.start.position_ned_m is not None  # validated: given unless drawn from the prior
        start = ("start.position_ned_m", mission.start.position_ned_m)
    points = [start]
    points += [(f"waypoints[{i}].position_ned_m", w.position_ned_m)
               for i, w in enumerate(mission.waypoints) if w.position_ned_m is not None]
    points.append(("target.position_ned_m", mission.target.position_ned_m))
    return points


def check_flight_plan(mission: Mission, terrain, clearance_m: float = START_CLEARANCE_M) -> None:
    """Raise :class:`MissionError` if a point of the flight plan is off ``terrain`` or the start is within
    ``clearance_m`` of the ground (module docstring); the first problem found, in mission order."""
    points = flight_plan_positions(mission)
    for key, position in points:
        if not is_on_map(position[0], position[1], terrain.extent):
            raise MissionError(f"{mission.source}: {key} = {_format_position(position)} is off the map "
                               f"({_extent_text(terrain)})")
    key, start = points[0]
    ground = float(np.asarray(terrain.elevation(np.array([start[0]]), np.array([start[1]])), dtype=float).ravel()[0])
    height = -float(start[2]) - ground
    if not math.isfinite(height) or height < clearance_m:
        where = "below" if height < 0 else "above"
        highest_down = -ground - clearance_m
        raise MissionError(f"{mission.source}: {key} = {_format_position(start)} is {abs(height):.1f} m {where} "
                           f"the terrain (elevation {ground:.1f} m there, so down must be <= {highest_down:g}); "
                           f"the start must be at least {clearance_m:g} m above it")
