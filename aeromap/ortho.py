"""Per-image backward projection over a terrain grid, and the nearest-to-nadir mosaic.

For every output pixel centre (E, N, z) on a :class:`~aeromap.rasters.Grid` window, a numba
kernel projects the world point into each photo (distortion applied) and scores it by the
tangent of its off-nadir angle; ``cv2.remap`` samples the photo bilinearly. Each output pixel is
taken from the photo with the lowest score, feathered over a short distance across seams.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numba import njit, prange

from aeromap.camera import Camera, Pose, distort
from aeromap.errors import PhotoError
from aeromap.rasters import CogWriter, Grid, atomic_path, open_rgba

log = logging.getLogger(__name__)

#: Rays more than this far off nadir are not mapped (oblique photos' horizons).
MAX_OFF_NADIR_TAN = 1.5


@dataclass(frozen=True)
class Frame:
    """A photo ready for orthorectification: file, camera (pixels as stored) and pose."""

    name: str
    path: Path
    camera: Camera
    pose: Pose


@njit(parallel=True, cache=True)
def backproject(model: int, k: np.ndarray, d: np.ndarray, R_cw: np.ndarray, C: np.ndarray,
                e: np.ndarray, n: np.ndarray, z: np.ndarray, size: np.ndarray,
                map_x: np.ndarray, map_y: np.ndarray, score: np.ndarray) -> None:
    """Project grid points into one photo.

    ``e`` (cols,), ``n`` (rows,) world pixel centres; ``z`` (rows, cols) heights (NaN = none);
    ``k`` = (fx, fy, cx, cy); ``size`` = (width, height). Writes ``map_x``, ``map_y`` (rows, cols)
    float32 photo pixel coordinates and ``score`` = tan(off-nadir angle), ``inf`` where the photo
    does not see the point.
    """
    rows, cols = z.shape
    for r in prange(rows):
        for c in range(cols):
            dx, dy, dz = e[c] - C[0], n[r] - C[1], z[r, c] - C[2]
            xc = R_cw[0, 0] * dx + R_cw[0, 1] * dy + R_cw[0, 2] * dz
            yc = R_cw[1, 0] * dx + R_cw[1, 1] * dy + R_cw[1, 2] * dz
            zc = R_cw[2, 0] * dx + R_cw[2, 1] * dy + R_cw[2, 2] * dz
            s = np.inf
            u = -1.0
            v = -1.0
            if zc > 0.0 and dz < 0.0:
                xd, yd = distort(model, d, xc / zc, yc / zc)
                u = k[0] * xd + k[2]
                v = k[1] * yd + k[3]
                tan = np.sqrt(dx * dx + dy * dy) / -dz
                if 0.0 <= u <= size[0] - 1.0 and 0.0 <= v <= size[1] - 1.0 and tan < MAX_OFF_NADIR_TAN:
                    s = tan
            map_x[r, c] = u
            map_y[r, c] = v
            score[r, c] = s


def project_grid(frame: Frame, e: np.ndarray, n: np.ndarray, z: np.ndarray,
                 camera: Camera | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(map_x, map_y, score)`` of grid points in ``frame`` (see :func:`backproject`)."""
    cam = camera or frame.camera
    shape = z.shape
    map_x, map_y = np.empty(shape, np.float32), np.empty(shape, np.float32)
    score = np.empty(shape, np.float32)
    backproject(cam.model_code, np.array([cam.fx, cam.fy, cam.cx, cam.cy]), cam.dist_coeffs,
                np.ascontiguousarray(frame.pose.R_wc.T), np.asarray(frame.pose.C, float),
                e, n, np.ascontiguousarray(z, dtype=np.float32),
                np.array([cam.width, cam.height], float), map_x, map_y, score)
    return map_x, map_y, score


