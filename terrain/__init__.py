"""Terrain maps shared by the vehicle side (``sim``) and the companion: loaders, smooth interpolation.

- :class:`TerrainMap`: elevation on a local NED grid with a C² bicubic spline; numpy evaluation (NaN
  off the map) and a CasADi function of the same spline (inputs clamped to the map).
- :func:`load_map`: built-in names (``BUILTIN_MAPS``: ``"detour"``, ``"jacksboro"``), ``.npz``, ``.asc``,
  SRTM ``.hgt`` / ``.hgt.zip`` files and mosaics (a folder or a glob of tiles), and any raster GDAL reads
  (GeoTIFF, ESRI and ArcInfo grids, ...) through ``rasterio``; :class:`MapSource` carries a spec with
  its load options (origin, void limit, sea level). Reference: ``docs/maps.md``.
- :func:`synthetic_map`, :func:`detour_map`: smooth random relief and the default mission's map.
- :func:`geodetic_to_local`, :func:`local_to_geodetic`: the equirectangular projection the loaders use.
"""

from dualnav.terrain.builtin import BUILTIN_MAPS
from dualnav.terrain.loaders import MapSource, load_map
from dualnav.terrain.synthetic import detour_map, synthetic_map
from dualnav.terrain.terrain_map import GeodeticOrigin, TerrainError, TerrainMap, geodetic_to_local, local_to_geodetic

__all__ = [
    "BUILTIN_MAPS",
    "GeodeticOrigin",
    "MapSource",
    "TerrainError",
    "TerrainMap",
    "detour_map",
    "geodetic_to_local",
    "load_map",
    "local_to_geodetic",
    "synthetic_map",
]
