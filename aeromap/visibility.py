"""Which ground points a camera sees over a DSM: ray walks through a max-height pyramid.

For an output pixel at (E, N) on the DSM's surface, the ray to the camera centre is walked
across the DSM, horizontally from the pixel towards the camera; the point is hidden (a blind
spot of that photo) where the surface rises above the ray. Along the walk the ray only climbs,
so a cell of the pyramid whose highest surface lies below the ray where the walk enters it can
be crossed in one step (Wimmer's "local maximum heights", done hierarchically): the walk climbs
to coarser levels while it can skip and goes down to the DSM itself where it cannot. It starts
one DSM cell away from the point (its own surface does not hide it) and ends where the ray rises
above the DSM's highest point, leaves the DSM, or reaches the camera.

The pyramid's finest level holds, per DSM cell, the highest of the heights the bilinear surface
takes over it (the cell and its neighbours), so that skipping never misses a bilinear peak.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit, prange

from aeromap.frame import Frame, project_grid, seen_bounds
from aeromap.rasters import Grid
from aeromap.terrain import Terrain, height_at

#: A surface this much above the ray (m) hides the point (below it: interpolation noise).
TOLERANCE_M = 0.05


@dataclass(frozen=True)
class HeightPyramid:
    """Max-height levels of a DSM, packed for the kernels: level k has cells of 2^k × 2^k DSM
    cells; ``data`` holds them one after the other, ``offsets`` / ``shapes`` say where."""

    data: np.ndarray        # float32, all levels flattened (row-major)
    offsets: np.ndarray     # (levels,) int64
    shapes: np.ndarray      # (levels, 2) int64 rows, cols
    top: float              # the DSM's highest height

    @classmethod
    def of(cls, heights: np.ndarray) -> HeightPyramid:
        """The pyramid of a (rows, cols) height grid; NaN (unknown) counts as no obstacle."""
        level = np.where(np.isfinite(heights), heights, -np.inf).astype(np.float32)
        level = cv2.dilate(level, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
        levels = [level]
        while max(level.shape) > 1:
            rows, cols = -(-level.shape[0] // 2), -(-level.shape[1] // 2)
            padded = np.full((2 * rows, 2 * cols), -np.inf, np.float32)
            padded[: level.shape[0], : level.shape[1]] = level
            level = padded.reshape(rows, 2, cols, 2).max(axis=(1, 3))
            levels.append(level)
        offsets = np.cumsum([0] + [lv.size for lv in levels[:-1]]).astype(np.int64)
        shapes = np.array([lv.shape for lv in levels], np.int64)
        return cls(np.concatenate([lv.ravel() for lv in levels]), offsets, shapes, float(levels[-1][0, 0]))


@njit(cache=True)
def _hidden(e: float, n: float, h: float, C: np.ndarray, heights: np.ndarray, geo: np.ndarray,
            data: np.ndarray, offsets: np.ndarray, shapes: np.ndarray, top: float) -> bool:
    """Whether the surface hides the point (e, n, h) from the camera centre ``C``."""
    dx, dy, dz = C[0] - e, C[1] - n, C[2] - h
    run = np.hypot(dx, dy)
    left, north, res = geo[0], geo[1], geo[2]
    if run < 1e-6 or dz <= 0.0:
        return False
    ux, uy, rise = dx / run, dy / run, dz / run          # per metre walked horizontally
    end = min(run, (top - h) / rise)                      # beyond, the ray is above everything
    s = res
    level = 0
    last = shapes.shape[0] - 1
    while s < end:
        fc = (e + ux * s - left) / res
        fr = (north - (n + uy * s)) / res
        if fc < 0.0 or fr < 0.0 or fc >= shapes[0, 1] or fr >= shapes[0, 0]:
            return False                                  # off the DSM: nothing to hide it
        z = h + rise * s
        r, c = int(fr) >> level, int(fc) >> level
        if data[offsets[level] + r * shapes[level, 1] + c] < z:      # the whole cell is below
            size = 1 << level
            to_c = ((c + 1) * size - fc) / (ux / res) if ux > 0 else ((c * size - fc) / (ux / res) if ux < 0 else np.inf)
            to_r = ((r + 1) * size - fr) / (-uy / res) if uy < 0 else ((r * size - fr) / (-uy / res) if uy > 0 else np.inf)
            s += min(to_c, to_r) + 1e-4 * res
            if level < last:
                level += 1
        elif level > 0:
            level -= 1
        else:
            if height_at(heights, geo, e + ux * s, n + uy * s) > z + TOLERANCE_M:
                return True
            s += 0.5 * res
    return False


@njit(cache=True, inline="always")
def _hidden_at(affine, r, c, C, heights, geo, data, offsets, shapes, top) -> bool:
    e = affine[0] + c * affine[1] + r * affine[2]
    n = affine[3] + c * affine[4] + r * affine[5]
    h = height_at(heights, geo, e, n)
    return np.isfinite(h) and _hidden(e, n, h, C, heights, geo, data, offsets, shapes, top)


@njit(parallel=True, cache=True)
def _hidden_grid(affine: np.ndarray, step: int, C: np.ndarray, heights: np.ndarray, geo: np.ndarray,
                 data: np.ndarray, offsets: np.ndarray, shapes: np.ndarray, top: float, out: np.ndarray) -> None:
    """``out`` (rows, cols): walks on a lattice every ``step`` pixels first; a lattice cell whose
    four corners agree takes their answer, the others are walked pixel by pixel."""
    rows, cols = out.shape
    lr, lc = (rows - 1) // step + 2, (cols - 1) // step + 2
    lattice = np.empty((lr, lc), np.bool_)
    for i in prange(lr):
        for j in range(lc):
            lattice[i, j] = _hidden_at(affine, i * step, j * step, C, heights, geo, data, offsets, shapes, top)
    for i in prange(lr - 1):
        for j in range(lc - 1):
            corners = lattice[i, j] + lattice[i + 1, j] + lattice[i, j + 1] + lattice[i + 1, j + 1]
            for r in range(i * step, min((i + 1) * step, rows)):
                for c in range(j * step, min((j + 1) * step, cols)):
                    if corners == 0 or corners == 4:
                        out[r, c] = corners == 4
                    else:
                        out[r, c] = _hidden_at(affine, r, c, C, heights, geo, data, offsets, shapes, top)


def hidden(grid: Grid, camera_centre: np.ndarray, dsm: np.ndarray, dsm_grid: Grid,
           pyramid: HeightPyramid | None = None, lattice: bool = True) -> np.ndarray:
    """(rows, cols) bool over ``grid``'s pixel centres: True where the DSM (heights on
    ``dsm_grid``, same CRS) hides the surface point from the camera centre (E, N, z).

    Rays are walked on a lattice every half DSM cell first (no blind spot is narrower than the
    DSM can draw), and pixel by pixel only where the lattice's corners disagree (``lattice``
    False: every pixel walked)."""
    pyramid = pyramid or HeightPyramid.of(dsm)
    affine = np.array([grid.left + grid.res / 2, grid.res, 0.0, grid.top - grid.res / 2, 0.0, -grid.res])
    geo = np.array([dsm_grid.left, dsm_grid.top, dsm_grid.res])
    out = np.zeros(grid.shape, np.bool_)
    step = max(1, int(0.5 * dsm_grid.res / grid.res)) if lattice else 1
    _hidden_grid(affine, step, np.asarray(camera_centre, float), np.ascontiguousarray(dsm, np.float32), geo,
                 pyramid.data, pyramid.offsets, pyramid.shapes, pyramid.top, out)
    return out


def blind_spot_counts(frames: list[Frame], grid: Grid, dsm: Terrain) -> tuple[np.ndarray, np.ndarray]:
    """Over ``grid`` (the DSM's CRS): how many photos' views cover each pixel, and in how many
    of those the DSM hides the surface there; two (rows, cols) uint8. A pixel is occluded
    where the second is positive and seen by no photo where both are equal and positive."""
    covering, hiding = np.zeros(grid.shape, np.uint8), np.zeros(grid.shape, np.uint8)
    pyramid = HeightPyramid.of(dsm.heights)
    for frame in frames:
        box = seen_bounds(frame, dsm)
        part = grid.slices(box) if box is not None else None
        if part is None:
            continue
        sub = grid.part(*part)
        _, _, score = project_grid(frame, sub, dsm)
        covered = np.isfinite(score)
        covering[part] += covered
        hiding[part] += covered & hidden(sub, frame.pose.C, dsm.heights, dsm.grid, pyramid)
    return covering, hiding
