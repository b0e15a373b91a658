"""Per-photo orthorectification and the nearest-to-nadir mosaic over a terrain grid.

For every output pixel centre (E, N, z) on a :class:`~aeromap.rasters.Grid` window, the kernels
of :mod:`aeromap.frame` project the world point into each photo (distortion applied) and score it
by the tangent of its off-nadir angle; ``cv2.remap`` samples the photo bilinearly. Each output
pixel is taken from the photo with the lowest score, feathered over a short distance across seams.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import rasterio
from rasterio.windows import Window

from aeromap.errors import InputError, PhotoError
from aeromap.files import atomic_path
from aeromap.frame import Frame, PhotoCache, project_grid, reduction_for, seen_bounds, seen_frames
from aeromap.rasters import GDAL_CACHE_MB, CogWriter, Grid, open_rgba
from aeromap.steps import StepTimes
from aeromap.terrain import Terrain


def mosaic_window(frames: list[Frame], boxes: list[tuple], sub: Grid, terrain: Terrain,
                  cache: PhotoCache, feather_tan: float) -> np.ndarray | None:
    """Mosaic one output window: (4, rows, cols) uint8 RGBA, or None where no photo sees it.

    ``boxes`` are the frames' :func:`seen_bounds`. Each photo is projected only over the part of
    the window it sees.
    """
    best = np.full(sub.shape, np.inf, np.float32)
    candidates = []
    for frame, box in zip(frames, boxes):
        part = sub.slices(box)
        if part is None:
            continue
        cam = frame.camera.scaled(1 / cache.reduction)
        map_x, map_y, score = project_grid(frame, sub.part(*part), terrain, cam)
        if np.isfinite(score).any() and cache.get(frame) is not None:
            candidates.append((frame, part, map_x, map_y, score))
            np.minimum(best[part], score, out=best[part])
    if not candidates:
        return None
    acc = np.zeros(sub.shape + (3,), np.float32)
    total = np.zeros(sub.shape, np.float32)
    for frame, part, map_x, map_y, score in candidates:
        with np.errstate(invalid="ignore"):
            weight = np.clip(1.0 - (score - best[part]) / feather_tan, 0.0, 1.0)
        weight[~np.isfinite(score)] = 0.0
        if not weight.any():
            continue
        sampled = cv2.remap(cache.get(frame), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        acc[part] += sampled * weight[..., None]
        total[part] += weight
    out = np.zeros((4,) + sub.shape, np.uint8)
    valid = total > 0
    rgb = acc / np.maximum(total, 1e-6)[..., None] + 0.5
    out[:3] = np.moveaxis(np.where(valid[..., None], rgb, 0), 2, 0).astype(np.uint8)
    out[3] = np.where(valid, 255, 0)
    return out


def orthomosaic(frames: list[Frame], grid: Grid, terrain: Terrain, path, *, gsd: float,
                feather_px: float = 12.0, block: int = 1024,
                progress: Callable[[int, int], None] | None = None, cache_mb: float = 1500.0) -> dict:
    """Write the nearest-to-nadir mosaic of ``frames`` on ``grid`` as an RGBA COG at ``path``.

    Memory is bounded by the window size and the photo cache, not by the mosaic size.
    Returns counts for the report.
    """
    cache = PhotoCache(reduction_for(grid.res, gsd), cache_mb)
    frames, boxes, unseen = seen_frames(frames, terrain)
    mean_height = float(np.median([f.pose.C[2] for f in frames])) - terrain.z_range[0]
    feather_tan = 2 * feather_px * grid.res / max(mean_height, 1.0)
    windows = list(grid.windows(block))

    def mosaics():
        for i, window in enumerate(windows):
            yield mosaic_window(frames, boxes, grid.window_grid(window), terrain, cache, feather_tan)
            if progress:
                progress(i + 1, len(windows))

    filled = write_windows(path, grid, windows, mosaics())
    return mosaic_report(grid, len(windows), filled, cache.reduction, cache.failed, unseen)


def write_windows(path, grid: Grid, windows: list[Window], rgbas: Iterable[np.ndarray | None],
                  steps: StepTimes | None = None) -> int:
    """Write each (4, rows, cols) uint8 RGBA of ``rgbas`` (None: nothing there) into its window of
    an RGBA COG at ``path``; returns how many pixels have data. ``steps`` gets the seconds of
    publishing the COG (``cog``: compression and overviews, after the last window)."""
    filled = 0
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB), CogWriter(path, grid) as writer:
        for window, rgba in zip(windows, rgbas):
            if rgba is not None:
                filled += int(np.count_nonzero(rgba[3]))
                writer.write(window, rgba)
    if steps is not None:
        steps.add({"cog": writer.publish_seconds})
    return filled


def mosaic_report(grid: Grid, windows: int, filled: int, reduction: int, failed: dict[str, str],
                  unseen: list[str]) -> dict:
    """The report of a mosaic: its size, what was filled, the decode reduction and the photos
    that could not be used (``failed``: {name: reason}; ``unseen``: names that see no terrain)."""
    unusable = {**failed, **dict.fromkeys(unseen, "sees none of the terrain")}
    return {"windows": windows, "pixels": int(grid.shape[0] * grid.shape[1]), "pixels_filled": filled,
            "decode_reduction": reduction, "unusable": [{"image": k, "reason": v} for k, v in unusable.items()]}


def ortho_photo(frame: Frame, terrain: Terrain, res: float, path, block: int = 2048,
                compress: str = "deflate", image: np.ndarray | None = None) -> dict:
    """Orthorectify one photo onto its own north-up grid at ``res``: an RGBA GeoTIFF at ``path``.

    The grid covers the photo's footprint where the terrain is known; it is processed window by
    window (windows the photo does not see are left unwritten), so memory is the photo plus one
    window. ``image``: the photo's pixels if already decoded (RGB, as stored).
    """
    bounds = seen_bounds(frame, terrain)
    if bounds is None:
        raise InputError(f"{frame.name}: the photo does not see the terrain")
    grid = Grid.covering(terrain.grid.crs, bounds, res)
    image = PhotoCache().get(frame) if image is None else image
    if image is None:
        raise PhotoError(f"{frame.name}: cannot decode the image")
    filled = 0
    with atomic_path(path) as tmp, open_rgba(tmp, grid, compress) as dst:
        for window in grid.windows(block):
            map_x, map_y, score = project_grid(frame, grid.window_grid(window), terrain)
            seen = np.isfinite(score)
            if not seen.any():
                continue
            rgba = np.empty((4,) + seen.shape, np.uint8)
            sampled = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            rgba[:3] = np.moveaxis(sampled, 2, 0)
            rgba[3] = seen * np.uint8(255)
            filled += int(np.count_nonzero(seen))
            dst.write(rgba, window=window)
    return {"pixels": grid.shape[0] * grid.shape[1], "pixels_filled": filled, "shape": grid.shape}


def ortho_photos(frames: list[Frame], terrain: Terrain, res: float, folder, compress: str = "deflate",
                 progress: Callable[[int, int], None] | None = None) -> dict[str, dict]:
    """Orthorectify each photo into ``folder/<stem>.tif``, decoding the next photo while the
    current one is projected and written. Returns each photo's :func:`ortho_photo` counts, or
    ``{"error": reason}`` for a photo that cannot be used."""
    folder = Path(folder)
    results: dict[str, dict] = {}
    cache = PhotoCache(budget_mb=0)          # keeps only the photo being decoded last
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(cache.get, frames[0]) if frames else None
        for i, frame in enumerate(frames):
            image = pending.result()
            pending = pool.submit(cache.get, frames[i + 1]) if i + 1 < len(frames) else None
            try:
                if image is None:
                    raise PhotoError(f"{frame.name}: {cache.failed[frame.name]}")
                results[frame.name] = ortho_photo(frame, terrain, res, folder / f"{Path(frame.name).stem}.tif",
                                                  compress=compress, image=image)
            except InputError as exc:
                results[frame.name] = {"error": str(exc)}
            if progress:
                progress(i + 1, len(frames))
    return results