def ground_points(camera: Camera, pose: Pose, ji: np.ndarray, z: float) -> np.ndarray:
    """Where the rays through pixels ``ji`` (2, N) meet the plane of height ``z``: world (3, N).

    Rays that miss the plane, or meet it farther off nadir than ``MAX_OFF_NADIR_TAN``, are
    clipped to that angle so that footprints of oblique photos stay finite.
    """
    d = pose.R_wc @ camera.rays(ji)
    height = pose.C[2] - z
    horizontal = np.hypot(d[0], d[1])
    down = np.maximum(-d[2], horizontal / MAX_OFF_NADIR_TAN)
    t = height / np.maximum(down, 1e-9)
    return np.vstack([pose.C[0] + t * d[0], pose.C[1] + t * d[1], np.full(d.shape[1], z)])


def footprint(frame: Frame, z_min: float, z_max: float) -> tuple[float, float, float, float]:
    """Bounds (w, s, e, n) of the ground the photo sees between heights ``z_min`` and ``z_max``."""
    cam = frame.camera
    t = np.linspace(0, 1, 9)
    w, h = cam.width - 1.0, cam.height - 1.0
    border = np.hstack([[t * w, 0 * t], [t * w, 0 * t + h], [0 * t, t * h], [0 * t + w, t * h]])
    pts = np.hstack([ground_points(cam, frame.pose, border, z) for z in (z_min, z_max)])
    return float(pts[0].min()), float(pts[1].min()), float(pts[0].max()), float(pts[1].max())


class PhotoCache:
    """Decoded photos (RGB uint8, possibly reduced by 2/4/8), least recently used first out.

    ``budget_mb`` bounds the memory they take whatever the number of photos.
    """

    def __init__(self, reduction: int = 1, budget_mb: float = 1500.0):
        self.reduction = reduction
        self.budget = budget_mb * 1e6
        self._items: OrderedDict[str, np.ndarray] = OrderedDict()
        self.failed: dict[str, str] = {}

    def get(self, frame: Frame) -> np.ndarray | None:
        """The photo's pixels, or None (and an entry in ``failed``) if it cannot be decoded."""
        if frame.name in self._items:
            self._items.move_to_end(frame.name)
            return self._items[frame.name]
        if frame.name in self.failed:
            return None
        flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}[self.reduction]
        image = cv2.imread(str(frame.path), flags | cv2.IMREAD_IGNORE_ORIENTATION)
        expected = frame.camera.scaled(1 / self.reduction)
        if image is None or abs(image.shape[1] - expected.width) > 1:
            self.failed[frame.name] = "cannot decode the image" if image is None else (
                f"decoded size {image.shape[1]}x{image.shape[0]} differs from its tags")
            log.warning("%s: %s", frame.name, self.failed[frame.name])
            return None
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        self._items[frame.name] = image
        while sum(i.nbytes for i in self._items.values()) > self.budget and len(self._items) > 1:
            self._items.popitem(last=False)
        return image


def reduction_for(res: float, gsd: float) -> int:
    """The JPEG decode reduction (1, 2, 4 or 8) that keeps the photos at least as fine as ``res``."""
    factor = 1
    while factor < 8 and gsd * factor * 2 <= res * 1.01:
        factor *= 2
    return factor


