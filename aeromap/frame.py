"""A photo placed in the world, and its geometry: where it looks and what it sees.

A :class:`Frame` is a photo file with its camera (pixels as decoded) and pose (``R_wc``, ``C`` in
the site CRS; docs/coordinates.md). The numba kernels here project the terrain under any grid of
world points into a photo (``map_x``, ``map_y`` photo pixels and the off-nadir score, for
``cv2.remap``); :func:`footprint` and :func:`seen_bounds` bound the ground a photo covers, and
:class:`PhotoCache` decodes photos on demand within a memory budget.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numba import njit, prange

from aeromap.camera import Camera, Pose, distort
from aeromap.rasters import Grid
from aeromap.terrain import Terrain, height_at

log = logging.getLogger(__name__)

#: Rays more than this far off nadir are not mapped (oblique photos' horizons).
MAX_OFF_NADIR_TAN = 1.5


@dataclass(frozen=True)
class Frame:
    """A photo ready for orthorectification: file, camera (pixels as decoded) and pose, and the
    ``sensor`` that took it (make and model: in full mode, each sensor is calibrated on its own)."""

    name: str
    path: Path
    camera: Camera
    pose: Pose
    sensor: str = ""


@njit(cache=True, inline="always")
def _project(model, cam, d, R_cw, C, e, n, z):
    """World point → ``(u, v, tan off-nadir, ok)`` in one photo (see :func:`backproject`)."""
    dx, dy, dz = e - C[0], n - C[1], z - C[2]
    xc = R_cw[0, 0] * dx + R_cw[0, 1] * dy + R_cw[0, 2] * dz
    yc = R_cw[1, 0] * dx + R_cw[1, 1] * dy + R_cw[1, 2] * dz
    zc = R_cw[2, 0] * dx + R_cw[2, 1] * dy + R_cw[2, 2] * dz
    if not (zc > 0.0 and dz < 0.0):           # behind, above the camera, or NaN height
        return -1.0, -1.0, np.inf, False
    x, y = xc / zc, yc / zc
    if x * x + y * y > cam[6]:                 # far outside the field of view: the distortion
        return -1.0, -1.0, np.inf, False       # polynomial may fold such points back inside
    xd, yd = distort(model, d, x, y)
    return cam[0] * xd + cam[2], cam[1] * yd + cam[3], np.sqrt(dx * dx + dy * dy) / -dz, True


@njit(parallel=True, cache=True)
def backproject(model: int, cam: np.ndarray, d: np.ndarray, R_cw: np.ndarray, C: np.ndarray,
                affine: np.ndarray, heights: np.ndarray, geo: np.ndarray, step: int,
                offset: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, score: np.ndarray) -> None:
    """Project the terrain under the pixel centres of a raster window into one photo.

    The window's pixel (row r, col c) is at world ``(e0 + c·ec + r·er, n0 + c·nc + r·nr)`` with
    ``affine`` = (e0, ec, er, n0, nc, nr) (a north-up grid: (e0, res, 0, n0, 0, −res)); heights come from
    the terrain grid ``heights`` with ``geo`` = (left, top, res), bilinearly. ``cam`` = (fx, fy,
    cx, cy, width, height, max r² of normalised rays). Points are projected exactly on a lattice
    every ``step`` pixels, starting ``offset`` = (rows, cols) before the window so that every
    window of a grid shares one lattice, and interpolated bilinearly in between; cells with
    some invalid corners are projected pixel by pixel, cells with none valid are left unseen.
    Writes ``map_x``, ``map_y`` (rows, cols) float32 photo pixel coordinates
    and ``score`` = tan(off-nadir angle), ``inf`` where the photo does not see the point.
    """
    rows, cols = map_x.shape
    ro, co = offset[0], offset[1]
    e0, ec, er, n0, nc, nr = affine[0], affine[1], affine[2], affine[3], affine[4], affine[5]
    lr, lc = (rows - 1 + ro) // step + 2, (cols - 1 + co) // step + 2
    lu, lv, lt = np.empty((lr, lc)), np.empty((lr, lc)), np.empty((lr, lc))
    lok = np.empty((lr, lc), np.bool_)
    for i in prange(lr):
        r = i * step - ro
        for j in range(lc):
            c = j * step - co
            e, n = e0 + c * ec + r * er, n0 + c * nc + r * nr
            lu[i, j], lv[i, j], lt[i, j], lok[i, j] = _project(model, cam, d, R_cw, C, e, n,
                                                               height_at(heights, geo, e, n))
    for i in prange(lr - 1):
        for r in range(max(i * step - ro, 0), min((i + 1) * step - ro, rows)):
            a = (r + ro - i * step) / step
            for j in range(lc - 1):
                c0, c1 = max(j * step - co, 0), min((j + 1) * step - co, cols)
                if lok[i, j] and lok[i, j + 1] and lok[i + 1, j] and lok[i + 1, j + 1]:
                    # values on this row at the cell's left and right lattice columns, then steps
                    u = (1 - a) * lu[i, j] + a * lu[i + 1, j]
                    v = (1 - a) * lv[i, j] + a * lv[i + 1, j]
                    t = (1 - a) * lt[i, j] + a * lt[i + 1, j]
                    du = ((1 - a) * lu[i, j + 1] + a * lu[i + 1, j + 1] - u) / step
                    dv = ((1 - a) * lv[i, j + 1] + a * lv[i + 1, j + 1] - v) / step
                    dt = ((1 - a) * lt[i, j + 1] + a * lt[i + 1, j + 1] - t) / step
                    first = c0 + co - j * step
                    u, v, t = u + first * du, v + first * dv, t + first * dt
                    for c in range(c0, c1):
                        _store(cam, r, c, u, v, t, True, map_x, map_y, score)
                        u, v, t = u + du, v + dv, t + dt
                elif not (lok[i, j] or lok[i, j + 1] or lok[i + 1, j] or lok[i + 1, j + 1]):
                    for c in range(c0, c1):     # no terrain or out of view at all four corners
                        map_x[r, c], map_y[r, c], score[r, c] = -1.0, -1.0, np.inf
                else:
                    for c in range(c0, c1):
                        e, n = e0 + c * ec + r * er, n0 + c * nc + r * nr
                        u, v, t, ok = _project(model, cam, d, R_cw, C, e, n, height_at(heights, geo, e, n))
                        _store(cam, r, c, u, v, t, ok, map_x, map_y, score)


@njit(cache=True, inline="always")
def _store(cam, r, c, u, v, t, ok, map_x, map_y, score) -> None:
    if ok and 0.0 <= u <= cam[4] - 1.0 and 0.0 <= v <= cam[5] - 1.0 and t < MAX_OFF_NADIR_TAN:
        map_x[r, c], map_y[r, c], score[r, c] = u, v, t
    else:
        map_x[r, c], map_y[r, c], score[r, c] = -1.0, -1.0, np.inf


def lattice_step(terrain: Terrain, res: float) -> int:
    """Exact projections every this many output pixels: at most 8, and at least two per terrain
    cell so that the terrain's own bilinear surface is followed (< 0.01 px interpolation error)."""
    return int(min(8, max(1, terrain.grid.res // (2 * res))))


def project_grid(frame: Frame, sub: Grid, terrain: Terrain, camera: Camera | None = None,
                 step: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(map_x, map_y, score)`` (rows, cols) of the terrain under the window ``sub`` in
    ``frame`` (see :func:`backproject`); ``camera`` overrides the frame's (a reduced photo),
    ``step`` the lattice spacing (1 = every pixel exactly)."""
    step = step or lattice_step(terrain, sub.res)
    affine = np.array([sub.left + sub.res / 2, sub.res, 0.0, sub.top - sub.res / 2, 0.0, -sub.res])
    offset = (round(-sub.top / sub.res) % step, round(sub.left / sub.res) % step)
    return project_pixels(frame, affine, sub.shape, terrain, camera, step, offset)


def project_pixels(frame: Frame, affine: np.ndarray, shape: tuple[int, int], terrain: Terrain,
                   camera: Camera | None, step: int,
                   offset: tuple[int, int] = (0, 0)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(map_x, map_y, score)`` (rows, cols) = ``shape`` of the terrain under the pixel centres
    ``affine`` = (e0, ec, er, n0, nc, nr) places in the site CRS (see :func:`backproject`), e.g. a
    web-map tile's."""
    cam = camera or frame.camera
    map_x, map_y = np.empty(shape, np.float32), np.empty(shape, np.float32)
    score = np.empty(shape, np.float32)
    corners = cam.rays(np.array([[0.0, cam.width - 1.0, 0.0, cam.width - 1.0],
                                 [0.0, 0.0, cam.height - 1.0, cam.height - 1.0]]))
    max_r2 = 1.2 * float(np.max((corners[0] ** 2 + corners[1] ** 2) / corners[2] ** 2))
    params = np.array([cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, max_r2])
    backproject(cam.model_code, params, cam.dist_coeffs, np.ascontiguousarray(frame.pose.R_wc.T),
                np.asarray(frame.pose.C, float), np.asarray(affine, float), terrain.heights, terrain.geo,
                step, np.array(offset), map_x, map_y, score)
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


def border_pixels(camera: Camera, samples: int = 8) -> np.ndarray:
    """``samples`` pixels along each side of the photo, clockwise from the top-left: ``ji`` (2, 4·samples)."""
    t = np.linspace(0, 1, samples, endpoint=False)
    w, h = camera.width - 1.0, camera.height - 1.0
    return np.hstack([[t * w, 0 * t], [0 * t + w, t * h], [w - t * w, 0 * t + h], [0 * t, h - t * h]])


def footprint(frame: Frame, z_min: float, z_max: float) -> tuple[float, float, float, float]:
    """Bounds (w, s, e, n) of the ground the photo sees between heights ``z_min`` and ``z_max``."""
    border = border_pixels(frame.camera)
    pts = np.hstack([ground_points(frame.camera, frame.pose, border, z) for z in (z_min, z_max)])
    return float(pts[0].min()), float(pts[1].min()), float(pts[0].max()), float(pts[1].max())


def seen_bounds(frame: Frame, terrain: Terrain) -> tuple[float, float, float, float] | None:
    """Bounds (w, s, e, n) of the terrain cells that the photo sees, or None if it sees none.

    Tighter than :func:`footprint` where the terrain covers only part of the photo.
    """
    box = footprint(frame, *terrain.z_range)
    g = terrain.grid
    cells = g.slices(box)
    if cells is None:
        return None
    rows, cols = cells
    if rows.stop - rows.start < 3 or cols.stop - cols.start < 3:   # a plane, or a DEM coarser
        return box                                                 # than the photo: the footprint
    e, n = g.part(rows, cols).centres()
    ee, nn = np.meshgrid(e, n)
    zz = terrain.heights[cells]
    ok = np.isfinite(zz)
    ji = frame.camera.project(np.vstack([ee[ok], nn[ok], zz[ok]]), frame.pose)
    inside = (ji[0] >= -g.res) & (ji[0] <= frame.camera.width) & (ji[1] >= -1) & (ji[1] <= frame.camera.height)
    if not inside.any():
        return None
    e_in, n_in = ee[ok][inside], nn[ok][inside]
    return (max(e_in.min() - g.res, box[0]), max(n_in.min() - g.res, box[1]),
            min(e_in.max() + g.res, box[2]), min(n_in.max() + g.res, box[3]))


def seen_frames(frames: list[Frame], terrain: Terrain) -> tuple[list[Frame], list[tuple], list[str]]:
    """The frames that see the terrain, their :func:`seen_bounds`, and the names of the others."""
    seen = [(f, box) for f in frames if (box := seen_bounds(f, terrain)) is not None]
    names = {f.name for f, _ in seen}
    return [f for f, _ in seen], [b for _, b in seen], sorted(f.name for f in frames if f.name not in names)


class PhotoCache:
    """Decoded photos (RGB uint8, possibly reduced by 2/4/8) by file, least recently used first out.

    ``budget_mb`` bounds the memory they take whatever the number of photos. ``failed`` names the
    photos that could not be decoded, with the reason.
    """

    def __init__(self, reduction: int = 1, budget_mb: float = 1500.0):
        self.reduction = reduction
        self.budget = budget_mb * 1e6
        self._items: OrderedDict[Path, np.ndarray] = OrderedDict()
        self._bad: set[Path] = set()
        self.failed: dict[str, str] = {}

    def __contains__(self, frame: Frame) -> bool:
        return Path(frame.path) in self._items or Path(frame.path) in self._bad

    def get(self, frame: Frame) -> np.ndarray | None:
        """The photo's pixels, or None (and an entry in ``failed``) if it cannot be decoded."""
        key = Path(frame.path)
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        if key in self._bad:
            return None
        return self.put(frame, *decode_photo(frame, self.reduction))

    def put(self, frame: Frame, image: np.ndarray | None, reason: str | None = None) -> np.ndarray | None:
        """Keep a photo decoded elsewhere (:func:`decode_photo`), or why it could not be; returns it."""
        key = Path(frame.path)
        if image is None:
            self._bad.add(key)
            self.failed[frame.name] = reason
            log.warning("%s: %s", frame.name, reason)
            return None
        self._items[key] = image
        while sum(i.nbytes for i in self._items.values()) > self.budget and len(self._items) > 1:
            self._items.popitem(last=False)
        return image


def decode_photo(frame: Frame, reduction: int) -> tuple[np.ndarray | None, str | None]:
    """The photo's pixels decoded at 1/``reduction`` (1, 2, 4 or 8), (rows, cols, 3) RGB uint8;
    or None and the reason."""
    flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
             8: cv2.IMREAD_REDUCED_COLOR_8}[reduction]
    image = cv2.imread(str(frame.path), flags)   # EXIF orientation applied, as Photo.width/height
    if image is None:
        return None, "cannot decode the image"
    expected = frame.camera.scaled(1 / reduction)
    if abs(image.shape[1] - expected.width) > 1:
        return None, f"decoded size {image.shape[1]}x{image.shape[0]} differs from its tags"
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB), None


def gsd(frame: Frame, terrain: Terrain) -> float:
    """The photo's ground sample distance (m per pixel) over the terrain's
    :attr:`~aeromap.terrain.Terrain.ground_height`."""
    return frame.camera.gsd(frame.pose.C[2] - terrain.ground_height)


def median_gsd(frames: list[Frame], terrain: Terrain) -> float:
    """The photos' median :func:`gsd` over the terrain."""
    return float(np.median([gsd(f, terrain) for f in frames]))


def reduction_for(res: float, gsd: float) -> int:
    """The JPEG decode reduction (1, 2, 4 or 8) that keeps the photos at least as fine as ``res``."""
    factor = 1
    while factor < 8 and gsd * factor * 2 <= res * 1.01:
        factor *= 2
    return factor
