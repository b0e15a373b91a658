"""The hovering method: a digit told by the shape of its skeleton, with a decision tree.

When the camera moves, segment boxes may sit a little off the segments; the topology of a
digit's stroke does not: its skeleton's end points, junctions and loops, and where they are.
Each cell (canonical frame of :mod:`aeromap.digits.static`: upright, ``CELL_HEIGHT`` high) is
binarised, thinned (scikit-image), and described by

* the number of end points, junctions and loops (holes: 1 − Euler number of the ink), after
  a closing that bridges the gaps between segments;
* end points and junctions counted in a 3 × 2 grid (top/middle/bottom × left/right);
* the share of skeleton pixels in that grid, and where the loops' centres lie (upper/lower);

and a scikit-learn decision tree, trained once per process on glyphs drawn here (segment
polygons with random thickness, gaps, slant, scale, offset and blur, every digit variant),
names the digit.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
from skimage.measure import euler_number, label, regionprops
from skimage.morphology import skeletonize
from sklearn.tree import DecisionTreeClassifier

from aeromap.digits.image import GLYPHS

#: Cells are described at this size (height, width) in pixels.
SIZE = (48, 28)

_NEIGHBOURS = np.array([[1, 1, 1], [1, 0, 1], [1, 1, 1]], np.uint8)


def features(ink: np.ndarray) -> np.ndarray:
    """(30,) float32 description of one cell's ink ((h, w) bool, upright digit filling it)."""
    cell = cv2.resize(ink.astype(np.uint8), SIZE[::-1], interpolation=cv2.INTER_AREA) > 0
    cell = np.pad(cell, 3)                               # strokes touching the edge still close loops
    cell = cv2.morphologyEx(cell.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)).astype(bool)
    skeleton = skeletonize(cell)
    neighbours = cv2.filter2D(skeleton.astype(np.uint8), -1, _NEIGHBOURS, borderType=cv2.BORDER_CONSTANT)
    ends = skeleton & (neighbours == 1)
    junctions = label(skeleton & (neighbours >= 3))
    holes = [r for r in regionprops(label(~cell, connectivity=1)) if _inside(r.bbox, cell.shape)]
    junction_points = np.zeros_like(skeleton)
    for r in regionprops(junctions):
        y, x = np.round(r.centroid).astype(int)
        junction_points[y, x] = True
    loops_upper = sum(r.centroid[0] < cell.shape[0] / 2 for r in holes)
    return np.concatenate([
        [ends.sum(), junctions.max(), len(holes), 1 - euler_number(cell, connectivity=2),
         loops_upper, len(holes) - loops_upper],
        _grid_counts(ends), _grid_counts(junction_points), _grid_counts(skeleton) / max(skeleton.sum(), 1),
    ]).astype(np.float32)


def _inside(bbox: tuple[int, int, int, int], shape: tuple[int, int]) -> bool:
    """Whether a region's box (r0, c0, r1, c1) touches no edge of the cell (a hole, not ground)."""
    r0, c0, r1, c1 = bbox
    return r0 > 0 and c0 > 0 and r1 < shape[0] and c1 < shape[1]


def _grid_counts(mask: np.ndarray) -> np.ndarray:
    """(6,) pixels of ``mask`` in a 3 × 2 grid, row by row."""
    h, w = mask.shape
    return np.array([mask[r * h // 3:(r + 1) * h // 3, c * w // 2:(c + 1) * w // 2].sum()
                     for r in range(3) for c in range(2)], np.float32)


# --------------------------------------------------------------------------- training glyphs


def _segment_polygons(width: float, height: float, thickness: float, gap: float) -> list[np.ndarray]:
    """The seven segments (in the order of :data:`aeromap.digits.SEGMENTS`, a…g) of an upright
    glyph as hexagons, in a width × height box."""
    t, g = thickness, gap
    half = t / 2
    xl, xr = half, width - half
    yt, ym, yb = half, height / 2, height - half

    def bar(p, q):
        (x0, y0), (x1, y1) = p, q
        if abs(y1 - y0) < 1e-6:      # horizontal
            x0, x1 = x0 + g, x1 - g
            return np.array([[x0, y0], [x0 + half, y0 - half], [x1 - half, y0 - half], [x1, y0],
                             [x1 - half, y0 + half], [x0 + half, y0 + half]])
        y0, y1 = y0 + g, y1 - g
        return np.array([[x0, y0], [x0 + half, y0 + half], [x0 + half, y1 - half], [x0, y1],
                         [x0 - half, y1 - half], [x0 - half, y0 + half]])

    return [bar((xl, yt), (xr, yt)), bar((xr, yt), (xr, ym)), bar((xr, ym), (xr, yb)),
            bar((xl, yb), (xr, yb)), bar((xl, ym), (xl, yb)), bar((xl, yt), (xl, ym)),
            bar((xl, ym), (xr, ym))]


def _render(code: int, rng: np.random.Generator) -> np.ndarray:
    """(h, w) bool: one glyph with random style, as a rectified cell would show it."""
    h, w = SIZE[0] * 4, SIZE[1] * 4
    gw, gh = w * rng.uniform(0.75, 1.0), h * rng.uniform(0.85, 1.0)
    polys = _segment_polygons(gw, gh, rng.uniform(0.1, 0.2) * gh, rng.uniform(0.0, 0.05) * gh)
    shear = rng.uniform(-0.12, 0.12)
    ox, oy = rng.uniform(0, w - gw), rng.uniform(0, h - gh)
    image = np.zeros((h, w), np.uint8)
    for i, poly in enumerate(polys):
        if code >> i & 1:
            p = poly.copy()
            p[:, 0] += ox + shear * (gh / 2 - p[:, 1])
            p[:, 1] += oy
            cv2.fillPoly(image, [np.round(p).astype(np.int32)], 255)
    image = cv2.GaussianBlur(image, (0, 0), rng.uniform(0.5, 6.0))
    return image > rng.uniform(80, 170)


@lru_cache(maxsize=1)
def classifier() -> DecisionTreeClassifier:
    """The decision tree, trained on 80 drawn glyphs per digit shape (deterministic)."""
    rng = np.random.default_rng(0)
    x, y = [], []
    for code, char in GLYPHS.items():
        if not char.isdigit():
            continue
        for _ in range(80):
            x.append(features(_render(code, rng)))
            y.append(char)
    return DecisionTreeClassifier(max_depth=10, min_samples_leaf=3, random_state=0).fit(np.array(x), y)


def classify(ink: np.ndarray) -> tuple[str, float]:
    """The digit a cell's ink ((h, w) bool) shows, and the share of training glyphs in its leaf
    that agree (a confidence in [0, 1])."""
    tree = classifier()
    p = tree.predict_proba(features(ink)[None])[0]
    best = int(np.argmax(p))
    return str(tree.classes_[best]), float(p[best])

