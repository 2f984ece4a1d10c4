"""Synthetic terrain: smooth random relief and the built-in ``detour`` map (docs/maps.md).

Random relief
-------------
:func:`gaussian_random_field` draws white Gaussian noise on a padded grid and convolves it with a
Gaussian kernel of standard deviation ``σ_k = ℓ/√2`` (in grid cells ``ℓ/(√2 Δ)``). The result is a
stationary Gaussian field with covariance

.. math::

    \\operatorname{cov}(r(x), r(x')) \\propto \\exp\\big(-\\lVert x - x'\\rVert^2 / (2\\ell^2)\\big),

which is then standardised on the grid (sample mean 0, sample std 1). Scaled to a relief std
``σ``, its slopes have a standard deviation of about ``σ/ℓ`` per axis (``-C''(0) = σ²/ℓ²``): 0.2
for the defaults ``σ = 40 m``, ``ℓ = 200 m``. The padding (4 kernel std on each side) keeps the
map edges statistically like the interior. Everything is drawn from the ``Generator`` passed in,
so a given generator state gives the same map.

The detour map
--------------
``h(n, e) = h_p + w(|e - e_c|) σ r(n, e)``: a plateau at exactly ``h_p`` where
``|e - e_c| <= half_width``, rough relief ``σ r`` where ``|e - e_c| >= half_width + transition``,
and between them the C^∞ blend

.. math::

    w(t) = \\frac{f(t)}{f(t) + f(1 - t)}, \\quad f(t) = e^{-1/t}\\ (t > 0),\\ f(t) = 0\\ (t \\le 0),

with ``t = (|e - e_c| - half_width)/transition``. All its derivatives vanish at both ends, so the
plateau stays flat to within the interpolant's ripple. The recipe (seed and parameters) is the
package file ``terrain/data/detour.toml``.

Import as ``from terrain import synthetic_map, detour_map``.
"""

from __future__ import annotations

import logging
import math
import tomllib
from dataclasses import dataclass, fields
from importlib import resources

import numpy as np
from scipy.ndimage import gaussian_filter

from dualnav.terrain.terrain_map import GeodeticOrigin, TerrainError, TerrainMap

logger = logging.getLogger(__name__)

DETOUR_RECIPE_RESOURCE = "data/detour.toml"
"""Package-relative path of the detour map recipe."""

KERNEL_TRUNCATE = 4.0
"""Gaussian kernel truncation and grid padding, in kernel standard deviations."""


def _positive(value: float, label: str) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise TerrainError(f"synthetic terrain: {label} must be a positive finite number, got {value!r}")
    return value


def square_grid_axis(size_m: float, spacing_m: float) -> np.ndarray:
    """Grid axis ``0, Δ, 2Δ, ..., size`` in metres: ``(round(size/Δ) + 1,)``.

    ``size_m`` must be a whole number of spacings (to 1e-6 relative), so that the axis ends at ``size_m``.
    """
    size_m = _positive(size_m, "size_m")
    spacing_m = _positive(spacing_m, "spacing_m")
    cells = round(size_m / spacing_m)
    if cells < 3 or abs(cells * spacing_m - size_m) > 1e-6 * size_m:
        raise TerrainError(
            f"synthetic terrain: size_m={size_m:g} must be a whole multiple (>= 3) of spacing_m={spacing_m:g}"
        )
    return spacing_m * np.arange(cells + 1, dtype=float)


def gaussian_random_field(
    rng: np.random.Generator, shape: tuple[int, int], correlation_length_cells: float
) -> np.ndarray:
    """Standardised smooth Gaussian random field on a grid: ``(nr, nc)``, sample mean 0, sample std 1.

    White noise on a grid padded by ``KERNEL_TRUNCATE σ_k`` cells, filtered by a Gaussian kernel of std
    ``σ_k = ℓ/√2`` cells (covariance ``exp(-r²/(2ℓ²))``, ``ℓ`` = ``correlation_length_cells``), cropped.
    """
    kernel_std = _positive(correlation_length_cells, "correlation_length") / math.sqrt(2.0)
    pad = int(math.ceil(KERNEL_TRUNCATE * kernel_std)) + 1
    noise = rng.standard_normal((shape[0] + 2 * pad, shape[1] + 2 * pad))
    smooth = gaussian_filter(noise, kernel_std, mode="constant", truncate=KERNEL_TRUNCATE)
    field = smooth[pad : pad + shape[0], pad : pad + shape[1]]
    return (field - field.mean()) / field.std()


def smooth_step(t: np.ndarray) -> np.ndarray:
    """C^∞ step: 0 for ``t <= 0``, 1 for ``t >= 1``, ``f(t)/(f(t) + f(1-t))`` between, ``f(t) = exp(-1/t)``.

    Same shape as ``t``; every derivative is zero at ``t = 0`` and ``t = 1``.
    """
    t = np.clip(np.asarray(t, dtype=float), 0.0, 1.0)
    with np.errstate(divide="ignore"):
        rise = np.where(t > 0.0, np.exp(-1.0 / np.where(t > 0.0, t, 1.0)), 0.0)
        fall = np.where(t < 1.0, np.exp(-1.0 / np.where(t < 1.0, 1.0 - t, 1.0)), 0.0)
    return rise / (rise + fall)


