"""A display's layout learnt once from integrated frames, then each frame read through it.

Frames of a display that stays put (a still camera, or any camera once the frames are rectified
into the panel's face) are integrated (the brightest value per pixel, ink made bright) until
every segment has been lit at least once, so that the integral shows a full '8' in every digit
position. Then the row of 8s is read once for its layout, its four corners are taken from its
outer edges (lines fitted robustly to the outermost ink), and a homography maps the row to a
fixed-size upright image, ``CELL_HEIGHT`` pixels high, with the digit cells where the reading put
them. From then on each frame is warped by that homography and every segment is sampled where it
lies; a segment is lit when it is brighter than halfway between its level in the integral (lit)
and the ground's. The lit segments are compared with the digit templates (the landed method), or
the cell's ink is named by its skeleton (the hovering method, :mod:`aeromap.digits.skeleton`).

Frames: *image* pixels (x right, y down) of the frame read; *canonical* pixels of the rectified
row, (0, 0) at its top-left corner, the row's height ``CELL_HEIGHT``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from aeromap.digits.image import GLYPH_BITS, GLYPH_CHARS, SAMPLE_BOXES, Reading
from aeromap.digits.skeleton import classify

#: Height of the rectified row in canonical pixels.
CELL_HEIGHT = 64

@dataclass(frozen=True)
class PanelModel:
    """A display rectified: the image → canonical homography and where each cell and decimal
    point lies (canonical pixels), with the lit level of each segment and the ground's level."""

    homography: np.ndarray          # (3, 3), image pixels → canonical pixels
    size: tuple[int, int]           # canonical width, height
    cells: list[tuple[int, int]]    # x0, x1 of each digit cell
    points: list[bool]              # whether a decimal point position follows each cell
    lit_levels: np.ndarray          # (cells, 8): 7 segments and the point, lit
    ground: float                   # level of the unlit ground between segments


