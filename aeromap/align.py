"""Sliding-window alignment of tag-placed photos: each new photo is moved onto its neighbours.

Quick-mode poses come from GPS and gimbal tags, whose errors (metres, and about a degree of
attitude) move, turn and scale each photo's footprint on the ground, so neighbours disagree at
the seams. Here every photo gets a coarse orthophoto (``COARSE_GSD`` × its GSD, grey) over the
terrain. Where it overlaps the photos of the window (the last ``WINDOW`` mapped, as they were
mapped), blocks of ``BLOCK`` pixels are phase-correlated; the block centres and their offsets give
a turn and a shift, least squares over the blocks OpenCV's RANSAC keeps, or a shift alone when
the blocks are too few. They are then applied to the pose: the camera centre moved, its attitude
turned about the vertical, which moves the footprint exactly so over level ground.

Photos already mapped are not moved again; only the newest is adjusted against the window, so
errors can add up along the flight (nothing pulls the chain back to the tags). The terrain must be
right: over a level plane standing in for ground with relief, the neighbours' parallax is taken
for misplacement (``benchmarks/live.py`` measures both cases).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import cv2
import numpy as np

from aeromap.camera import Pose
from aeromap.frame import Frame, gsd, project_grid, seen_bounds
from aeromap.rasters import Grid
from aeromap.terrain import Terrain

#: Coarse orthophotos are this many times the photo's GSD.
COARSE_GSD = 4.0
#: Photos kept to align the next one against.
WINDOW = 24
#: Neighbours measured per photo (the most overlapping of the window).
NEIGHBOURS = 6
#: Side of the blocks correlated (coarse pixels), the least correlation peak for one to count.
BLOCK = 64
MIN_RESPONSE = 0.1
#: A fitted turn larger than this is not believed (the tags are not that bad).
MAX_TURN_DEG = 5.0


@dataclass
class Placed:
    """A photo of the window: its coarse orthophoto, as mapped."""

    name: str
    grid: Grid
    grey: np.ndarray      # (rows, cols) float32 on ``grid``, 0 where unseen
    seen: np.ndarray      # (rows, cols) bool


def coarse_ortho(frame: Frame, image: np.ndarray, terrain: Terrain, res: float) -> Placed:
    """The photo (RGB, as stored) orthorectified in grey at ``res`` on a grid snapped to
    multiples of ``res``, from a copy of the photo reduced to about two pixels per output pixel."""
    grid = Grid.covering(terrain.grid.crs, seen_bounds(frame, terrain), res)
    scale = min(1.0, 2.0 * gsd(frame, terrain) / res)
    small = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else image
    map_x, map_y, score = project_grid(frame, grid, terrain, frame.camera.scaled(small.shape[1] / frame.camera.width))
    grey = cv2.remap(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY).astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)
    seen = np.isfinite(score)
    grey[~seen] = 0.0
    return Placed(frame.name, grid, grey, seen)


def block_offsets(new: Placed, old: Placed) -> list[tuple[np.ndarray, np.ndarray]]:
    """Where ``new`` overlaps ``old``: for each block seen by both, its centre (E, N) in ``new``
    and how far (E, N metres) it must move to lie on ``old``. Both grids share one lattice."""
    res = new.grid.res
    w = max(new.grid.bounds[0], old.grid.bounds[0])
    s = max(new.grid.bounds[1], old.grid.bounds[1])
    e = min(new.grid.bounds[2], old.grid.bounds[2])
    n = min(new.grid.bounds[3], old.grid.bounds[3])
    if e - w < BLOCK * res or n - s < BLOCK * res:
        return []
    (ga, sa), (gb, sb) = _crop(new, (w, s, e, n)), _crop(old, (w, s, e, n))
    both = sa & sb
    window = cv2.createHanningWindow((BLOCK, BLOCK), cv2.CV_32F)
    found = []
    for r in range(0, both.shape[0] - BLOCK + 1, BLOCK // 2):
        for c in range(0, both.shape[1] - BLOCK + 1, BLOCK // 2):
            box = (slice(r, r + BLOCK), slice(c, c + BLOCK))
            a, b = ga[box], gb[box]
            if both[box].mean() < 0.95 or a.std() < 2.0:
                continue
            # zero-mean first: a windowed constant would peak at no shift in any pair of blocks
            (dx, dy), response = cv2.phaseCorrelate(b - b.mean(), a - a.mean(), window)
            if response >= MIN_RESPONSE and max(abs(dx), abs(dy)) < BLOCK / 4:
                centre = np.array([w + (c + BLOCK / 2) * res, n - (r + BLOCK / 2) * res])
                found.append((centre, np.array([-dx * res, dy * res])))
    return found


def _crop(placed: Placed, bounds) -> tuple[np.ndarray, np.ndarray]:
    """Grey and seen over ``bounds`` (on the grid's lattice), counted in whole pixels so that
    both photos' crops have one shape."""
    g = placed.grid
    w, s, e, n = bounds
    r0, c0 = round((g.top - n) / g.res), round((w - g.left) / g.res)
    rows, cols = round((n - s) / g.res), round((e - w) / g.res)
    part = (slice(r0, r0 + rows), slice(c0, c0 + cols))
    return placed.grey[part], placed.seen[part]


def fit_rigid(centres: np.ndarray, moves: np.ndarray, res: float) -> np.ndarray | None:
    """The turn and shift (2, 3) taking block centres (N, 2) to centres + moves, least squares
    over the blocks OpenCV's RANSAC keeps (with 3 blocks or more; the median shift with fewer);
    None if implausible. The scale stays the tags' (their barometric heights are steadier than a
    chain of photo-to-photo scales)."""
    if not len(centres):
        return None
    m = np.hstack([np.eye(2), np.median(moves, axis=0)[:, None]])
    if len(centres) >= 3:
        origin = centres.mean(axis=0)
        src, dst = centres - origin, centres - origin + moves
        fit, inliers = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=2 * res)
        if fit is not None and inliers.sum() >= 3:
            keep = inliers.ravel().astype(bool)
            m = _procrustes(src[keep], dst[keep])
            m[:, 2] += origin - m[:, :2] @ origin           # back to world coordinates
    return m if abs(np.degrees(np.arctan2(m[1, 0], m[0, 0]))) < MAX_TURN_DEG else None