def plateau_blend(east_m: np.ndarray, centre_m: float, half_width_m: float, transition_m: float) -> np.ndarray:
    """Relief weight across a north-south plateau band: 0 on ``|e - centre| <= half_width``, 1 beyond
    ``half_width + transition``, :func:`smooth_step` between. Same shape as ``east_m``."""
    return smooth_step((np.abs(np.asarray(east_m, dtype=float) - centre_m) - half_width_m) / transition_m)


def synthetic_map(
    rng: np.random.Generator,
    size_m: float = 8000.0,
    spacing_m: float = 25.0,
    mean_elevation_m: float = 300.0,
    relief_std_m: float = 40.0,
    correlation_length_m: float = 200.0,
    name: str = "synthetic",
) -> TerrainMap:
    """Square map ``north, east in [0, size_m]`` of smooth random relief around ``mean_elevation_m``.

    Elevation ``mean + relief_std · r`` with ``r`` a :func:`gaussian_random_field` of correlation length
    ``correlation_length_m``; deterministic for a given generator state. No geodetic origin.
    """
    axis = square_grid_axis(size_m, spacing_m)
    relief_std_m = float(relief_std_m)
    if not (math.isfinite(relief_std_m) and relief_std_m >= 0.0):
        raise TerrainError(f"synthetic terrain: relief_std_m must be >= 0, got {relief_std_m!r}")
    field = gaussian_random_field(rng, (axis.size, axis.size), correlation_length_m / spacing_m)
    return TerrainMap(axis, axis, float(mean_elevation_m) + relief_std_m * field, name=name)


@dataclass(frozen=True)
class DetourRecipe:
    """Parameters of the detour map (all lengths in metres); read from ``terrain/data/detour.toml``."""

    name: str
    seed: int
    size_m: float
    spacing_m: float
    plateau_elevation_m: float
    plateau_centre_east_m: float
    plateau_half_width_m: float
    transition_width_m: float
    relief_std_m: float
    correlation_length_m: float
    origin_lat_deg: float
    origin_lon_deg: float
    origin_alt_m: float

    @classmethod
    def from_mapping(cls, table: dict, source: str) -> DetourRecipe:
        """Build from a TOML table; unknown or missing keys raise :class:`TerrainError` naming ``source``."""
        names = [field.name for field in fields(cls)]
        unknown = sorted(set(table) - set(names))
        if unknown:
            raise TerrainError(f"{source}: unknown key(s) {', '.join(unknown)}")
        missing = [name for name in names if name not in table]
        if missing:
            raise TerrainError(f"{source}: missing key(s) {', '.join(missing)}")
        values = {}
        for field in fields(cls):
            value = table[field.name]
            if field.type == "str" and not isinstance(value, str):
                raise TerrainError(f"{source}: {field.name} must be a string, got {value!r}")
            if field.type == "int" and (isinstance(value, bool) or not isinstance(value, int)):
                raise TerrainError(f"{source}: {field.name} must be an integer, got {value!r}")
            if field.type == "float":
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise TerrainError(f"{source}: {field.name} must be a finite number, got {value!r}")
                value = float(value)
            values[field.name] = value
        for positive in ("size_m", "spacing_m", "plateau_half_width_m", "transition_width_m", "correlation_length_m"):
            if values[positive] <= 0.0:
                raise TerrainError(f"{source}: {positive} must be > 0, got {values[positive]!r}")
        return cls(**values)

    @property
    def origin(self) -> GeodeticOrigin:
        """Nominal geodetic point of the local origin."""
        return GeodeticOrigin(self.origin_lat_deg, self.origin_lon_deg, self.origin_alt_m)


def load_detour_recipe() -> DetourRecipe:
    """Read the packaged recipe ``terrain/data/detour.toml``."""
    resource = resources.files("dualnav.terrain").joinpath(DETOUR_RECIPE_RESOURCE)
    try:
        table = tomllib.loads(resource.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise TerrainError(f"{resource}: cannot read detour recipe ({err})") from None
    return DetourRecipe.from_mapping(table, str(resource))


def detour_map_from_recipe(recipe: DetourRecipe) -> TerrainMap:
    """The detour map ``h = h_p + w(|e - e_c|) σ r(n, e)`` (module docstring) for a recipe."""
    axis = square_grid_axis(recipe.size_m, recipe.spacing_m)
    rng = np.random.default_rng(recipe.seed)
    relief = recipe.relief_std_m * gaussian_random_field(
        rng, (axis.size, axis.size), recipe.correlation_length_m / recipe.spacing_m
    )
    blend = plateau_blend(axis, recipe.plateau_centre_east_m, recipe.plateau_half_width_m, recipe.transition_width_m)
    elevation = recipe.plateau_elevation_m + blend[None, :] * relief
    return TerrainMap(axis, axis, elevation, name=recipe.name, origin=recipe.origin)


def detour_map() -> TerrainMap:
    """The default mission's map (docs/maps.md), built from ``terrain/data/detour.toml``.

    8 km square on a 25 m grid (north, east in 0..8000 m); a flat plateau at exactly 300 m over
    ``|east - 4000| <= 1000`` for all north, a C^∞ transition 400 m wide, rough relief (std 40 m,
    correlation length 200 m, slopes about 0.2) beyond; origin ``GeodeticOrigin(45.0, 6.0, 0.0)``.
    """
    return detour_map_from_recipe(load_detour_recipe())