def _line(points: np.ndarray) -> np.ndarray:
    """(a, b, c) of the line a·x + b·y = c fitted to (N, 2) points with a robust (Huber) loss."""
    vx, vy, x0, y0 = cv2.fitLine(points.astype(np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01).ravel()
    return np.array([vy, -vx, vy * x0 - vx * y0])


def _meet(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Where two lines (a, b, c) cross."""
    return np.linalg.solve(np.array([p[:2], q[:2]]), np.array([p[2], q[2]]))


def _quad_of(ink: np.ndarray) -> np.ndarray | None:
    """(4, 2) corners TL, TR, BR, BL of a row of 8s from its outer edges ((H, W) bool ink).

    Four lines are fitted robustly: to the leftmost and rightmost ink of each row (the outer
    edges of segments f, e and b, c; rounded ends left out) and to the topmost and bottommost
    ink of each column along segments a and d. Their crossings are the corners, slant and
    perspective included.
    """
    ys, xs = np.nonzero(ink)
    if len(xs) < 50:
        return None
    top, bottom = ys.min(), ys.max()
    h = bottom - top + 1
    left, right = _extremes(xs, ys)
    middle = (left[:, 1] >= int(top + 0.15 * h)) & (left[:, 1] <= int(bottom - 0.15 * h))
    left, right = left[middle], right[middle]
    tops, bottoms = (v[:, ::-1] for v in _extremes(ys, xs))
    tops = tops[tops[:, 1] <= top + 0.1 * h]
    bottoms = bottoms[bottoms[:, 1] >= bottom - 0.1 * h]
    if min(len(left), len(right), len(tops), len(bottoms)) < 3:
        return None
    lines = [_line(v) for v in (tops, right, bottoms, left)]
    return np.array([_meet(lines[3], lines[0]), _meet(lines[0], lines[1]),
                     _meet(lines[1], lines[2]), _meet(lines[2], lines[3])])


def _extremes(values: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each distinct key, (value, key) rows of the smallest and of the largest value: (K, 2)
    each, keys ascending."""
    order = np.lexsort((values, keys))
    values, keys = values[order], keys[order]
    distinct, first = np.unique(keys, return_index=True)
    last = np.r_[first[1:], len(keys)] - 1
    return np.c_[values[first], distinct], np.c_[values[last], distinct]


def fit_panel(integral: np.ndarray, reading: Reading) -> PanelModel | None:
    """The rectified layout of a display from the integral of a still camera's frames
    ((H, W) uint8, ink bright) and its reading, which must show '8' in every digit cell.

    None when the reading is not a row of 8s or the outline is not a plausible quadrilateral.
    """
    digits = [d for d in reading.digits if d.char != " "]
    if not digits or any(d.char != "8" for d in digits) or reading.quad is None:
        return None
    region = np.zeros(integral.shape, np.uint8)
    centre = reading.quad.mean(axis=0)
    cv2.fillConvexPoly(region, np.round(centre + 1.15 * (reading.quad - centre)).astype(np.int32), 1)
    inside = integral[region.astype(bool)]
    level, _ = cv2.threshold(inside.reshape(1, -1), 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    ink = _main_parts((integral > level) & region.astype(bool))
    quad = _quad_of(ink)
    if quad is None:
        return None
    x0 = min(d.box[0] for d in digits)
    x1 = max(d.box[2] for d in digits)
    height = digits[0].box[3] - digits[0].box[1]
    width = int(round(CELL_HEIGHT * (x1 - x0) / height))
    target = np.float32([[0, 0], [width, 0], [width, CELL_HEIGHT], [0, CELL_HEIGHT]])
    homography = cv2.getPerspectiveTransform(quad.astype(np.float32), target)
    to_canonical = lambda x: int(round((x - x0) / (x1 - x0) * width))
    cells = [(to_canonical(d.box[0]), to_canonical(d.box[2])) for d in digits]
    pad = int(0.5 * CELL_HEIGHT)
    model = PanelModel(homography, (width + pad, CELL_HEIGHT), cells, [d.point for d in digits],
                       np.zeros((len(cells), 8)), 0.0)
    warped = warp(model, integral)
    lit = np.array([_levels(warped, c) for c in cells])
    counters = [_box_mean(warped, c, box) for c in cells for box in SAMPLE_BOXES[7:]]
    return PanelModel(homography, model.size, cells, model.points, lit, float(np.median(counters)))


def _main_parts(ink: np.ndarray) -> np.ndarray:
    """``ink`` without specks: components under 5 % of the largest one's area are dropped."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(ink.astype(np.uint8), connectivity=8)
    if n <= 1:
        return ink
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= 0.05 * areas.max()) + 1
    return np.isin(labels, keep)


def warp(model: PanelModel, image: np.ndarray) -> np.ndarray:
    """(CELL_HEIGHT, width) float32: ``image`` ((H, W), ink bright) rectified to the canonical row."""
    return cv2.warpPerspective(image, model.homography, model.size, flags=cv2.INTER_LINEAR).astype(np.float32)


def _box_mean(warped: np.ndarray, cell: tuple[int, int], box: np.ndarray) -> float:
    """Mean of ``warped`` over a sampling box (u0, u1, v0, v1 in the cell) of ``cell``."""
    u0, u1, v0, v1 = box
    x0, x1 = cell
    w = x1 - x0
    xa, xb = int(x0 + u0 * w), max(int(x0 + u1 * w), int(x0 + u0 * w) + 1)
    ya, yb = int(v0 * CELL_HEIGHT), max(int(v1 * CELL_HEIGHT), int(v0 * CELL_HEIGHT) + 1)
    patch = warped[ya:yb, max(xa, 0):min(xb, warped.shape[1])]
    return float(patch.mean()) if patch.size else 0.0


#: The decimal point's sampling box, relative to its cell (u beyond 1: in the gap to the next).
_POINT = np.array([1.02, 1.3, 0.84, 1.0])


def _levels(warped: np.ndarray, cell: tuple[int, int]) -> np.ndarray:
    """(8,) mean levels of the 7 segments and the decimal point of one cell."""
    return np.array([_box_mean(warped, cell, b) for b in SAMPLE_BOXES[:7]] + [_box_mean(warped, cell, _POINT)])


def read_panel(model: PanelModel, image: np.ndarray, method: str = "templates") -> tuple[str, float]:
    """The reading of one frame ((H, W) uint8, ink bright) through ``model``, and a confidence.

    Each segment is lit when above halfway between its lit level and the ground; no segment lit
    is a blank. ``method`` "templates": the lit segments are matched to the nearest template
    (one segment off is tolerated at half the confidence; more give '?'); "skeleton": the cell's
    ink (above the same halfway level) is named by its skeleton (:mod:`aeromap.digits.skeleton`).
    """
    warped = warp(model, image)
    text, confidence = "", 1.0
    for cell, has_point, lit_level in zip(model.cells, model.points, model.lit_levels):
        levels = _levels(warped, cell)
        half = (lit_level - model.ground) / 2.0
        margin = (levels - model.ground - half) / np.maximum(half, 1e-6)   # > 0: lit
        lit = margin[:7] > 0
        if not lit.any():
            text += " "
            confidence = min(confidence, float(np.clip(-margin[:7].max(), 0, 1)))
            continue
        point = "." if has_point and margin[7] > 0 else ""
        if method == "skeleton":
            margin_px = (cell[1] - cell[0]) // 5
            strip = warped[:, max(cell[0] - margin_px, 0):cell[1] + margin_px]
            ink = strip > model.ground + float(np.median(half[:7]))
            char, conf = classify(ink)
            text, confidence = text + char + point, min(confidence, conf)
            continue
        errors = (lit != GLYPH_BITS).sum(axis=1)
        best = int(np.argmin(errors))
        ties = [i for i in np.flatnonzero(errors == errors[best]) if GLYPH_CHARS[i] != GLYPH_CHARS[best]]
        if errors[best] > 1 or ties:
            return text + "?", 0.0
        text += GLYPH_CHARS[best] + point
        conf = float(np.clip(np.abs(margin[:7]).min(), 0, 1)) * (0.5 if errors[best] else 1.0)
        confidence = min(confidence, conf)
    return text.strip(), confidence
