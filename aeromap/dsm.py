"""A digital surface model from posed photos: semi-global matching of neighbouring pairs.

Each pair of neighbouring photos (large footprint overlap, baseline / height in a usable range) is
rectified onto one common orientation whose x axis runs along the baseline, so the second photo is
always to the right of the first and disparities are positive, whatever the flight direction
(along-track pairs, whose baseline runs down the photos, are simply turned a quarter). It is
matched with ``cv2.StereoSGBM`` both ways (left-right check) over all the disparities the surface
may have, and what that leaves unmatched again over a narrow band around the largest disparity
matched nearby (:func:`match_near`: roofs with little or repeating texture, seen near the edge of
a photo as tall roofs are, otherwise take a false period of their pattern or none). It is then
triangulated with ``Q`` and reduced, in its own task, to per-cell medians on the DSM grid; those
are kept on disk by tile of the grid as they arrive (:class:`SpilledCells`), so memory holds one
tile's, not every pair's. The DSM is the median over pairs of those, tile by tile; small holes
are interpolated (as heights above the terrain) and the rest take the terrain. Each photo is
paired in two baseline directions with its best neighbour on either side: the top of a tall
object near a photo's edge is seen by the next photo on that side only.

Frames: world = (E, N, height) in the terrain's CRS; a pair's rectified frame is a camera frame
(x right, y down, z forward) at the first photo's centre, ``R_wr`` rectified → world.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numba import njit
from scipy import ndimage

from aeromap.camera import Camera, CameraModel, Pose
from aeromap.errors import InputError, ReconstructionError
from aeromap.execute import Executor, SerialExecutor
from aeromap.frame import Frame, PhotoCache, border_pixels, footprint, ground_points, median_gsd
from aeromap.rasters import Grid
from aeromap.terrain import Terrain

log = logging.getLogger(__name__)

#: Robust standard deviation from the median absolute deviation of a normal sample.
MAD_SIGMA = 1.4826

#: Cells per side of the DSM tiles in which the pairs' heights are kept on disk and fused.
FUSE_TILE = 1024

#: A photo's pairs run in baseline directions this far apart (degrees) where its neighbours allow.
MIN_TURN_DEG = 30.0


@dataclass(frozen=True, kw_only=True)
class DsmConfig:
    """How to compute the DSM. Distances in metres, disparities and windows in matching pixels."""

    res: float | None = None        # DSM cell size; None: res_per_gsd × the photos' GSD, to the cm
    res_per_gsd: float = 5.0        # (0.25 m at 5 cm GSD: ≈ 6 matched pixels per cell and pair)
    reduction: int = 2              # photos decoded at 1/reduction (1, 2, 4, 8) for matching
    neighbours: int = 2             # baseline directions per photo, each with its best-overlapping
                                    # neighbour on either side
    min_overlap: float = 0.3        # footprint overlap of a pair, as a fraction of the smaller one
    min_base_ratio: float = 0.1     # baseline / height: below, depth is too uncertain;
    max_base_ratio: float = 1.0     # above, the two views differ too much to match
    max_object_height: float = 40.0  # highest roofs and trees above the terrain (disparity range)
    below_terrain: float = 3.0      # how far under the terrain the surface may be (terrain error)
    block_size: int = 5             # SGBM matching window (odd); P1, P2 = 8, 32 × block_size²
    uniqueness: int = 10            # SGBM: the best cost must beat the second by this many percent
    speckle_window: int = 100       # SGBM: blobs of fewer pixels than this ...
    speckle_range: int = 2          # ... whose disparities vary by at most this are dropped
    lr_tolerance: float = 1.0       # largest difference of left→right and right→left disparities
    band: int = 32                  # holes are matched again over this many disparities (a multiple
                                    # of 16, under a roof pattern's period) around the largest one
    prior_reach: int = 256          # matched within this many pixels (a roof's width)
    max_disparities: int = 1024     # cap on a pair's disparity range
    min_points: int = 2             # points a pair must have in a cell to give it a height
    max_spread: float = 0.5         # cells whose pair heights spread more (MAD σ) are dropped
    fill_distance: float = 3.0      # holes this close to matched cells are interpolated, the rest
                                    # take the terrain

    def __post_init__(self) -> None:
        """Refuse settings the matcher cannot use: :class:`InputError` naming the field and its value."""
        if self.reduction not in (1, 2, 4, 8):
            raise InputError(f"reduction={self.reduction!r}: DSM matching decodes the photos at 1/1, 1/2, 1/4 or 1/8")
        if self.block_size < 3 or self.block_size % 2 == 0:
            raise InputError(f"block_size={self.block_size!r}: DSM matching needs an odd block size ≥ 3")
        if self.band < 16 or self.band % 16:
            raise InputError(f"band={self.band!r}: DSM matching needs a band of disparities that is a multiple of 16")
        if self.neighbours < 1:
            raise InputError(f"neighbours={self.neighbours!r}: DSM matching needs at least 1")
        if self.res is not None and not 0 < self.res < float("inf"):
            raise InputError(f"res={self.res!r}: the DSM cell size should be a positive number of metres")
        if not 0 < self.res_per_gsd < float("inf"):
            raise InputError(f"res_per_gsd={self.res_per_gsd!r}: should be a positive number")


@dataclass(frozen=True)
class PairTask:
    """One pair to match (picklable): ``grid`` = DSM (left, top, res, rows, cols), ``z_range`` the
    heights the surface may have under the pair."""

    left: Frame
    right: Frame
    z_range: tuple[float, float]
    grid: tuple[float, float, float, int, int]
    config: DsmConfig


@dataclass(frozen=True)
class PairResult:
    """A pair's heights: ``cells`` (M,) int64 flat DSM cell indices, ``z`` (M,) float32 the median
    height of the pair's points in each; ``error`` says why a pair gave none."""

    names: tuple[str, str]
    cells: np.ndarray
    z: np.ndarray
    points: int = 0
    error: str | None = None


