"""Built-in terrain maps, by name: ``BUILTIN_MAPS[name]()`` returns a cached :class:`TerrainMap`.

- ``"detour"``: the default mission's synthetic map (DESIGN §10, :func:`terrain.synthetic.detour_map`):
  north, east in 0..8000 m, a flat 300 m plateau over ``|east - 4000| <= 1000``, rough relief beside.
- ``"jacksboro"``: matplotlib's sample DEM ``jacksboro_fault_dem.npz`` (real terrain, 3 arc-second,
  Tennessee; DESIGN §11) read by the ``.npz`` loader, local origin at its south-west sample
  (36.44667 N, 84.41333 W): north 0..31 718 m, east 0..30 034 m on a 92.47 m x 74.71 m grid
  (344 x 403), elevation 236..1076 m.

The cached maps are shared objects; their arrays are read-only. ``load_builtin(name, origin)`` gives an
uncached map with another geodetic origin (for ``jacksboro`` the projection is redone around it).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

from terrain.loaders import load_npz
from terrain.synthetic import detour_map
from terrain.terrain_map import GeodeticOrigin, TerrainError, TerrainMap

JACKSBORO_SAMPLE = "jacksboro_fault_dem.npz"
"""File name of the matplotlib sample DEM."""


def load_jacksboro(origin: GeodeticOrigin | None = None) -> TerrainMap:
    """Load matplotlib's ``jacksboro_fault_dem.npz`` through :func:`terrain.loaders.load_npz` (no download)."""
    from matplotlib import cbook

    try:
        path = cbook.get_sample_data(JACKSBORO_SAMPLE, asfileobj=False)
    except (OSError, ValueError) as err:
        raise TerrainError(f"{JACKSBORO_SAMPLE}: matplotlib sample data not available ({err})") from None
    return load_npz(path, origin, name="jacksboro")


@functools.lru_cache(maxsize=1)
def _cached_detour() -> TerrainMap:
    return detour_map()


@functools.lru_cache(maxsize=1)
def _cached_jacksboro() -> TerrainMap:
    return load_jacksboro()


BUILTIN_MAPS: dict[str, Callable[[], TerrainMap]] = {"detour": _cached_detour, "jacksboro": _cached_jacksboro}
"""Built-in map name -> cached loader."""


def load_builtin(name: str, origin: GeodeticOrigin | None = None) -> TerrainMap:
    """Built-in map ``name``; cached when ``origin`` is None, else rebuilt with that geodetic origin."""
    if name not in BUILTIN_MAPS:
        raise TerrainError(f"{name}: unknown built-in map (known: {', '.join(sorted(BUILTIN_MAPS))})")
    if origin is None:
        return BUILTIN_MAPS[name]()
    if name == "jacksboro":
        return load_jacksboro(origin)
    return BUILTIN_MAPS[name]().with_origin(origin)
