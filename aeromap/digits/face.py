"""The face of a display panel: found in each frame as a quadrilateral and rectified.

A seven-segment panel has a face darker than its segments (an LED panel's black face; an LCD's
light face once the image is inverted so that ink is bright). Its four corners give, frame by
frame, a homography to a fixed *face* frame in which the digits stay put however the camera
moves: frames can then be integrated and read with one layout.

Frames: *image* pixels (x right, y down); *face* pixels, (0, 0) at the face's top-left corner,
``FACE_HEIGHT`` pixels high.
"""

from __future__ import annotations

import cv2
import numpy as np

#: Height of the rectified face in face pixels.
FACE_HEIGHT = 160


def order_corners(quad: np.ndarray) -> np.ndarray:
    """(4, 2) corners ordered TL, TR, BR, BL (by x + y and x − y)."""
    s, d = quad.sum(axis=1), quad[:, 0] - quad[:, 1]
    return np.array([quad[np.argmin(s)], quad[np.argmax(d)], quad[np.argmax(s)], quad[np.argmin(d)]], float)


def find_faces(image: np.ndarray, near: np.ndarray | None = None, count: int = 3) -> list[np.ndarray]:
    """(4, 2) image corners TL, TR, BR, BL of up to ``count`` candidate display faces in
    ``image`` ((H, W) uint8, ink bright): those whose outline fills 95 % of its quadrilateral
    first (a face merged with its shadow or a cable does not), then the largest.

    A face: a dark four-cornered region (below Otsu's level or the 10th, 20th, 30th or 50th
    percentile of the search area, cut from cables and edges touching it by an opening, holes
    such as the digits filled) that holds bright strokes, covers 1–50 % of the search area and
    stays clear of its edges. ``near``: the face's corners in the previous frame; only twice its size around
    it is searched, and faces of more than 1.5 times or less than 2/3 its area are refused.
    """
    h, w = image.shape
    x0 = y0 = 0
    if near is not None:
        (ax, ay), (bx, by) = near.min(axis=0), near.max(axis=0)
        mx, my = 0.5 * (bx - ax), 0.5 * (by - ay)
        x0, y0 = int(max(ax - mx, 0)), int(max(ay - my, 0))
        image = image[y0:int(min(by + my, h)), x0:int(min(bx + mx, w))]
    if image.size < 256:
        return None
    blur = cv2.GaussianBlur(image, (5, 5), 0)
    otsu, _ = cv2.threshold(blur, 0, 1, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    k = max(3, min(image.shape) // 40)
    near_area = cv2.contourArea(near.astype(np.float32)) if near is not None else 0.0
    found: list[tuple[bool, float, np.ndarray]] = []
    for level in {otsu, *np.percentile(blur, [10, 20, 30, 50])}:
        dark = cv2.morphologyEx((blur <= level).astype(np.uint8), cv2.MORPH_OPEN, np.ones((k, k), np.uint8))
        contours, _ = cv2.findContours(dark, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        for c in contours:
            quad = _face_quad(c, blur, level)
            if quad is None:
                continue
            area = cv2.contourArea(quad.astype(np.float32))
            fill = cv2.contourArea(c) / max(area, 1.0)
            if near is not None and not 2 / 3 <= area / max(near_area, 1.0) <= 1.5:
                continue
            if all(np.abs(quad - q).max() > 4 for *_, q in found):
                found.append((fill >= 0.95, area, quad))
    found.sort(key=lambda f: (-f[0], -f[1]))
    return [q + (x0, y0) for *_, q in found[:count]]


def _face_quad(contour: np.ndarray, image: np.ndarray, level: float) -> np.ndarray | None:
    """The ordered corners of a dark region's outline if it is a face (as in :func:`find_faces`)."""
    hull = cv2.convexHull(contour)
    area = cv2.contourArea(hull)
    if not 0.01 * image.size <= area <= 0.5 * image.size or cv2.contourArea(contour) < 0.8 * area:
        return None
    x, y, w, h = cv2.boundingRect(hull)
    if x <= 1 or y <= 1 or x + w >= image.shape[1] - 1 or y + h >= image.shape[0] - 1:
        return None
    quad = cv2.approxPolyDP(hull, 0.03 * cv2.arcLength(hull, True), True)
    if len(quad) != 4 or not _holds_strokes(image, quad, level):
        return None
    return order_corners(quad.reshape(4, 2).astype(float))


def _holds_strokes(image: np.ndarray, quad: np.ndarray, level: float) -> bool:
    """Whether 1–60 % of the region inside ``quad`` is brighter than the dark/bright split."""
    mask = np.zeros(image.shape, np.uint8)
    cv2.fillConvexPoly(mask, quad.reshape(-1, 2).astype(np.int32), 1)
    inside = image[mask.astype(bool)]
    share = float((inside > level).mean()) if inside.size else 0.0
    return 0.01 <= share <= 0.6


def face_size(quad: np.ndarray) -> tuple[int, int]:
    """(width, height) of the face frame for corners ``quad`` ((4, 2) TL, TR, BR, BL):
    ``FACE_HEIGHT`` high, as wide as the quad's mean side ratio says."""
    top, bottom = np.linalg.norm(quad[1] - quad[0]), np.linalg.norm(quad[2] - quad[3])
    left, right = np.linalg.norm(quad[3] - quad[0]), np.linalg.norm(quad[2] - quad[1])
    return int(round(FACE_HEIGHT * (top + bottom) / max(left + right, 1e-6))), FACE_HEIGHT


def face_homography(quad: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The homography image → face frame of ``size`` for corners ``quad`` (TL, TR, BR, BL)."""
    w, h = size
    target = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    return cv2.getPerspectiveTransform(quad.astype(np.float32), target)


def rectify(image: np.ndarray, homography: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` warped into the face frame ((FACE_HEIGHT, width) uint8)."""
    return cv2.warpPerspective(image, homography, size, flags=cv2.INTER_LINEAR)