def _overlap(sub: Grid, box) -> tuple[slice, slice] | None:
    """Row and column slices of the window ``sub`` inside the bounds ``box`` (w, s, e, n)."""
    w, s, e, n = sub.bounds
    c0, c1 = int(max(0, (box[0] - w) // sub.res)), int(min(sub.shape[1], np.ceil((box[2] - w) / sub.res)))
    r0, r1 = int(max(0, (n - box[3]) // sub.res)), int(min(sub.shape[0], np.ceil((n - box[1]) / sub.res)))
    return (slice(r0, r1), slice(c0, c1)) if r1 > r0 and c1 > c0 else None


def mosaic_window(frames: list[Frame], boxes: np.ndarray, sub: Grid, z: np.ndarray,
                  cache: PhotoCache, feather_tan: float) -> np.ndarray:
    """Mosaic one output window: (4, rows, cols) uint8 RGBA.

    ``boxes`` (len(frames), 4) are the frames' footprint bounds; ``z`` (rows, cols) heights.
    Each photo is projected only over the part of the window its footprint covers.
    """
    e, n = sub.centres()
    best = np.full(sub.shape, np.inf, np.float32)
    candidates = []
    for frame, box in zip(frames, boxes):
        part = _overlap(sub, box)
        if part is None:
            continue
        rows, cols = part
        cam = frame.camera.scaled(1 / cache.reduction)
        map_x, map_y, score = project_grid(frame, e[cols], n[rows], z[part], cam)
        if np.isfinite(score).any() and cache.get(frame) is not None:
            candidates.append((frame, part, map_x, map_y, score))
            np.minimum(best[part], score, out=best[part])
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


def orthomosaic(frames: list[Frame], grid: Grid, heights: Callable[[Grid], np.ndarray], path,
                gsd: float, feather_px: float = 12.0, block: int = 1024,
                progress: Callable[[int, int], None] | None = None,
                cache_mb: float = 1500.0) -> dict:
    """Write the nearest-to-nadir mosaic of ``frames`` on ``grid`` as an RGBA COG at ``path``.

    ``heights(sub_grid)`` returns the terrain (rows, cols) of a window. Memory is bounded by the
    window size and the photo cache, not by the mosaic size. Returns counts for the report.
    """
    cache = PhotoCache(reduction_for(grid.res, gsd), cache_mb)
    z_probe = heights(grid_at(grid, 64))
    z_min, z_max = float(np.nanmin(z_probe)), float(np.nanmax(z_probe))
    boxes = np.array([footprint(f, z_min - 5, z_max + 5) for f in frames])
    mean_height = float(np.median([f.pose.C[2] for f in frames])) - z_min
    feather_tan = 2 * feather_px * grid.res / max(mean_height, 1.0)
    windows = list(grid.windows(block))
    filled = 0
    with CogWriter(path, grid) as writer:
        for i, window in enumerate(windows):
            sub = grid.window_grid(window)
            z = heights(sub)
            rgba = mosaic_window(frames, boxes, sub, z, cache, feather_tan)
            filled += int(np.count_nonzero(rgba[3]))
            writer.write(window, rgba)
            if progress:
                progress(i + 1, len(windows))
    return {"windows": len(windows), "pixels": int(grid.shape[0] * grid.shape[1]),
            "pixels_filled": filled, "decode_reduction": cache.reduction,
            "undecodable": [{"image": k, "reason": v} for k, v in cache.failed.items()]}


def grid_at(grid: Grid, size: int) -> Grid:
    """A coarse grid of about ``size`` × ``size`` pixels over the same bounds."""
    res = max(grid.shape) * grid.res / size
    return Grid.covering(grid.crs, grid.bounds, res)


def ortho_photo(frame: Frame, grid_crs, heights: Callable[[Grid], np.ndarray],
                z_range: tuple[float, float], res: float, path, block: int = 1024,
                compress: str = "deflate") -> dict:
    """Orthorectify one photo onto its own north-up grid at ``res``: an RGBA GeoTIFF at ``path``.

    The grid covers the footprint over the terrain heights ``z_range`` (min, max); it is
    processed window by window, so memory is the photo plus one window.
    """
    grid = Grid.covering(grid_crs, footprint(frame, *z_range), res)
    image = PhotoCache().get(frame)
    if image is None:
        raise PhotoError(f"{frame.name}: cannot decode the image")
    with atomic_path(path) as tmp, open_rgba(tmp, grid, compress) as dst:
        for window in grid.windows(block):
            sub = grid.window_grid(window)
            e, n = sub.centres()
            map_x, map_y, score = project_grid(frame, e, n, heights(sub))
            rgba = np.empty((4,) + sub.shape, np.uint8)
            sampled = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            rgba[:3] = np.moveaxis(sampled, 2, 0)
            rgba[3] = np.where(np.isfinite(score), 255, 0)
            dst.write(rgba, window=window)
    return {"pixels": grid.shape[0] * grid.shape[1], "shape": grid.shape}