@dataclass(frozen=True)
class Rectification:
    """A rectified pair: ``maps`` (map_x, map_y) (rows, cols) float32 from each rectified photo into
    its photo, ``R_wr`` (3, 3) rectified → world, ``C`` (3,) the left photo's centre, ``Q`` (4, 4)
    (column, row, disparity, 1) → rectified points, and the number of disparities searched."""

    maps: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
    R_wr: np.ndarray
    C: np.ndarray
    Q: np.ndarray
    disparities: int


def dsm_from_photos(frames: list[Frame], terrain: Terrain, bounds: tuple[float, float, float, float],
                    config: DsmConfig = DsmConfig(), executor: Executor | None = None,
                    progress: Callable[[int, int], None] | None = None) -> tuple[Terrain, dict]:
    """DSM over ``bounds`` (w, s, e, n, in ``terrain.grid.crs``) as a :class:`Terrain` (rows, cols)
    float32 without NaN, and a JSON-able report: ``pairs_matched``, ``pairs_skipped`` (the two
    photos and the reason, e.g. a photo that cannot be decoded), ``points`` triangulated inside the
    search heights, ``decode_reduction``, ``cells`` and how many were ``cells_matched``,
    ``cells_interpolated`` (holes near matched cells) and ``cells_terrain`` (from ``terrain``), and
    ``cells_rejected_spread`` (pairs disagreeing; those are among the filled ones).

    ``terrain`` (the ground, e.g. a DTM under the sparse points) bounds each pair's disparity search
    and fills holes far from any matched cell. Raises :class:`ReconstructionError` when no pair of
    photos can be matched.
    """
    res = config.res or _default_res(frames, terrain, config)
    grid = Grid.covering(terrain.grid.crs, bounds, res)
    pairs = select_pairs(frames, terrain.z_range, config)
    if not pairs:
        raise ReconstructionError(
            f"no pair of the {len(frames)} photos to match for the DSM: none overlap by "
            f"{config.min_overlap:.0%} with a baseline of {config.min_base_ratio}–{config.max_base_ratio} × height")
    tasks = [PairTask(frames[i], frames[j], search_heights(frames[i], terrain, config),
                      (grid.left, grid.top, grid.res, *grid.shape), config) for i, j in pairs]
    executor = executor or SerialExecutor()
    matched, points, skipped = 0, 0, []
    with tempfile.TemporaryDirectory(prefix="aeromap-dsm-") as folder:
        cells = SpilledCells(Path(folder), grid.shape)
        for result in executor.map(match_pair, tasks, progress=progress):
            if result.error is None:
                cells.add(result)
                matched, points = matched + 1, points + result.points
            else:
                skipped.append({"pair": list(result.names), "reason": result.error})
        if not matched:
            raise ReconstructionError(f"none of the {len(pairs)} photo pairs could be matched for the DSM: "
                                      + "; ".join(f"{s['pair'][0]}–{s['pair'][1]}: {s['reason']}" for s in skipped[:5]))
        heights, rejected = cells.fuse(config.max_spread)
    ground = _ground(terrain, grid)
    dsm, interpolated, fallback = fill_holes(heights, ground, res, config.fill_distance)
    report = {"pairs_matched": matched, "pairs_skipped": skipped,
              "points": points, "decode_reduction": config.reduction,
              "cells": int(dsm.size), "cells_matched": int(np.isfinite(heights).sum()),
              "cells_rejected_spread": rejected, "cells_interpolated": interpolated, "cells_terrain": fallback}
    log.info("DSM %s at %.2f m: %d pairs (%d skipped), %d points, %d cells matched, %d interpolated, "
             "%d from the terrain", grid.shape, res, matched, len(skipped), points,
             report["cells_matched"], interpolated, fallback)
    return Terrain(dsm, grid), report


