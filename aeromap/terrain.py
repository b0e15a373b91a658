"""Terrain heights for orthorectification: a DEM brought once into the site CRS, or a level plane.

The heights live in memory at the DEM's own resolution (DEMs are coarse next to orthophotos:
a 0.5 m DEM has 600× fewer pixels than a 2 cm mosaic) and are interpolated bilinearly inside
the ortho kernels, so no window has to resample the DEM again.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
from numba import njit
from rasterio.enums import Resampling
from rasterio.warp import calculate_default_transform, reproject

from aeromap.errors import GeoError, InputError
from aeromap.rasters import Grid

#: Extent of a level plane around its centre, metres (far beyond any footprint).
PLANE_HALF_SIZE = 1e5


@dataclass(frozen=True)
class Terrain:
    """Heights (rows, cols) float32 on ``grid`` (NaN = unknown), in the site CRS."""

    heights: np.ndarray
    grid: Grid

    @classmethod
    def level(cls, crs, z: float, centre: tuple[float, float]) -> "Terrain":
        """A level plane of height ``z`` around ``centre`` (E, N)."""
        e, n = centre
        h = PLANE_HALF_SIZE
        grid = Grid.covering(crs, (e - h, n - h, e + h, n + h), h)
        return cls(np.full(grid.shape, z, np.float32), grid)

    @classmethod
    def from_dem(cls, path: str | Path, crs) -> "Terrain":
        """Read a DEM (any CRS, resolution) and reproject it once into ``crs`` at its resolution."""
        try:
            with rasterio.open(path) as src:
                if src.crs is None:
                    raise GeoError(f"{path}: the DEM has no CRS")
                transform, width, height = calculate_default_transform(
                    src.crs, crs, src.width, src.height, *src.bounds)
                res = max(abs(transform.a), abs(transform.e))
                w, s, e, n = rasterio.warp.transform_bounds(src.crs, crs, *src.bounds)
                grid = Grid.covering(crs, (w, s, e, n), res)
                heights = np.full(grid.shape, np.nan, np.float32)
                reproject(rasterio.band(src, 1), heights, dst_transform=grid.transform, dst_crs=grid.crs,
                          dst_nodata=np.nan, resampling=Resampling.bilinear)
        except rasterio.errors.RasterioIOError as exc:
            raise InputError(f"{path}: cannot read the DEM ({exc})") from exc
        if not np.isfinite(heights).any():
            raise InputError(f"{path}: the DEM holds no valid heights")
        return cls(heights, grid)

    @property
    def geo(self) -> np.ndarray:
        """``(left, top, res)`` for the kernels."""
        return np.array([self.grid.left, self.grid.top, self.grid.res])

    @property
    def z_range(self) -> tuple[float, float]:
        return float(np.nanmin(self.heights)), float(np.nanmax(self.heights))

    def sample(self, grid: Grid) -> np.ndarray:
        """Heights at the pixel centres of ``grid``: (rows, cols) float32, NaN where unknown."""
        e, n = grid.centres()
        out = np.empty(grid.shape, np.float32)
        sample_grid(self.heights, self.geo, e, n, out)
        return out


@njit(cache=True, inline="always")
def height_at(heights: np.ndarray, geo: np.ndarray, e: float, n: float) -> float:
    """Bilinear height at world ``(e, n)`` from a grid with ``geo`` = (left, top, res); NaN outside."""
    rows, cols = heights.shape
    fc = (e - geo[0]) / geo[2] - 0.5
    fr = (geo[1] - n) / geo[2] - 0.5
    if fr < -0.5 or fc < -0.5 or fr > rows - 0.5 or fc > cols - 0.5:
        return np.nan
    fr = min(max(fr, 0.0), rows - 1.0)
    fc = min(max(fc, 0.0), cols - 1.0)
    r, c = min(int(fr), rows - 2), min(int(fc), cols - 2)
    if rows == 1 or cols == 1:
        return heights[int(fr), int(fc)]
    a, b = fr - r, fc - c
    return ((1 - a) * ((1 - b) * heights[r, c] + b * heights[r, c + 1])
            + a * ((1 - b) * heights[r + 1, c] + b * heights[r + 1, c + 1]))


@njit(cache=True)
def sample_grid(heights, geo, e, n, out) -> None:
    for r in range(n.shape[0]):
        for c in range(e.shape[0]):
            out[r, c] = height_at(heights, geo, e[c], n[r])
