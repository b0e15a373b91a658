"""How far a map lies from a reference: block-wise sub-pixel offsets by phase correlation.

Both rasters are resampled onto one grid over their common area and compared block by block
(``cv2.phaseCorrelate`` on the grey levels, Hann-windowed), so memory stays bounded.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import rasterio
import rasterio.warp
from rasterio.enums import Resampling
from rasterio.vrt import WarpedVRT
from rasterio.windows import Window

from aeromap.errors import GeoError
from aeromap.frame import ground_points
from aeromap.rasters import Grid


@dataclass(frozen=True)
class Offsets:
    """Offsets (metres, E and N) of the map from the reference, one row per textured block."""

    centres: np.ndarray   # (N, 2) block centres, E and N
    shifts: np.ndarray    # (N, 2) map − reference, E and N, metres
    blocks_tried: int

    @property
    def rmse_m(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.shifts**2, axis=1)))) if len(self.shifts) else np.nan

    @property
    def median_m(self) -> tuple[float, float]:
        return tuple(float(v) for v in np.median(self.shifts, axis=0)) if len(self.shifts) else (np.nan,) * 2

    @property
    def relative_rmse_m(self) -> float:
        """RMSE once the best-fitting 2-D similarity (shift, rotation, scale) of the shifts is
        removed: the map's own distortions, without the placement error of its datum."""
        if len(self.shifts) < 3:
            return np.nan
        x, y = (self.centres - self.centres.mean(axis=0)).T
        one, zero = np.ones_like(x), np.zeros_like(x)
        design = np.vstack([np.column_stack([one, zero, x, -y]), np.column_stack([zero, one, y, x])])
        observed = np.concatenate([self.shifts[:, 0], self.shifts[:, 1]])
        residual = observed - design @ np.linalg.lstsq(design, observed, rcond=None)[0]
        return float(np.sqrt(2 * np.mean(residual ** 2)))

    def to_dict(self) -> dict:
        return {"rmse_m": self.rmse_m, "relative_rmse_m": self.relative_rmse_m, "median_shift_m": self.median_m,
                "blocks": len(self.shifts), "blocks_tried": self.blocks_tried}


def _grey(vrt: WarpedVRT, window: Window) -> tuple[np.ndarray, np.ndarray]:
    """Grey levels (float32) and validity of a window of an RGB(A) or grey raster."""
    data = vrt.read(window=window, masked=True)
    bands = data[:3] if data.shape[0] >= 3 else data[:1]
    valid = ~np.ma.getmaskarray(bands).any(axis=0)
    if vrt.count == 4:
        valid &= vrt.read(4, window=window) > 0
    return np.asarray(bands.filled(0), np.float32).mean(axis=0), valid


def measure_offsets(map_path, reference_path, res: float | None = None, block: int = 256,
                    min_response: float = 0.15, select: Callable[[Grid], bool] | None = None) -> Offsets:
    """Offsets of ``map_path`` from ``reference_path`` on blocks of ``block`` pixels at ``res``.

    Blocks need full coverage in both rasters, texture, a clear correlation peak and, if
    ``select`` is given, ``select(block's grid)`` true (e.g. bare ground only).
    """
    with rasterio.open(map_path) as m, rasterio.open(reference_path) as ref:
        if m.crs is None or ref.crs is None:
            raise GeoError(f"{map_path} and {reference_path} must both be georeferenced")
        mb = rasterio.warp.transform_bounds(m.crs, ref.crs, *m.bounds) if m.crs != ref.crs else m.bounds
        w, s = max(mb[0], ref.bounds.left), max(mb[1], ref.bounds.bottom)
        e, n = min(mb[2], ref.bounds.right), min(mb[3], ref.bounds.top)
        if w >= e or s >= n:
            raise GeoError(f"{map_path} does not overlap {reference_path}")
        grid = Grid.covering(ref.crs, (w, s, e, n), res or abs(m.res[0]))
        opts = dict(crs=grid.crs, transform=grid.transform, width=grid.shape[1], height=grid.shape[0],
                    resampling=Resampling.bilinear)
        with WarpedVRT(m, **opts) as vm, WarpedVRT(ref, **opts) as vr:
            return _correlate_blocks(vm, vr, grid, block, min_response, select)


def _correlate_blocks(vm, vr, grid: Grid, block: int, min_response: float,
                      select: Callable[[Grid], bool] | None) -> Offsets:
    hann = cv2.createHanningWindow((block, block), cv2.CV_32F)
    centres, shifts, tried = [], [], 0
    for window in grid.windows(block):
        if window.width < block or window.height < block:
            continue
        if select is not None and not select(grid.window_grid(window)):
            continue
        a, va = _grey(vm, window)
        b, vb = _grey(vr, window)
        if not (va.all() and vb.all()) or a.std() < 2 or b.std() < 2:
            continue
        tried += 1
        (dx, dy), response = cv2.phaseCorrelate(b, a, hann)
        if response < min_response:
            continue
        sub = grid.window_grid(window)
        centres.append((sub.left + block * grid.res / 2, sub.top - block * grid.res / 2))
        shifts.append((dx * grid.res, -dy * grid.res))
    return Offsets(np.reshape(centres, (-1, 2)), np.reshape(shifts, (-1, 2)), tried)


def ground_displacement(camera, pose, true_pose, z: float, fraction: float = 0.5, n: int = 5) -> float:
    """RMS horizontal distance (m) between where ``pose`` and ``true_pose`` put the ground seen
    through an ``n`` × ``n`` grid of pixels over the central ``fraction`` of the photo,
    on the plane of height ``z``: the map error that a pose error alone causes."""
    u = (np.linspace(-fraction, fraction, n) / 2 + 0.5) * (camera.width - 1)
    v = (np.linspace(-fraction, fraction, n) / 2 + 0.5) * (camera.height - 1)
    ji = np.array(np.meshgrid(u, v)).reshape(2, -1)
    truth = ground_points(camera, true_pose, ji, z)
    placed = ground_points(camera, pose, ji, z)
    return float(np.sqrt(np.mean(np.sum((placed[:2] - truth[:2]) ** 2, axis=0))))


def _heights_on(path, grid: Grid, resampling: Resampling = Resampling.nearest) -> np.ma.MaskedArray:
    """A height raster read onto ``grid``: (rows, cols), masked where unknown."""
    with rasterio.open(path) as src, WarpedVRT(src, crs=grid.crs, transform=grid.transform, width=grid.shape[1],
                                               height=grid.shape[0], resampling=resampling) as vrt:
        return vrt.read(1, masked=True)


def bare_ground(dsm_path, dtm_path, tolerance: float = 0.1) -> Callable[[Grid], bool]:
    """A ``select`` for :func:`measure_offsets`: blocks where the DSM stays within ``tolerance``
    metres of the DTM (no roofs, trees or their leaning walls)."""
    def select(block: Grid) -> bool:
        heights = [_heights_on(path, block, Resampling.max) for path in (dsm_path, dtm_path)]
        return bool(np.ma.max(np.abs(heights[0] - heights[1])) <= tolerance)
    return select