def _default_res(frames: list[Frame], terrain: Terrain, config: DsmConfig) -> float:
    """``config.res_per_gsd`` × the photos' median ground sample distance, to the centimetre."""
    return max(round(config.res_per_gsd * median_gsd(frames, terrain), 2), 0.01)


def search_heights(frame: Frame, terrain: Terrain, config: DsmConfig) -> tuple[float, float]:
    """Heights (low, high) the surface may have under a photo: the terrain's there, widened by
    ``config.below_terrain`` and ``config.max_object_height``."""
    cells = terrain.grid.slices(footprint(frame, *terrain.z_range))
    part = terrain.heights[cells] if cells is not None else terrain.heights
    if not np.isfinite(part).any():
        part = terrain.heights
    return float(np.nanmin(part)) - config.below_terrain, float(np.nanmax(part)) + config.max_object_height


def select_pairs(frames: list[Frame], z_range: tuple[float, float], config: DsmConfig) -> list[tuple[int, int]]:
    """Index pairs (i < j) of ``frames``: for each photo, among the photos whose footprints (between
    the heights ``z_range``) overlap its own most and whose baseline / height ratio is in range, its
    best one in each of ``config.neighbours`` baseline directions at least :data:`MIN_TURN_DEG`
    apart while there are such (occlusions and repetitive texture differ between directions), and
    in each of those directions its best one on the other side too: half-way up to the camera a
    photo sees half as wide, so the top of a tall object near its edge is seen by the next photo on
    that side only. Each pair once."""
    if len(frames) < 2:
        return []
    boxes = np.array([footprint(f, *z_range) for f in frames])
    centres = np.array([f.pose.C for f in frames], float)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    pairs: set[tuple[int, int]] = set()
    for i in range(len(frames)):
        width = np.minimum(boxes[i, 2], boxes[:, 2]) - np.maximum(boxes[i, 0], boxes[:, 0])
        height = np.minimum(boxes[i, 3], boxes[:, 3]) - np.maximum(boxes[i, 1], boxes[:, 1])
        overlap = np.clip(width, 0, None) * np.clip(height, 0, None) / np.minimum(area[i], area)
        above = (centres[i, 2] + centres[:, 2]) / 2 - z_range[0]
        base = centres - centres[i]
        ratio = np.linalg.norm(base, axis=1) / np.maximum(above, 1e-6)
        ok = (overlap >= config.min_overlap) & (ratio >= config.min_base_ratio) & (ratio <= config.max_base_ratio)
        ok[i] = False
        candidates = [int(j) for j in np.argsort(-overlap, kind="stable") if ok[j]]
        heading = np.degrees(np.arctan2(base[:, 1], base[:, 0])) % 360
        angles = heading % 180
        chosen: list[int] = []
        directions = 0
        while candidates and directions < config.neighbours:
            apart = [j for j in candidates if all(_turn(angles[j], angles[k]) >= MIN_TURN_DEG for k in chosen)]
            j = (apart or candidates)[0]
            # the other side: the same direction (undirected), the opposite heading
            behind = [k for k in candidates if k != j and _turn(angles[k], angles[j]) < MIN_TURN_DEG
                      and abs((heading[k] - heading[j] + 180) % 360 - 180) > 90]
            for k in [j] + behind[:1]:
                chosen.append(k)
                candidates.remove(k)
            directions += 1
        pairs.update((min(i, j), max(i, j)) for j in chosen)
    return sorted(pairs)


def _turn(a: float, b: float) -> float:
    """Angle (degrees) between two undirected horizontal directions given in degrees."""
    d = abs(a - b) % 180
    return min(d, 180 - d)


