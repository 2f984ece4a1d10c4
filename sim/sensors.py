"""Sensor models of the vehicle: radar altimeter over the map and a velocity sensor.

- Radar altimeter: ``y_alt = -d - h_m(n, e) + ε``, ``ε ~ N(0, σ_alt²)``: height above the terrain
  under the true position. Over a point outside the map there is nothing to measure: the reading is
  ``None`` and goes out as ``bottom_clearance = -1`` ("no measurement", docs/contract.md).
- Velocity sensor: ``y_v = v + ε_v``, ``ε_v ~ N(0, σ_v² I₃)``, in NED.

Each sensor draws from its own generator so the draws of one do not shift the other's.
"""

from __future__ import annotations

import numpy as np

__all__ = ["height_above_terrain", "altimeter_reading", "velocity_reading"]


def height_above_terrain(state: np.ndarray, terrain) -> float:
    """True height above the map, ``-d - h_m(n, e)`` (NaN outside the map). state: (6,). A map with
    ``elevation_at`` (one point, a float: :meth:`terrain.TerrainMap.elevation_at`) is asked that way."""
    if hasattr(terrain, "elevation_at"):
        h = terrain.elevation_at(float(state[0]), float(state[1]))
    else:
        h = float(terrain.elevation(np.array([state[0]]), np.array([state[1]]))[0])
    return -float(state[2]) - h


def altimeter_reading(state: np.ndarray, terrain, sigma_m: float, rng: np.random.Generator) -> float | None:
    """One noisy altimeter reading, or ``None`` outside the map.

    The noise is drawn in both cases so the stream stays aligned whatever the path.
    """
    noise = float(rng.normal(0.0, sigma_m))
    height = height_above_terrain(state, terrain)
    if not np.isfinite(height):
        return None
    return height + noise


def velocity_reading(state: np.ndarray, sigma_m_s: float, rng: np.random.Generator) -> np.ndarray:
    """One noisy NED velocity reading, shape (3,)."""
    return np.asarray(state[3:6], dtype=float) + rng.normal(0.0, sigma_m_s, size=3)
