"""Built-in terrain maps, by name: ``BUILTIN_MAPS[name]()`` returns a cached :class:`TerrainMap`.

- ``"detour"``: the default mission's synthetic map (:func:`terrain.synthetic.detour_map`):
  north, east in 0..8000 m, a flat 300 m plateau over ``|east - 4000| <= 1000``, rough relief beside.
- ``"jacksboro"``: matplotlib's sample DEM ``jacksboro_fault_dem.npz`` (real terrain, 3 arc-second,
  Tennessee) read by the ``.npz`` loader, local origin at its south-west sample
  (36.44667 N, 84.41333 W): north 0..31 718 m, east 0..30 034 m on a 92.47 m x 74.71 m grid
  (344 x 403), elevation 236..1076 m.

- ``"topobathy"``: matplotlib's sample grid ``topobathy.npz`` (real topography and bathymetry of the
  Strait of Georgia and Vancouver Island, 48.02-49.98 N, 125.98-122.02 W, 91 x 120 samples of
  0.0223° x 0.0333°, i.e. 2.43 km x 2.49 km; -1437..2205 m), local origin at its south-west sample:
  north 0..219 km, east 0..296 km. Below 0 m it is sea floor: missions over it set a sea level so
  that the altimeter sees the water surface.

The cached maps are shared objects; their arrays are read-only. ``load_builtin(name, origin)`` gives an
uncached map with another geodetic origin (for ``jacksboro`` the projection is redone around it).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

from dualnav.terrain.grids import geodetic_grid_to_map
from dualnav.terrain.npz_files import load_npz
from dualnav.terrain.synthetic import detour_map
from dualnav.terrain.terrain_map import GeodeticOrigin, TerrainError, TerrainMap

JACKSBORO_SAMPLE = "jacksboro_fault_dem.npz"
"""File name of the matplotlib sample DEM."""


def load_jacksboro(origin: GeodeticOrigin | None = None) -> TerrainMap:
    """Load matplotlib's ``jacksboro_fault_dem.npz`` (:func:`dualnav.terrain.npz_files.load_npz`; no download)."""
    from matplotlib import cbook

    try:
        path = cbook.get_sample_data(JACKSBORO_SAMPLE, asfileobj=False)
    except (OSError, ValueError) as err:
        raise TerrainError(f"{JACKSBORO_SAMPLE}: matplotlib sample data not available ({err})") from None
    return load_npz(path, origin, name="jacksboro")


TOPOBATHY_SAMPLE = "topobathy.npz"
"""File name of matplotlib's topography/bathymetry sample grid."""


def load_topobathy(origin: GeodeticOrigin | None = None) -> TerrainMap:
    """Load matplotlib's ``topobathy.npz`` (keys ``topo (91, 120)``, row 0 south; ``latitude``, ``longitude``).

    Its axes are stored as float32, whose rounding makes the steps uneven by ~2e-4 of a step: the
    grid is taken as regular from the first to the last sample (``(last - first)/(n - 1)``).
    """
    from matplotlib import cbook

    try:
        path = cbook.get_sample_data(TOPOBATHY_SAMPLE, asfileobj=False)
        with np.load(path) as archive:
            topo = np.asarray(archive["topo"], dtype=float)
            lat = np.asarray(archive["latitude"], dtype=float)
            lon = np.asarray(archive["longitude"], dtype=float)
    except (OSError, ValueError, KeyError) as err:
        raise TerrainError(f"{TOPOBATHY_SAMPLE}: matplotlib sample data not available ({err})") from None
    lon = np.where(lon > 180.0, lon - 360.0, lon)
    dlat = (lat[-1] - lat[0]) / (lat.size - 1)
    dlon = (lon[-1] - lon[0]) / (lon.size - 1)
    return geodetic_grid_to_map(topo[::-1], float(lat[0]), float(lon[0]), dlat, dlon, "topobathy", origin)


@functools.lru_cache(maxsize=1)
def _cached_detour() -> TerrainMap:
    return detour_map()


@functools.lru_cache(maxsize=1)
def _cached_jacksboro() -> TerrainMap:
    return load_jacksboro()


@functools.lru_cache(maxsize=1)
def _cached_topobathy() -> TerrainMap:
    return load_topobathy()


BUILTIN_MAPS: dict[str, Callable[[], TerrainMap]] = {"detour": _cached_detour, "jacksboro": _cached_jacksboro,
                                                     "topobathy": _cached_topobathy}
"""Built-in map name -> cached loader."""


def load_builtin(name: str, origin: GeodeticOrigin | None = None) -> TerrainMap:
    """Built-in map ``name``; cached when ``origin`` is None, else rebuilt with that geodetic origin."""
    if name not in BUILTIN_MAPS:
        raise TerrainError(f"{name}: unknown built-in map (known: {', '.join(sorted(BUILTIN_MAPS))})")
    if origin is None:
        return BUILTIN_MAPS[name]()
    if name == "jacksboro":
        return load_jacksboro(origin)
    if name == "topobathy":
        return load_topobathy(origin)
    return BUILTIN_MAPS[name]().with_origin(origin)