def match_pair(task: PairTask) -> PairResult:
    """Decode, rectify, match both ways and triangulate one pair: its per-cell median heights, or
    the reason it gave none (a photo that cannot be decoded, no overlap). Cells get the heights of
    :func:`match_all`'s points, and those it left empty those of :func:`match_near`'s."""
    names = (task.left.name, task.right.name)
    cache = PhotoCache(task.config.reduction, budget_mb=0)
    images = []
    for frame in (task.left, task.right):
        image = cache.get(frame)
        if image is None:
            return _failed(names, f"{frame.name}: {cache.failed[frame.name]}")
        images.append(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
    scale = 1.0 / task.config.reduction
    cams = [f.camera.scaled(scale) for f in (task.left, task.right)]
    rect = rectify(cams[0], task.left.pose, cams[1], task.right.pose, task.z_range, task.config)
    if isinstance(rect, str):
        return _failed(names, rect)
    grey = [cv2.remap(img, mx, my, cv2.INTER_LINEAR) for img, (mx, my) in zip(images, rect.maps)]
    inside = [_inside(mx, my, cam, task.config.block_size) for (mx, my), cam in zip(rect.maps, cams)]
    disparity, second = match(grey[0], grey[1], inside[0], inside[1], rect.disparities, task.config)
    xyz = triangulate(disparity, rect)
    second = second[np.isfinite(disparity)]
    lo, hi = task.z_range
    inside_z = (xyz[2] >= lo) & (xyz[2] <= hi)
    cells, z = cell_medians(xyz[:, inside_z & ~second], task.grid, task.config.min_points)
    # the second pass's heights only go where the first gave none: besides the roofs the first
    # left empty, it puts the roof's disparity on walls, over ground the first pass may have seen
    cells_2, z_2 = cell_medians(xyz[:, inside_z & second], task.grid, task.config.min_points)
    new = ~np.isin(cells_2, cells, assume_unique=True)
    cells, z = np.concatenate([cells, cells_2[new]]), np.concatenate([z, z_2[new]])
    order = np.argsort(cells)
    return PairResult(names, cells[order], z[order], int(inside_z.sum()))


def _failed(names: tuple[str, str], reason: str) -> PairResult:
    log.warning("DSM pair %s–%s skipped: %s", *names, reason)
    return PairResult(names, np.empty(0, np.int64), np.empty(0, np.float32), 0, reason)


def _inside(map_x: np.ndarray, map_y: np.ndarray, cam: Camera, block: int) -> np.ndarray:
    """Rectified pixels whose matching window lies inside the photo: (rows, cols) bool."""
    inside = (map_x >= 0) & (map_x <= cam.width - 1) & (map_y >= 0) & (map_y <= cam.height - 1)
    return cv2.erode(inside.astype(np.uint8), np.ones((block + 2, block + 2), np.uint8)) > 0


def rectify(cam_a: Camera, pose_a: Pose, cam_b: Camera, pose_b: Pose, z_range: tuple[float, float],
            config: DsmConfig) -> Rectification | str:
    """Common rectification of two photos (cameras as decoded): x along the baseline a → b, z the
    mean optical axis. Rectified photo b is shifted so that the lowest surface (``z_range[0]``) has
    disparity 0 and ``z_range[1]`` the largest; ``disparities`` columns either side of the overlap
    are margin for the searches both ways. Returns the reason instead when the pair cannot be
    rectified."""
    base = np.asarray(pose_b.C, float) - pose_a.C
    b = float(np.linalg.norm(base))
    x = base / b
    z = pose_a.R_wc[:, 2] + pose_b.R_wc[:, 2]
    z = z - (z @ x) * x
    if np.linalg.norm(z) < 0.5 * np.linalg.norm(pose_a.R_wc[:, 2] + pose_b.R_wc[:, 2]):
        return "the baseline is within 30° of the viewing direction"
    z /= np.linalg.norm(z)
    R_wr = np.column_stack([x, np.cross(z, x), z])
    f = float(np.mean([cam_a.fx, cam_a.fy, cam_b.fx, cam_b.fy]))
    ji = np.hstack([border_pixels(cam_a, 8), [[cam_a.cx], [cam_a.cy]]])
    depth = [(R_wr.T @ (ground_points(cam_a, pose_a, ji, h) - pose_a.C[:, None]))[2] for h in z_range]
    far, near = float(depth[0].max()), max(float(depth[1].min()), 0.05 * float(depth[0].max()))
    d_far = f * b / far
    count = int(np.ceil((f * b / near - d_far + 2) / 16)) * 16
    count = min(max(count, 16), config.max_disparities)
    (xa0, xa1, ya0, ya1), (xb0, xb1, yb0, yb1) = (_extent(c, p, R_wr) for c, p in ((cam_a, pose_a), (cam_b, pose_b)))
    x0, x1 = max(xa0, xb0 + b / far), min(xa1, xb1 + b / far + count / f)
    y0, y1 = max(ya0, yb0), min(ya1, yb1)
    if x1 <= x0 or y1 <= y0:
        return "the photos do not overlap"
    cols, rows = 2 * count + int(np.ceil(f * (x1 - x0))) + 1, int(np.ceil(f * (y1 - y0))) + 1
    if rows * cols > 4 * max(cam_a.width * cam_a.height, cam_b.width * cam_b.height) + 2 * count * rows:
        return f"rectified photos too large ({cols} x {rows}): too oblique a pair"
    cx_a, cy = count - f * x0, -f * y0
    K = [np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]]) for cx in (cx_a, cx_a + d_far)]
    maps = (_rectify_map(cam_a, R_wr.T @ pose_a.R_wc, K[0], (cols, rows)),
            _rectify_map(cam_b, R_wr.T @ pose_b.R_wc, K[1], (cols, rows)))
    Tx = -b                                        # OpenCV: P2[0, 3] = Tx · f
    Q = np.array([[1, 0, 0, -cx_a], [0, 1, 0, -cy], [0, 0, 0, f], [0, 0, -1 / Tx, -d_far / Tx]])
    return Rectification(maps, R_wr, np.asarray(pose_a.C, float), Q, count)


