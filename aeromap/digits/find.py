"""Find the reading of a seven-segment display in an uncropped photo, and read it.

Rows of digit-shaped strokes are proposed classically (:mod:`aeromap.digits.image`: top-hat
strokes of either polarity at three stroke scales, grouped into glyphs and rows of glyphs), and
so are the box-shaped windows a display's face makes; every proposal, the rows with a margin, is
read by the learnt recogniser (:mod:`aeromap.digits.recognise`), and the longest sure reading
wins (the most confident if none is sure), once the readings of parts of a longer reading are
left out. The recogniser is the judge, so a row of label letters or a grille that the grouping
took for digits loses to the display's digits (it was trained on rows that read nothing, too).

Image frame: pixel (x, y), x right, y down; boxes as in :class:`aeromap.digits.image.Box`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from aeromap.digits.image import Box, components, digit_rows, glyph_boxes, ink_response, panels, to_gray
from aeromap.digits.recognise import RowReading, read_rows

#: The longer side of the image the strokes are sought in (pixels).
WORK_SIZE = 800
#: Margins around a proposed row, in row heights: (left and right, top and bottom).
MARGIN = (0.35, 0.25)
#: At most this many proposals are read, the tallest rows first.
MAX_PROPOSALS = 24
#: A reading at least this confident hides the readings of the parts of its box.
SURE_ENOUGH = 0.5


@dataclass(frozen=True)
class PhotoReading:
    """The reading found in a photo, its confidence and the box read (image pixels)."""

    text: str
    confidence: float
    box: Box | None


def proposals(gray: np.ndarray) -> list[Box]:
    """Boxes (image pixels) around the rows of digit-like strokes in a (H, W) uint8 image, the
    tallest rows first, margins included, clipped to the image."""
    f = min(1.0, WORK_SIZE / max(gray.shape))
    small = gray if f == 1.0 else cv2.resize(gray, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
    found: dict[tuple[int, int, int, int], float] = {}
    for dark in (True, False):
        for stroke in (None, min(small.shape) / 18.0, min(small.shape) / 40.0):
            _, ink = ink_response(small, dark, stroke)
            glyphs = glyph_boxes(components(ink, max(4, ink.size // 20000)))
            for row in digit_rows(glyphs):
                h = float(np.median([g.h for g in row]))
                x0, x1 = min(g.x0 for g in row), max(g.x1 for g in row)
                y0, y1 = min(g.y0 for g in row), max(g.y1 for g in row)
                box = (x0 - MARGIN[0] * h, y0 - MARGIN[1] * h, x1 + MARGIN[0] * h, y1 + MARGIN[1] * h)
                key = tuple(int(round(v / f)) for v in box)
                found[key] = max(found.get(key, 0.0), h * len(row))
    H, W = gray.shape
    boxes = [Box(max(0, b[0]), max(0, b[1]), min(W, b[2]), min(H, b[3]))
             for b in sorted(found, key=found.get, reverse=True)]
    return _distinct([b for b in boxes if b.w >= 8 and b.h >= 8])[:MAX_PROPOSALS]


def _distinct(boxes: list[Box], iou: float = 0.85) -> list[Box]:
    """The boxes in order, each dropped that overlaps an earlier one by more than ``iou``."""
    kept: list[Box] = []
    for b in boxes:
        if all(_iou(b, k) <= iou for k in kept):
            kept.append(b)
    return kept


def _iou(a: Box, b: Box) -> float:
    inter = _overlap(a, b)
    return inter / (a.w * a.h + b.w * b.h - inter)


def read_photo(image: np.ndarray) -> PhotoReading:
    """The reading of the display in a photo ((H, W, 3) BGR or (H, W) gray uint8): of the whole
    image's reading and every proposal's, the one with the most digits among those read at least
    ``SURE_ENOUGH`` (else the most confident), once each reading that is part of a longer one is
    left out (a proposal of a few of a display's digits, inside a proposal that reads them all
    at least ``SURE_ENOUGH``)."""
    gray = to_gray(image)
    boxes = _distinct([Box(0, 0, gray.shape[1], gray.shape[0]), *panels(gray), *proposals(gray)])
    readings = read_rows([image[b.y0:b.y1, b.x0:b.x1] for b in boxes])
    whole = [(b, r) for b, r in zip(boxes, readings) if r.text and not _part_of_longer(b, r, boxes, readings)]
    if not whole:
        return PhotoReading("", 0.0, None)
    sure = [(b, r) for b, r in whole if r.confidence >= SURE_ENOUGH]
    if sure:              # a display's reading is its longest sure row: its parts are sure, too
        box, best = max(sure, key=lambda br: (len(br[1].text.replace(".", "")), br[1].confidence))
    else:
        box, best = max(whole, key=lambda br: br[1].confidence)
    return PhotoReading(best.text, best.confidence, box)


def _part_of_longer(box: Box, reading: RowReading, boxes: list[Box], readings: list[RowReading]) -> bool:
    """Whether a box mostly (80 %) inside another reads, sure enough, longer digits that contain its own."""
    digits = reading.text.replace(".", "")
    for b, r in zip(boxes, readings):
        inside = _overlap(box, b) >= 0.8 * box.w * box.h
        if inside and r.confidence >= SURE_ENOUGH and len(r.text) > len(reading.text) and digits in r.text.replace(".", ""):
            return True
    return False


def _overlap(a: Box, b: Box) -> int:
    """Pixels two boxes share."""
    return max(0, min(a.x1, b.x1) - max(a.x0, b.x0)) * max(0, min(a.y1, b.y1) - max(a.y0, b.y0))