def _procrustes(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The rotation and translation (2, 3) that best take ``src`` (N, 2) to ``dst``."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    h = (src - cs).T @ (dst - cd)
    angle = np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return np.hstack([rot, (cd - rot @ cs)[:, None]])


def moved(frame: Frame, m: np.ndarray, ground: float) -> Frame:
    """The frame whose footprint on level ground at height ``ground`` is the old one taken
    through the similarity ``m`` (2, 3): centre moved, height above ground scaled, attitude
    turned about the vertical."""
    scale, turn = np.hypot(m[0, 0], m[1, 0]), np.arctan2(m[1, 0], m[0, 0])
    c = frame.pose.C
    xy = m[:, :2] @ c[:2] + m[:, 2]
    z = ground + scale * (c[2] - ground)
    rz = np.array([[np.cos(turn), -np.sin(turn), 0.0], [np.sin(turn), np.cos(turn), 0.0], [0.0, 0.0, 1.0]])
    return replace(frame, pose=Pose(np.array([xy[0], xy[1], z]), rz @ frame.pose.R_wc))


class SlidingWindow:
    """The last :data:`WINDOW` photos, as mapped; :meth:`align` places the next one on them."""

    def __init__(self) -> None:
        self.window: deque[Placed] = deque(maxlen=WINDOW)
        self.res: float | None = None       # of the coarse orthophotos: set by the first photo

    def align(self, frame: Frame, image: np.ndarray, terrain: Terrain, gsd: float) -> tuple[Frame, dict]:
        """The photo moved onto its neighbours, and what was done (``shift_m`` at the photo's
        centre, ``turn_deg``, ``blocks``). The photo joins the window where it lands."""
        res = self.res = self.res or round(COARSE_GSD * gsd, 3)
        new = coarse_ortho(frame, image, terrain, res)
        neighbours = sorted(self.window, key=lambda p: -_overlap(new.grid, p.grid))[:NEIGHBOURS]
        pairs = [pair for old in neighbours for pair in block_offsets(new, old)]
        centres = np.array([c for c, _ in pairs]).reshape(-1, 2)
        m = fit_rigid(centres, np.array([d for _, d in pairs]).reshape(-1, 2), res)
        done = {"shift_m": [0.0, 0.0], "turn_deg": 0.0, "blocks": len(pairs)}
        if m is not None:
            w, s, e, n = new.grid.bounds
            middle = np.array([(w + e) / 2, (s + n) / 2])
            done.update(shift_m=(m[:, :2] @ middle + m[:, 2] - middle).round(3).tolist(),
                        turn_deg=round(float(np.degrees(np.arctan2(m[1, 0], m[0, 0]))), 3))
            frame = moved(frame, m, float(np.nanmedian(terrain.heights)))
            new = coarse_ortho(frame, image, terrain, res)
        self.window.append(new)
        return frame, done


def _overlap(a: Grid, b: Grid) -> float:
    w, s = max(a.bounds[0], b.bounds[0]), max(a.bounds[1], b.bounds[1])
    e, n = min(a.bounds[2], b.bounds[2]), min(a.bounds[3], b.bounds[3])
    return max(e - w, 0.0) * max(n - s, 0.0)