def _extent(cam: Camera, pose: Pose, R_wr: np.ndarray) -> tuple[float, float, float, float]:
    """Bounds (x0, x1, y0, y1) of a photo in normalised rectified coordinates (X/Z, Y/Z)."""
    rays = R_wr.T @ pose.R_wc @ cam.rays(border_pixels(cam, 16))
    rays = rays[:, rays[2] > 0.1]
    xn, yn = rays[0] / rays[2], rays[1] / rays[2]
    return float(xn.min()), float(xn.max()), float(yn.min()), float(yn.max())


def _rectify_map(cam: Camera, R_cr: np.ndarray, K: np.ndarray, size: tuple[int, int]):
    """``cv2.initUndistortRectifyMap`` (fisheye or Brown) for rotation ``R_cr`` camera → rectified."""
    if cam.model is CameraModel.FISHEYE:
        return cv2.fisheye.initUndistortRectifyMap(cam.K, cam.dist_coeffs[:4], R_cr, K, size, cv2.CV_32FC1)
    return cv2.initUndistortRectifyMap(cam.K, cam.dist_coeffs, R_cr, K, size, cv2.CV_32FC1)


def match(left: np.ndarray, right: np.ndarray, left_ok: np.ndarray, right_ok: np.ndarray, count: int,
          config: DsmConfig) -> tuple[np.ndarray, np.ndarray]:
    """Disparities (rows, cols) float32 of the rectified grey ``left`` (right pixel = left column −
    disparity), NaN where unmatched, outside either photo or failing the left-right check: those
    of :func:`match_all`, and in its holes those of :func:`match_near`; and where the first left
    holes, (rows, cols) bool (the pixels the second may have filled)."""
    first = match_all(left, right, left_ok, right_ok, count, config)
    second = ~np.isfinite(first)
    return np.where(second, match_near(left, right, left_ok, right_ok, count, first, config), first), second


def match_all(left: np.ndarray, right: np.ndarray, left_ok: np.ndarray, right_ok: np.ndarray, count: int,
              config: DsmConfig) -> np.ndarray:
    """Disparities (rows, cols) float32 of :func:`match`, searched over all of 0 … ``count`` − 1.

    SGBM leaves the first ``count`` columns of its left image unmatched: the overlap starts after
    them (:func:`rectify`), and the right → left pass (the flipped pair) runs on the columns the
    left pixels matched, plus ``count`` for its own margin.
    """
    rows, cols = left.shape
    sgbm = _matcher(count, config)
    width = cols - count                          # the right margin is for the reverse pass only
    d_left = np.full((rows, cols), -1.0, np.float32)
    d_left[:, :width] = sgbm.compute(left[:, :width], right[:, :width]) / np.float32(16)
    rr, cc = np.indices((rows, cols))
    c_right = np.rint(cc - d_left).astype(np.int64)
    ok = (d_left >= 1) & (d_left <= count - 2) & left_ok & (c_right >= 0)   # not clamped at the ends
    if not ok.any():
        return np.full((rows, cols), np.nan, np.float32)
    a, b = int(c_right[ok].min()), min(int(c_right[ok].max()) + count + 1, cols)
    # right → left: the flipped right photo is the left one of the flipped pair, disparities stay ≥ 0
    d_right = np.full((rows, cols), -1.0, np.float32)
    d_right[:, a:b] = cv2.flip(sgbm.compute(cv2.flip(right[:, a:b], 1), cv2.flip(left[:, a:b], 1)), 1) / np.float32(16)
    c_right = np.where(ok, c_right, 0)
    back = d_right[rr, c_right]
    ok &= (back >= 0) & (np.abs(back - d_left) <= config.lr_tolerance) & right_ok[rr, c_right]
    return np.where(ok, d_left, np.nan).astype(np.float32)


