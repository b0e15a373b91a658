"""Reading seven-segment displays in one image: find the digit row, deskew it, decode each digit.

Image frame: pixel (x, y), x right, y down, origin at the top-left pixel's corner. A *cell* is one
digit's box in the deskewed row, normalised to u, v ∈ [0, 1] (u right, v down).

The reader makes no assumption about where the display is: ink (segments darker than their
surroundings on an LCD, brighter on an LED panel) is found by a morphological top-hat at the scale
of the segment strokes, connected into components, and the components are grouped into rows of
digit-shaped clusters. Each row is deskewed by the shear that makes its digits narrowest, and
each digit cell is sampled where the seven segments lie. Lit and unlit segments are told apart
per cell (Otsu over its stroke response), so the faint unlit segments of an LCD do not count.
Photos with a display somewhere in them are also read in each candidate display window.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

#: Segment order a (top), b (top right), c (bottom right), d (bottom), e (bottom left),
#: f (top left), g (middle); a code is the bit mask Σ 2^i over the lit segments i.
SEGMENTS = "abcdefg"
_SHAPES = {
    "0": ["abcdef"], "1": ["bc"], "2": ["abdeg"], "3": ["abcdg"], "4": ["bcfg"],
    "5": ["acdfg"], "6": ["acdefg", "cdefg"], "7": ["abc", "abcf"], "8": ["abcdefg"],
    "9": ["abcdfg", "abcfg"], "-": ["g"],
}


def code_of(segments: str) -> int:
    """Bit mask of a string of segment letters."""
    return sum(1 << SEGMENTS.index(s) for s in segments)


#: Code → character for every shape a display uses (with the common variants of 6, 7 and 9).
GLYPHS: dict[int, str] = {code_of(s): ch for ch, shapes in _SHAPES.items() for s in shapes}

#: Where each segment lies in a cell: (u0, u1, v0, v1) sampling boxes, in segment order.
SAMPLE_BOXES = np.array([
    (0.30, 0.70, 0.00, 0.16),   # a
    (0.72, 1.00, 0.16, 0.42),   # b
    (0.72, 1.00, 0.58, 0.84),   # c
    (0.30, 0.70, 0.84, 1.00),   # d
    (0.00, 0.28, 0.58, 0.84),   # e
    (0.00, 0.28, 0.16, 0.42),   # f
    (0.30, 0.70, 0.42, 0.58),   # g
    (0.32, 0.68, 0.21, 0.37),   # upper counter: no segment crosses it
    (0.32, 0.68, 0.63, 0.79),   # lower counter
])


@dataclass(frozen=True)
class Digit:
    """One decoded cell: its character ('?' when the code is no digit), segment levels and box."""

    char: str
    levels: np.ndarray          # (7,) float, ink fraction of each segment's sampling box
    lit: np.ndarray             # (7,) bool
    box: tuple[int, int, int, int]  # x0, y0, x1, y1 in the deskewed row image
    point: bool = False         # a decimal point follows this digit


@dataclass(frozen=True)
class Reading:
    """What one image shows: the text ('.' for the decimal point), a confidence in [0, 1]."""

    text: str
    confidence: float
    digits: list[Digit] = field(default_factory=list)
    quad: np.ndarray | None = None   # (4, 2) image corners of the digit row: TL, TR, BR, BL

    @property
    def valid(self) -> bool:
        return any(c.isdigit() for c in self.text) and "?" not in self.text


NO_READING = Reading("", 0.0)


# --------------------------------------------------------------------------- ink


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 grey levels of a grey or BGR image."""
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


#: A stroke stands out by at least this fraction of the strongest response around it (within
#: the top-hat kernel), so faint displays beside strong print still get their strokes.
LOCAL = 0.5