def match_near(left: np.ndarray, right: np.ndarray, left_ok: np.ndarray, right_ok: np.ndarray, count: int,
               disparity: np.ndarray, config: DsmConfig) -> np.ndarray:
    """Disparities (rows, cols) float32 for the holes (NaN, past the first ``count`` columns) of
    ``disparity`` (:func:`match_all`), searched over only ``config.band`` of them around the largest
    one matched within ``config.prior_reach`` pixels; NaN elsewhere and where unmatched.

    Searched over all disparities, a roof with little or repeating texture along the baseline
    matches about as well at every period of its pattern. Tall roofs are mostly seen near the edge
    of a photo: the part of the roof that the other photo misses takes a false period, and SGBM's
    smoothing carries it across the roof, which the left-right check then rejects, leaving a strip
    by a roof edge matched. Over a band narrower than the period around that strip's disparity,
    the roof has one match. A hole's band is that of the largest disparity around it (holes are
    mostly such roofs, beside the disparities found at their edges); where that is wrong (ground
    beside a wall, hidden in one photo) the narrow search mostly finds no consistent match.

    The right photo is shifted, pixel by pixel, by the start of the band (which moves in steps of
    half its width, so the shift is constant over large areas) and matched both ways over the
    band. A match is kept where the two ways agree, both ends lie in the same band and its right
    pixel is none that a match of ``disparity`` took already (a right pixel sees one surface).
    """
    n = config.band
    out = np.full(left.shape, np.nan, np.float32)
    matched = np.isfinite(disparity)
    todo = ~matched & left_ok
    todo[:, :count] = False
    if n >= count or not todo.any() or not matched.any():
        return out
    prior = _largest_around(np.where(matched, disparity, -1).astype(np.float32), config.prior_reach)
    todo &= prior >= 0
    rows_todo, cols_todo = np.flatnonzero(todo.any(1)), np.flatnonzero(todo.any(0))
    if rows_todo.size == 0:
        return out
    # match only the holes' rows and columns, with margins for the windows and for SGBM's
    # search margin either way
    pad = 2 * config.block_size
    r0, r1 = max(rows_todo[0] - pad, 0), min(rows_todo[-1] + pad + 1, left.shape[0])
    c0, c1 = max(cols_todo[0] - n - pad, 0), min(cols_todo[-1] + n + pad + 1, left.shape[1])
    part = (slice(r0, r1), slice(c0, c1))
    step = n // 2
    offset = np.clip(np.floor(prior[part] / step) * step - step // 2, 0, count - n).astype(np.int64)
    source = np.arange(c0, c1) - offset                # each pixel's column in the right photo
    valid = source >= 0
    source = np.maximum(source, 0)
    shifted = np.where(valid, np.take_along_axis(right[r0:r1], source, 1), 0).astype(np.uint8)
    shifted_ok = valid & np.take_along_axis(right_ok[r0:r1], source, 1)
    sgbm = _matcher(n, config)
    sub = np.ascontiguousarray(left[part])
    d_left = sgbm.compute(sub, shifted) / np.float32(16)
    d_right = cv2.flip(sgbm.compute(cv2.flip(shifted, 1), cv2.flip(sub, 1)), 1) / np.float32(16)
    c_right = np.rint(np.arange(c1 - c0) - d_left).astype(np.int64)
    ok = todo[part] & (d_left >= 1) & (d_left <= n - 2) & (c_right >= 0)
    c_right = np.where(ok, c_right, 0)
    back, right_offset = np.take_along_axis(d_right, c_right, 1), np.take_along_axis(offset, c_right, 1)
    ok &= ((np.abs(back - d_left) <= config.lr_tolerance) & np.take_along_axis(shifted_ok, c_right, 1)
           & (right_offset == offset))
    total = np.where(ok, d_left + offset, 0).astype(np.float32)
    rows_m, cols_m = np.nonzero(matched)
    taken = np.zeros(left.shape, bool)
    taken[rows_m, np.clip(np.rint(cols_m - disparity[matched]), 0, left.shape[1] - 1).astype(np.int64)] = True
    target = np.clip(np.rint(np.arange(c0, c1) - total), 0, left.shape[1] - 1).astype(np.int64)
    ok &= ~np.take_along_axis(taken[r0:r1], target, 1)
    out[part][ok] = total[ok]
    return out


def _largest_around(values: np.ndarray, reach: int, block: int = 8) -> np.ndarray:
    """Per pixel of ``values`` (rows, cols) float32, the largest value within about ``reach`` pixels
    (a square, on blocks of ``block`` pixels): (rows, cols) float32."""
    rows, cols = values.shape
    padded = np.full((-(-rows // block) * block, -(-cols // block) * block), -np.inf, np.float32)
    padded[:rows, :cols] = values
    blocks = padded.reshape(padded.shape[0] // block, block, -1, block).max(axis=(1, 3))
    size = reach // block // 2 * 2 + 1
    blocks = cv2.dilate(blocks, np.ones((size, size), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)
    return np.repeat(np.repeat(blocks, block, 0), block, 1)[:rows, :cols]


def _matcher(count: int, config: DsmConfig) -> cv2.StereoSGBM:
    """Semi-global matching of grey images over disparities 0 … ``count`` − 1 (a multiple of 16)."""
    bs = config.block_size
    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=count, blockSize=bs, P1=8 * bs * bs,
                                 P2=32 * bs * bs, disp12MaxDiff=-1, preFilterCap=63,
                                 uniquenessRatio=config.uniqueness, speckleWindowSize=config.speckle_window,
                                 speckleRange=config.speckle_range, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def triangulate(disparity: np.ndarray, rect: Rectification) -> np.ndarray:
    """World points (3, N) float64 of the matched pixels of ``disparity`` (rows, cols; NaN elsewhere):
    ``Q`` gives them in the rectified frame, ``R_wr`` and ``C`` bring them into the world."""
    ok = np.isfinite(disparity)
    xyz_r = cv2.reprojectImageTo3D(np.where(ok, disparity, 0).astype(np.float32), rect.Q)[ok]
    return rect.R_wr @ xyz_r.T.astype(np.float64) + rect.C[:, None]


def cell_medians(xyz: np.ndarray, grid: tuple[float, float, float, int, int],
                 min_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Median height of the points ``xyz`` (3, N) in each cell of ``grid`` (left, top, res, rows,
    cols) holding at least ``min_points``: flat cell indices (M,) int64 and heights (M,) float32."""
    left, top, res, rows, cols = grid
    col = np.floor((xyz[0] - left) / res).astype(np.int64)
    row = np.floor((top - xyz[1]) / res).astype(np.int64)
    inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
    cells, z, starts, counts = _groups(row[inside] * cols + col[inside], xyz[2, inside])
    keep = counts >= min_points
    return cells[starts[keep]], _group_median(z, starts, counts)[keep].astype(np.float32)


def _groups(keys: np.ndarray, values: np.ndarray):
    """``keys`` and ``values`` sorted by key then value, with each key's first index and count."""
    order = np.lexsort((values, keys))
    keys, values = keys[order], values[order]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]]) if keys.size else np.empty(0, np.int64)
    counts = np.diff(np.r_[starts, keys.size])
    return keys, values, starts, counts


def _group_median(sorted_values: np.ndarray, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Per group of :func:`_groups`, the median of its sorted values."""
    return (sorted_values[starts + (counts - 1) // 2] + sorted_values[starts + counts // 2]) / 2


class SpilledCells:
    """The pairs' per-cell heights (:class:`PairResult`) on a DSM grid of ``shape`` (rows, cols),
    appended to files in ``folder``, one pair of files (cells int64, heights float32) per tile of
    ``tile`` × ``tile`` cells, and fused tile by tile."""

    def __init__(self, folder: Path, shape: tuple[int, int], tile: int = FUSE_TILE):
        self.folder, self.shape, self.tile = folder, shape, tile
        self.tiles_across = -(-shape[1] // tile)

    def add(self, result: PairResult) -> None:
        rows, cols = np.divmod(result.cells, self.shape[1])
        tiles = (rows // self.tile) * self.tiles_across + cols // self.tile
        order = np.argsort(tiles, kind="stable")
        tiles, cells, z = tiles[order], result.cells[order].astype(np.int64), result.z[order].astype(np.float32)
        starts = np.flatnonzero(np.r_[True, tiles[1:] != tiles[:-1]]) if tiles.size else []
        for start, end in zip(starts, [*starts[1:], tiles.size]):
            for suffix, values in ((".cells", cells), (".z", z)):
                with open(self.folder / f"{tiles[start]}{suffix}", "ab") as file:
                    file.write(values[start:end].tobytes())

    def fuse(self, max_spread: float) -> tuple[np.ndarray, int]:
        """Heights (rows, cols) float32 from :func:`fuse`, tile by tile; cells dropped for spread."""
        heights, rejected = np.full(self.shape, np.nan, np.float32), 0
        for path in sorted(self.folder.glob("*.cells")):
            cells, z, dropped = fuse(np.fromfile(path, np.int64), np.fromfile(path.with_suffix(".z"), np.float32),
                                     max_spread)
            heights.flat[cells] = z
            rejected += dropped
        return heights, rejected


def fuse(cells: np.ndarray, z: np.ndarray, max_spread: float) -> tuple[np.ndarray, np.ndarray, int]:
    """The pairs' heights ``z`` (M,) in flat cells ``cells`` (M,) fused: per cell, the median of
    its pairs' heights, dropped where their robust spread exceeds ``max_spread``. Returns the cells
    kept (K,), their heights (K,) and how many were dropped."""
    cells, z, starts, counts = _groups(cells, z)
    median = _group_median(z, starts, counts)
    group = np.repeat(np.arange(starts.size), counts)
    _, dev, _, _ = _groups(group, np.abs(z - median[group]))
    spread = MAD_SIGMA * _group_median(dev, starts, counts)
    keep = spread <= max_spread
    return cells[starts[keep]], median[keep].astype(np.float32), int((~keep).sum())


def _ground(terrain: Terrain, grid: Grid) -> np.ndarray:
    """Terrain heights (rows, cols) on ``grid``, gaps filled from the nearest known height."""
    ground = terrain.sample(grid)
    unknown = ~np.isfinite(ground)
    if unknown.all():
        return np.full(grid.shape, np.nanmedian(terrain.heights), np.float32)
    if unknown.any():
        index = ndimage.distance_transform_edt(unknown, return_distances=False, return_indices=True)
        ground = ground[tuple(index)]
    return ground


def fill_holes(heights: np.ndarray, ground: np.ndarray, res: float,
               fill_distance: float) -> tuple[np.ndarray, int, int]:
    """Fill the NaN cells of ``heights`` (rows, cols): those within ``fill_distance`` metres of a
    height from the heights above ``ground`` (rows, cols) around them, the others with ``ground``.

    Around a hole cell, the interpolated height (:func:`normalized_fill`) is capped by the second
    lowest of the nearest heights in the 8 grid directions: holes beside walls are mostly ground that
    one photo of a pair could not see, which interpolation alone would raise half-way up the roof.
    Returns the filled heights (float32) and the numbers of cells interpolated and from the ground.
    """
    holes = ~np.isfinite(heights)
    if holes.all():
        return ground.astype(np.float32), 0, int(holes.size)
    residual = np.where(holes, 0.0, heights - ground).astype(np.float32)
    distance = cv2.distanceTransform(holes.astype(np.uint8), cv2.DIST_L2, 5) * res
    near = holes & (distance <= fill_distance)
    reach = fill_distance / res
    smooth = normalized_fill(residual, ~near, reach)
    low = _low_nearest(residual, ~holes, 2 * reach)        # a wall's unseen strip can be long
    residual[near] = np.minimum(smooth[near], low[near])
    return (ground + residual).astype(np.float32), int(near.sum()), int((holes & ~near).sum())


@njit(cache=True)
def _low_nearest(values: np.ndarray, known: np.ndarray, reach: float) -> np.ndarray:
    """Per cell (rows, cols), the second lowest of the nearest ``known`` values in the 8 grid
    directions (not the lowest: one outlier would draw a star), each no farther than ``reach``
    cells; +inf where fewer than two are found."""
    rows, cols = values.shape
    low1 = np.full((rows, cols), np.inf, np.float32)
    low2 = np.full((rows, cols), np.inf, np.float32)
    near = np.empty((rows, cols), np.float32)          # nearest known value looking back along
    dist = np.empty((rows, cols), np.float32)          # the direction, and how far it is
    for dr in range(-1, 2):
        for dc in range(-1, 2):
            if dr == 0 and dc == 0:
                continue
            step = np.sqrt(dr * dr + dc * dc)
            r_start, r_step = (0, 1) if dr >= 0 else (rows - 1, -1)
            c_start, c_step = (0, 1) if dc >= 0 else (cols - 1, -1)
            for i in range(rows):
                r = r_start + i * r_step
                for j in range(cols):
                    c = c_start + j * c_step
                    pr, pc = r - dr, c - dc
                    if known[r, c]:
                        near[r, c], dist[r, c] = values[r, c], 0.0
                        continue
                    if 0 <= pr < rows and 0 <= pc < cols:
                        near[r, c], dist[r, c] = near[pr, pc], dist[pr, pc] + step
                    else:
                        near[r, c], dist[r, c] = np.inf, np.inf
                    v = near[r, c] if dist[r, c] <= reach else np.inf
                    if v < low1[r, c]:
                        low2[r, c], low1[r, c] = low1[r, c], v
                    elif v < low2[r, c]:
                        low2[r, c] = v
    return low2


def normalized_fill(values: np.ndarray, known: np.ndarray, reach: float) -> np.ndarray:
    """``values`` (rows, cols) float32 with the cells not ``known`` replaced by the Gaussian-weighted
    mean of the known ones (normalised convolution), at the smallest scale (σ = 1, 2, 4 … cells, up
    to ``reach``) that has support there; 0 where none has."""
    out = np.where(known, values, 0).astype(np.float32)
    weight = known.astype(np.float32)
    todo = ~known
    sigma = 1.0
    while todo.any() and sigma <= max(reach, 1.0):
        num = cv2.GaussianBlur(out * weight, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
        den = cv2.GaussianBlur(weight, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
        ok = todo & (den > 0.05)
        out[ok] = num[ok] / den[ok]
        todo &= ~ok
        sigma *= 2
    return out