def ink_response(gray: np.ndarray, dark_ink: bool, stroke: float | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """How much each pixel stands out as a stroke, and the strokes: ((H, W) uint8, (H, W) bool).

    Strokes are darker (LCD, ``dark_ink``) or brighter (LED) than their surroundings. A top-hat
    removes the background and its gradients but keeps any stroke narrower than its kernel:
    three times ``stroke`` (pixels) when the stroke width is known, else a third of the image's
    smaller side. A pixel is a stroke where its response exceeds Otsu's split of the whole
    response or ``LOCAL`` × the strongest response within the kernel around it, if lower.
    """
    k = int(3 * stroke) if stroke else min(gray.shape) // 3
    k = max(k, 9) | 1
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
    op = cv2.MORPH_BLACKHAT if dark_ink else cv2.MORPH_TOPHAT
    response = cv2.morphologyEx(cv2.GaussianBlur(gray, (3, 3), 0), op, kernel)
    level, _ = cv2.threshold(response, 0, 1, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    floor = 12   # grey levels: below this there is no stroke, only noise
    local = cv2.dilate(response, kernel).astype(np.float32) * LOCAL
    ink = (response > np.maximum(np.minimum(local, level), floor)).astype(np.uint8)
    thin = max(3, int(0.3 * stroke)) if stroke else 3
    ink = cv2.morphologyEx(ink, cv2.MORPH_OPEN, np.ones((thin, thin), np.uint8)).astype(bool)
    return response, ink & ~_long_runs(ink)


def _long_runs(ink: np.ndarray) -> np.ndarray:
    """(H, W) bool: ink in horizontal runs longer than 40 % of the width and than the height, or
    vertical runs longer than 92 % of the height: a display's frame and bezel, never a segment
    of a row of digits (a segment is shorter than the digit is tall).
    Found at half resolution (it is only a mask of a few long lines)."""
    h, w = ink.shape
    mask = cv2.resize(ink.astype(np.uint8), ((w + 1) // 2, (h + 1) // 2),
                      interpolation=cv2.INTER_NEAREST)
    rows = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((1, max(int(0.2 * w), int(0.5 * h), 3)), np.uint8))
    cols = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((max(int(0.46 * h), 3), 1), np.uint8))
    runs = cv2.dilate(rows | cols, np.ones((3, 3), np.uint8))
    return cv2.resize(runs, (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)


def slant_of(ink: np.ndarray, max_shear: float = 0.35, step: float = 0.01) -> float:
    """The shear s (x' = x + s·(y − y_mid)) that makes the ink's column profile sharpest, to
    ``step``: sought on a coarse grid, then around its best.

    Italic seven-segment glyphs lean by 5–12°; undoing the lean makes each digit's vertical
    segments upright and the gaps between digits empty columns.
    """
    ys, xs = np.nonzero(ink)
    if len(xs) < 20:
        return 0.0
    if len(xs) > 5000:     # a sample of the ink is enough
        pick = np.random.default_rng(0).choice(len(xs), 5000, replace=False)
        ys, xs = ys[pick], xs[pick]
    dy = ys - ink.shape[0] / 2.0
    offset = int(np.ceil(max_shear * ink.shape[0])) + 1

    def sharpness(s: float) -> float:
        return float(np.square(np.bincount(np.round(xs + s * dy).astype(np.int64) + offset)
                               .astype(np.float64)).sum())

    coarse = np.arange(-max_shear, max_shear + 1e-9, 4 * step)
    best = float(max(coarse, key=sharpness))
    return float(max(np.arange(best - 3 * step, best + 3.5 * step, step), key=sharpness))


def shear(image: np.ndarray, s: float) -> tuple[np.ndarray, int]:
    """``image`` sheared by x' = x + s·(y − H/2) + pad, widened by ``pad`` columns on each side.

    Returns the sheared image and ``pad`` (nearest neighbour, zeros outside).
    """
    h, w = image.shape[:2]
    pad = int(np.ceil(abs(s) * h / 2.0)) + 1
    m = np.float32([[1, s, pad - s * h / 2.0], [0, 1, 0]])
    return cv2.warpAffine(image, m, (w + 2 * pad, h), flags=cv2.INTER_NEAREST, borderValue=0), pad


# --------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class Box:
    """Axis-aligned box in pixels, half-open: x0 ≤ x < x1, y0 ≤ y < y1."""

    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def w(self) -> int:
        return self.x1 - self.x0

    @property
    def h(self) -> int:
        return self.y1 - self.y0

    @property
    def corners(self) -> np.ndarray:
        """(4, 2) corners TL, TR, BR, BL (pixels)."""
        return np.array([[self.x0, self.y0], [self.x1, self.y0], [self.x1, self.y1], [self.x0, self.y1]], float)


def components(ink: np.ndarray, min_area: int) -> list[Box]:
    """Boxes of the 8-connected ink components that can be segments or glyphs: at least
    ``min_area`` pixels, not line-like (length ≤ 10 × width: frames, edges) and filling at least
    15 % of their box (not scribbles or glare outlines) and at most half as wide as the image
    (not a frame)."""
    n, _, stats, _ = cv2.connectedComponentsWithStats(ink.astype(np.uint8), connectivity=8)
    return [Box(int(x), int(y), int(x + w), int(y + h))
            for x, y, w, h, area in stats[1:]
            if area >= min_area and max(w, h) <= 10 * min(w, h) and area >= 0.15 * w * h
            and w <= 0.5 * ink.shape[1]]


def _same_digit(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Which boxes are segments of one digit, for (N, 1, 4) and (1, M, 4) arrays of x0, y0, x1, y1:
    an (N, M) bool. Segments of one digit: their columns overlap (digits of a deskewed row do not)
    and their rows are close together, or their rows overlap and only a segment gap lies between
    them (over half the lower one's height). Distances scale with the smaller box, so a large box
    does not reach far for small ones."""
    aw, ah = a[..., 2] - a[..., 0], a[..., 3] - a[..., 1]
    bw, bh = b[..., 2] - b[..., 0], b[..., 3] - b[..., 1]
    overlap = np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0])
    gap = np.maximum(a[..., 1], b[..., 1]) - np.minimum(a[..., 3], b[..., 3])
    size = np.minimum(np.maximum(ah, aw), np.maximum(bh, bw))
    stacked = (overlap > 0.15 * np.minimum(aw, bw)) & (gap <= 0.35 * size)
    return stacked | ((gap < -0.5 * np.minimum(ah, bh)) & (-overlap <= 0.05 * size))


def glyph_boxes(parts: list[Box]) -> list[Box]:
    """Merge segment components into glyph boxes: the boxes of the groups of components linked
    by chains of :func:`_same_digit` pairs. Merged boxes are not compared again, so a frame or a
    streak of glare beside one digit cannot grow into its neighbours."""
    if not parts:
        return []
    boxes = np.array([(b.x0, b.y0, b.x1, b.y1) for b in parts], np.int64)
    n, labels = connected_components(csr_matrix(_same_digit(boxes[:, None], boxes[None])),
                                      directed=False)
    merged = []
    for k in range(n):
        group = boxes[labels == k]
        merged.append(Box(*map(int, (*group[:, :2].min(axis=0), *group[:, 2:].max(axis=0)))))
    return merged


def _next_in_row(a: Box, b: Box) -> bool:
    """Whether glyph ``b`` can follow glyph ``a`` (left to right) in a row of digits: they overlap
    by 75 % of the smaller's height, differ by at most 25 % in height (perspective makes a
    row's far end smaller), and the gap between them is under twice the height."""
    overlap = min(a.y1, b.y1) - max(a.y0, b.y0)
    return (b.x0 >= a.x1 - 0.1 * a.w and b.x0 - a.x1 <= 2.0 * max(a.h, b.h)
            and overlap >= 0.75 * min(a.h, b.h) and 0.8 <= b.h / a.h <= 1.25)


def digit_rows(glyphs: list[Box]) -> list[list[Box]]:
    """Every row of digit-shaped glyphs, each left to right, in the order of their leftmost seeds.

    Digit-shaped: at least 8 px tall, width 8–95 % of the height. A row grows from each glyph to
    the nearest one on either side that can neighbour it (:func:`_next_in_row`); rows grown from
    different glyphs may be the same row.
    """
    shaped = sorted((g for g in glyphs if g.h >= 8 and 0.08 * g.h <= g.w <= 0.95 * g.h), key=lambda g: g.x0)
    rows = []
    for seed in shaped:
        row = [seed]
        while nxt := [g for g in shaped if _next_in_row(row[-1], g)]:
            row.append(min(nxt, key=lambda g: g.x0))
        while prev := [g for g in shaped if _next_in_row(g, row[0])]:
            row.insert(0, max(prev, key=lambda g: g.x1))
        rows.append(row)
    return rows


def digit_row(glyphs: list[Box]) -> list[Box]:
    """The row of digit-shaped glyphs (:func:`digit_rows`) with the most height in it. Text
    around a display (labels, units) is smaller."""
    return max(digit_rows(glyphs), key=lambda row: sum(g.h for g in row), default=[])


# --------------------------------------------------------------------------- cells


def _cut(inside: np.ndarray, g: Box, x: int) -> bool:
    """Whether column ``x`` beside glyph ``g`` leaves the photo (the glyph is cut by its edge)."""
    return x < 0 or x >= inside.shape[1] or not inside[g.y0:g.y1, x].all()


@dataclass(frozen=True)
class Cell:
    """Where one digit may stand: its box, whether its glyph is cut by the photo's edge (segments
    outside are then unknown, not unlit), whether it was only inferred from the pitch, and for a
    narrow glyph (a '1', or a digit missing segments) the box with the glyph at its other side."""

    box: Box
    cut: bool = False
    inferred: bool = False
    other: Box | None = None


def cells_of(row: list[Box], inside: np.ndarray) -> list[Cell]:
    """One full-size cell per glyph of a row, plus inferred cells where the row's pitch leaves room
    for a digit that made no glyph (too faint, or merged with glare) and one past each end.

    Narrow glyphs (a '1') stand in the right part of their cell; glyphs cut by the photo's left or
    right edge are widened away from it. ``inside``: (H, W) bool, the part of the deskewed image
    that lies in the photo.
    """
    top = int(np.median([g.y0 for g in row]))
    bottom = int(np.median([g.y1 for g in row]))
    wide = max(g.w for g in row)
    w = int(np.median([g.w for g in row if g.w > 0.6 * wide]))
    if wide < 0.35 * (bottom - top):
        w = int(0.55 * (bottom - top))      # only narrow glyphs ('1's): a digit's usual width
    cells = []
    for g in row:
        x0, x1 = g.x0, g.x1
        cut_left, cut_right = _cut(inside, g, g.x0 - 2), _cut(inside, g, g.x1 + 1)
        other = None
        if g.w < 0.8 * w:
            if cut_left:
                x0 = x1 - w
            elif cut_right:
                x1 = x0 + w
            else:
                left, right = Box(g.x0, top, g.x0 + w, bottom), Box(g.x1 - w, top, g.x1, bottom)
                first, other = (left, right) if g.w >= 0.45 * w else (right, left)
                x0, x1 = first.x0, first.x1     # a very narrow '1' stands in the right part
        cells.append(Cell(Box(x0, top, x1, bottom), cut_left or cut_right, False, other))
    steps = np.diff([c.box.x1 for c in cells])
    pitch = _pitch(steps[steps > 0.8 * w]) or 1.25 * w
    cells = _snap(cells, [g.w >= 0.8 * w for g in row], pitch)
    out: list[Cell] = [Cell(Box(cells[0].box.x1 - int(pitch) - w, top, cells[0].box.x1 - int(pitch), bottom),
                            True, True)]
    for a, b in zip(cells, cells[1:] + [None]):
        out.append(a)
        right = a.box.x1 + pitch
        limit = b.box.x1 - 0.5 * pitch if b else right + 1
        while right <= limit:
            out.append(Cell(Box(int(right) - w, top, int(right), bottom), b is None, True))
            right += pitch
    return out


def _snap(cells: list[Cell], whole: list[bool], pitch: float) -> list[Cell]:
    """``cells`` with those of narrow glyphs (not ``whole``: a '1', or a digit with segments
    missing, placed by guess) moved onto the grid of right edges, spaced ``pitch``, that the
    cells of whole glyphs span, when they are within 40 % of a pitch of it."""
    anchors = [c.box.x1 for c, ok in zip(cells, whole) if ok and not c.cut]
    if not anchors:
        return cells
    base = anchors[0]
    offset = float(np.median([(x - base) - pitch * round((x - base) / pitch) for x in anchors]))
    out = []
    for c, ok in zip(cells, whole):
        grid = base + offset + pitch * round((c.box.x1 - base - offset) / pitch)
        shift = int(round(grid - c.box.x1))
        if not ok and not c.cut and abs(shift) <= 0.4 * pitch:
            moved = Box(c.box.x0 + shift, c.box.y0, c.box.x1 + shift, c.box.y1)
            c = Cell(moved, c.cut, c.inferred, c.other)
        out.append(c)
    return out


def _pitch(steps: np.ndarray) -> float:
    """The distance between neighbouring digits, from the distances between consecutive glyphs
    of a row (some of which may span a missing digit or two); 0 without any."""
    if not len(steps):
        return 0.0
    return float(np.median(steps / np.maximum(np.round(steps / steps.min()), 1)))


# --------------------------------------------------------------------------- decoding

#: A segment is lit when this fraction of its sampling box is ink…
LIT = 0.25
#: …and more than this fraction of the fullest segment of its cell (a glow or an edge of a lit
#: segment reaching into a neighbour's box fills much less).
RELATIVE = 0.4
#: A lit segment fills about this much of its box or more, an unlit one this little or less.
FULL, EMPTY = 0.55, 0.05
#: Two characters with as many mismatching segments are told apart when the levels differ from
#: one's segments by this much less (summed over the segments) than from the other's.
TIE = 0.3
#: A cell holds a digit when its strongest response reaches this fraction of the row's.
BLANK = 0.4


def segment_levels(response: np.ndarray, inside: np.ndarray, cell: Cell) -> tuple[np.ndarray, float]:
    """(9,) fraction of each segment's sampling box of ``cell`` that is ink (then of its two
    counters, which hold no segment), and the cell's strongest response (its 95th percentile).

    Ink is split from ground by Otsu on the cell's own response, so a digit fainter than its
    neighbours or under glare is read on its own terms. In an inferred cell, a horizontal segment
    whose ink runs on beside the cell is glare, not a segment. Where a box is mostly outside the photo
    (``inside``, as in :func:`cells_of`): NaN (unknown) in a cut cell, 0 (unlit) in a whole one.
    """
    levels = np.full(len(SAMPLE_BOXES), np.nan if cell.cut else 0.0)
    inferred, cell = cell.inferred, cell.box
    top, bottom = max(cell.y0, 0), min(cell.y1, response.shape[0])
    left, right = max(cell.x0, 0), min(cell.x1, response.shape[1])
    seen_here = inside[top:bottom, left:right]
    patch = response[top:bottom, left:right]
    if seen_here.sum() < 16:
        return levels, 0.0
    level, _ = cv2.threshold(patch[seen_here].reshape(1, -1), 0, 1,
                             cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    ink = (patch > level) & seen_here
    for i, (u0, u1, v0, v1) in enumerate(SAMPLE_BOXES):
        x0, x1 = cell.x0 + u0 * cell.w, cell.x0 + u1 * cell.w
        y0, y1 = cell.y0 + v0 * cell.h, cell.y0 + v1 * cell.h
        xa, xb = max(int(round(x0)), left) - left, min(int(round(x1)), right) - left
        ya, yb = max(int(round(y0)), top) - top, min(int(round(y1)), bottom) - top
        seen = seen_here[ya:yb, xa:xb].sum() if xb > xa and yb > ya else 0
        if seen >= 0.5 * (x1 - x0) * (y1 - y0):
            levels[i] = ink[ya:yb, xa:xb].sum() / seen
    for i in (0, 3, 6) if inferred else ():     # a, d, g where no glyph vouches for a digit
        if _runs_out(response, level, cell, SAMPLE_BOXES[i][2:]):
            levels[i] = 0.0
    return levels, float(np.percentile(patch[seen_here], 95))


def _runs_out(response: np.ndarray, level: float, cell: Box, rows: np.ndarray) -> bool:
    """Whether ink (``response`` above ``level``) at a horizontal segment's rows (v0, v1 of the
    cell) runs on through the gap beside the cell on either side: glare or a frame crossing it,
    not a segment, which ends within its cell."""
    y0, y1 = int(cell.y0 + rows[0] * cell.h), int(cell.y0 + rows[1] * cell.h)
    for u0, u1 in ((-0.15, -0.03), (1.03, 1.15)):
        x0, x1 = max(int(cell.x0 + u0 * cell.w), 0), min(int(cell.x0 + u1 * cell.w), response.shape[1])
        box = response[max(y0, 0):y1, x0:x1] > level
        if box.size and box.mean() >= 0.35:
            return True
    return False


#: (glyphs, 7) bool: the lit segments of each glyph, in the order of :data:`GLYPHS`…
GLYPH_BITS = np.array([[(code >> i) & 1 for i in range(7)] for code in GLYPHS], bool)
#: …and its character.
GLYPH_CHARS = list(GLYPHS.values())


def decode(levels: np.ndarray, strength: float, reference: float) -> tuple[str, float]:
    """The character whose segments best match, and a confidence in [0, 1].

    ``levels``: (9,) ink fractions of the segments and counters (NaN: unknown, matches anything);
    a segment is lit above ``LIT`` and ``RELATIVE`` × the fullest segment's fraction;
    ``strength``: the cell's strongest response, ``reference``: the row's typical one. A cell
    below ``BLANK × reference`` is blank (' '), and so is one with fewer than four segments in the
    photo (confidence 0.5: a digit may be hidden there). One mismatching segment is tolerated at a
    confidence cost; more give '?', and so do two characters as near by their mismatches and
    within ``TIE`` of each other by their summed level differences.
    """
    if strength < BLANK * reference:
        return " ", 1.0 - strength / (BLANK * reference)
    counters = levels[7:][~np.isnan(levels[7:])]
    if np.max(counters, initial=0.0) > FULL:
        return "?", 0.0      # a counter as full as a lit segment: not a digit
    levels = levels[:7]
    known = ~np.isnan(levels)
    if known.sum() < 4:
        return " ", 0.5      # the cell lies mostly outside the photo: what is there is unseen
    threshold = max(LIT, RELATIVE * np.nanmax(levels))
    lit = np.where(known, levels > threshold, False)
    errors = ((lit != GLYPH_BITS) & known).sum(axis=1)
    distance = np.where(known, np.abs(GLYPH_BITS - np.clip(np.nan_to_num(levels), 0, 1)), 0).sum(axis=1)
    order = np.lexsort((distance, errors))
    best = order[0]
    rivals = [o for o in order[1:] if GLYPH_CHARS[o] != GLYPH_CHARS[best]]
    runner = rivals[0] if rivals else None
    tied = runner is not None and errors[runner] == errors[best] and \
        distance[runner] - distance[best] < TIE
    if errors[best] > 1 or tied:
        return "?", 0.0
    v = levels[known]
    margins = np.where(v > threshold, (v - threshold) / max(FULL - threshold, 0.05),
                       (threshold - v) / (threshold - EMPTY))
    margins = np.concatenate([margins, (LIT - counters) / (LIT - EMPTY)])   # ink in a counter
    return GLYPH_CHARS[best], float(np.clip(margins.min(), 0, 1)) * (0.5 if errors[best] else 1.0)


# --------------------------------------------------------------------------- reading


def _points(parts: list[Box], cells: list[Box], ink: np.ndarray, inside: np.ndarray) -> list[bool]:
    """For each cell, whether the decimal point follows it: the largest solid, squarish blob on
    the baseline in the gap between two cells (or after the last), clear of the photo's edge. A
    display shows at most one point; smaller or hollow blobs there are bits of unlit segments or
    dirt.
    ``ink``, ``inside``: (H, W) bool in the frame of the boxes."""
    bottom = cells[0].y1
    h = bottom - cells[0].y0
    follows = [False] * len(cells)
    best, best_area = -1, 0.0
    for p in parts:
        if _cut(inside, p, p.x0 - 2) or _cut(inside, p, p.x1 + 1):
            continue
        long, short = max(p.w, p.h), min(p.w, p.h)
        small = long <= 0.25 * h and short >= 0.05 * h and long <= 2 * short
        on_base = bottom - 0.2 * h <= p.y1 <= bottom + 0.2 * h
        area = float(ink[p.y0:p.y1, p.x0:p.x1].sum())
        if not (small and on_base) or area < 0.6 * p.w * p.h or area <= best_area:
            continue
        for i, c in enumerate(cells):
            nxt = cells[i + 1].x0 if i + 1 < len(cells) else c.x1 + 0.6 * c.w
            if c.x1 - 0.15 * c.w <= p.x0 and p.x1 <= max(nxt, c.x1) + 0.05 * c.w:
                best, best_area = i, area
                break
    if best >= 0:
        follows[best] = True
    return follows


def _find_row(parts: list[Box], height: int) -> list[Box]:
    """The row of digits among the ink components of an image ``height`` pixels tall.

    Specks (dirt, glare, unlit segments) can chain the glyphs of a whole display into one box, so
    the row is also sought among the components at least 8 % of the image tall, and the taller
    row wins. The row is then sought again among the components of at least 20 % of its height,
    which leaves out decimal points and labels beside the digits.
    """
    best: list[Box] = []
    for least in (0.0, 0.08 * height):
        row = digit_row(glyph_boxes([p for p in parts if max(p.w, p.h) >= least]))
        if sum(g.h for g in row) > sum(g.h for g in best):
            best = row
    if not best:
        return []
    h = float(np.median([g.h for g in best]))
    return digit_row(glyph_boxes([p for p in parts if max(p.w, p.h) >= 0.2 * h]))


def read_strokes(response: np.ndarray, ink: np.ndarray) -> Reading:
    """Read the largest row of digits from a stroke response and its strokes (as returned by
    :func:`ink_response`; image frame)."""
    s = slant_of(ink)
    ink_s, pad = shear(ink.astype(np.uint8), s)
    response_s, _ = shear(response, s)
    inside = shear(np.ones_like(ink, np.uint8), s)[0].astype(bool)
    parts = components(ink_s, max(4, ink.size // 20000))
    row = _find_row(parts, ink.shape[0])
    if not row:
        return NO_READING
    h = float(np.median([g.h for g in row]))
    cells, levels, decoded = _decode_cells(response_s, inside, cells_of(row, inside))
    boxes = [c.box for c in cells]
    dots = [p for p in parts if max(p.w, p.h) < 0.3 * h]
    points = _points(dots, boxes, ink_s.astype(bool), inside)
    digits = [Digit(ch, v[:7], v[:7] > LIT, (c.x0, c.y0, c.x1, c.y1), pt)
              for (ch, _), v, c, pt in zip(decoded, levels, boxes, points)]
    text = "".join(d.char + ("." if d.point and d.char.isdigit() else "") for d in digits).strip()
    confidence = float(min(c for ch, c in decoded))
    return Reading(text, confidence, digits, _row_quad(boxes, s, pad, ink.shape[0]))


def _decode_cells(response: np.ndarray, inside: np.ndarray, cells: list[Cell]
                  ) -> tuple[list[Cell], list[np.ndarray], list[tuple[str, float]]]:
    """Decode the cells of a row (deskewed frame, as in :func:`segment_levels`): the cells kept,
    their (9,) levels and their (character, confidence).

    A narrow glyph's cell is tried with the glyph at either side; an inferred cell is kept only
    when it holds a confident digit, and of two overlapping cells the better decoded one.
    """
    sampled = [segment_levels(response, inside, c) for c in cells]
    levels = [v for v, _ in sampled]
    reference = float(np.percentile([st for (_, st), c in zip(sampled, cells) if not c.inferred], 75))
    decoded = [decode(v, st, reference) for v, st in sampled]
    for i, c in enumerate(cells):
        if c.other is not None:
            v, st = segment_levels(response, inside, Cell(c.other))
            alt = decode(v, st, reference)
            if (alt[0].isdigit(), alt[1]) > (decoded[i][0].isdigit(), decoded[i][1]):
                cells[i], levels[i], decoded[i] = Cell(c.other), v, alt
    kept = [i for i, (c, (ch, conf)) in enumerate(zip(cells, decoded))
            if not c.inferred or (ch.isdigit() and conf >= 0.4)]
    kept = _drop_overlapping(kept, cells, decoded)
    return [cells[i] for i in kept], [levels[i] for i in kept], [decoded[i] for i in kept]


def _drop_overlapping(kept: list[int], cells: list[Cell], decoded: list[tuple[str, float]]) -> list[int]:
    """Of two cells overlapping by more than 15 % of their width (a scribble or glare beside a
    digit), keep the better decoded one."""
    out: list[int] = []
    for i in kept:
        if out and cells[out[-1]].box.x1 - cells[i].box.x0 > 0.15 * cells[i].box.w:
            rank = lambda j: (decoded[j][0].isdigit(), decoded[j][1])
            if rank(i) > rank(out[-1]):
                out[-1] = i
            continue
        out.append(i)
    return out


def _row_quad(cells: list[Box], s: float, pad: int, height: int) -> np.ndarray:
    """(4, 2) image corners (TL, TR, BR, BL) of the deskewed row spanned by ``cells``."""
    x0, x1 = cells[0].x0, cells[-1].x1
    y0, y1 = cells[0].y0, cells[0].y1
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
    corners[:, 0] -= pad - s * height / 2.0 + s * corners[:, 1]
    return corners


def panels(gray: np.ndarray) -> list[Box]:
    """Candidate display windows in an image ((H, W) uint8; boxes in its pixels): large,
    box-shaped regions lighter or darker than their surroundings (Otsu, then a closing that fills
    the digits), found at a scale of at most 320 pixels. Each is shrunk by 3 % on every side to
    leave its frame out."""
    f = min(1.0, 320.0 / max(gray.shape))
    small = cv2.resize(gray, None, fx=f, fy=f, interpolation=cv2.INTER_AREA) if f < 1 else gray
    h, w = small.shape
    _, light = cv2.threshold(cv2.GaussianBlur(small, (5, 5), 0), 0, 1,
                             cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    k = max(3, min(h, w) // 12) | 1
    return [Box(*(int(round(v / f)) for v in (b.x0, b.y0, b.x1, b.y1)))
            for ground in (light, 1 - light)
            for b in _boxy_regions(cv2.morphologyEx(ground, cv2.MORPH_CLOSE,
                                                    np.ones((k, k), np.uint8)))]


def _boxy_regions(mask: np.ndarray) -> list[Box]:
    """Boxes of the 4-connected regions of ``mask`` ((H, W) uint8) that fill 60 % of their box,
    cover 4–90 % of the image and are 1–10 times as wide as tall, shrunk by 3 % on each side."""
    h, w = mask.shape
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=4)
    out = []
    for x, y, bw, bh, area in stats[1:]:
        if area >= 0.04 * h * w and area >= 0.6 * bw * bh and 1.0 <= bw / bh <= 10 and area < 0.9 * h * w:
            mx, my = int(0.03 * bw), int(0.03 * bh)
            out.append(Box(int(x) + mx, int(y) + my, int(x + bw) - mx, int(y + bh) - my))
    return out


def read_image(image: np.ndarray, polarity: str = "auto") -> Reading:
    """Read a seven-segment display in an image ((H, W) grey or (H, W, 3) BGR uint8).

    The whole image and every candidate display window in it (:func:`panels`) are read, with
    ``polarity`` "dark" (LCD: dark segments on a light ground), "bright" (LED) or "auto" (both);
    the most plausible reading is kept. Its quad is in the image's pixels.
    """
    gray = to_gray(image)
    choices = {"dark": [True], "bright": [False], "auto": [True, False]}[polarity]
    best = NO_READING
    small, scale = _working(gray)
    windows = [Box(0, 0, gray.shape[1], gray.shape[0])]
    windows += [Box(*(int(round(v / scale)) for v in (b.x0, b.y0, b.x1, b.y1))) for b in panels(small)]
    for dark in choices:
        for win in windows:
            reading = _read_window(gray[win.y0:win.y1, win.x0:win.x1], dark)
            if _score(reading) > _score(best):
                quad = None if reading.quad is None else reading.quad + (win.x0, win.y0)
                best = Reading(reading.text, reading.confidence, reading.digits, quad)
    return best


def _working(gray: np.ndarray) -> tuple[np.ndarray, float]:
    """The image at the working scale (longer side ≤ 960 px, height ≥ 120 px) and that scale."""
    scale = min(1.0, 960.0 / max(gray.shape))
    if gray.shape[0] * scale < 120:
        scale = 120.0 / gray.shape[0]
    if scale == 1.0:
        return gray, 1.0
    return cv2.resize(gray, None, fx=scale, fy=scale,
                      interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC), scale


def _read_window(gray: np.ndarray, dark_ink: bool) -> Reading:
    """Read one window of an image at the working scale; the quad in the window's pixels."""
    small, scale = _working(gray)
    r = _read_two_pass(small, dark_ink)
    return r if r.quad is None else Reading(r.text, r.confidence, r.digits, r.quad / scale)


def _read_two_pass(gray: np.ndarray, dark_ink: bool) -> Reading:
    """Read once with a kernel for any stroke (for digits filling the window, then for digits
    half that tall, whose kernel leaves out more shading) at half resolution, which is enough to
    find the digits' height, then again at full resolution with a kernel for the strokes found."""
    half = gray
    if min(gray.shape) >= 240:
        half = cv2.resize(gray, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    for stroke in (None, min(half.shape) / 18.0):
        first = read_strokes(*ink_response(half, dark_ink, stroke))
        if first.digits:
            break
    else:
        return first
    scale = gray.shape[0] / half.shape[0]
    h = (first.digits[0].box[3] - first.digits[0].box[1]) * scale
    second = read_strokes(*ink_response(gray, dark_ink, stroke=0.15 * h))
    if first.quad is not None:
        first = Reading(first.text, first.confidence, first.digits, first.quad * scale)
    return max([first, second], key=_score)


def _score(r: Reading) -> float:
    """Ranks readings of one image: each confident digit counts, each unknown cell or blank
    between digits counts against. Any row of digits, even with unknown cells (not
    :attr:`Reading.valid`), ranks above no reading: its quad still shows where the display is."""
    if not r.text:
        return -np.inf
    good = sum(d.char.isdigit() for d in r.digits)
    bad = r.text.count("?") + r.text.count(" ") + r.text.count("-")
    return good - bad + 2 * r.confidence
