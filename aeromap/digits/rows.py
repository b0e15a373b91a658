"""Synthetic rows of seven-segment glyphs with their text: the training data of the recogniser.

One call of :func:`render_row` draws one cropped display reading, as a user's photo of a meter,
a pump or a panel would show it after the display has been found, with its exact text. Every
sample draws its own look from wide ranges, so that no single display style is learnt:

* glyphs: aspect, segment thickness and gaps, slant, pointed / square / rounded segment ends,
  the 6, 7 and 9 variants, 1 to 9 cells with leading blanks and zeros, decimal points, and the
  smaller trailing digit of utility meters;
* displays: LCD (dark ink on a light, tinted face, or inverted) and LED (red, green, amber, blue,
  white, with a glow), unlit segments faintly visible, uneven backlight;
* the scene around: bezels and frame edges cut by the crop, labels (``kWh``, ``TOTAL`` …),
  glare, shadows, dust and scratches, perspective and rotation, loose or tight crops (cutting
  into the glyphs), and crops stretched or squeezed (a crop resized to a fixed size);
* the camera: low resolution, blur, noise, colour balance and JPEG artefacts;
* and rows that read nothing (:data:`NOTHING`): a display that is off, window frames, rings,
  bars and letters, so that what is not a reading is not read.

Images are (H, W, 3) uint8 BGR. Lengths are in *digit heights* unless said otherwise; the row is
drawn at ``DRAW_HEIGHT`` pixels per digit height, then degraded and resized.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from aeromap.digits.simulate import DIGIT_SEGMENTS, DIGIT_VARIANTS

#: Pixels per digit height while drawing (before the camera's degradations).
DRAW_HEIGHT = 64
#: Share of samples that read nothing: every cell blank (unlit segments may show), often with
#: shapes that are not glyphs (window frames, rings, bars, letters).
NOTHING = 0.12
_SUB = 4                                  # fractional bits of cv2.fillPoly coordinates
_LABELS = ["kWh", "kW", "TOTAL", "CUM", "GALLONS", "$", "R", "Y", "B", "M", "L", "SALE", "MD", "kVAh", "PRICE",
           "A", "V", "Hz", "%", "x10", "01", "T1", "ERR"]


@dataclass(frozen=True)
class Row:
    """One rendered display reading."""

    image: np.ndarray     # (H, W, 3) uint8 BGR
    text: str             # what it reads: digits and '.', no blanks ('' for nothing)


@dataclass(frozen=True)
class _Glyphs:
    """The look of one display's glyphs (digit heights)."""

    aspect: float         # digit width
    thickness: float      # segment thickness
    gap: float            # gap between neighbouring segments
    spacing: float        # gap between cells
    shear: float          # x shift of the top relative to the bottom
    ends: str             # 'hex', 'square' or 'round'
    shapes: dict          # digit → lit segments


def _glyphs(rng: np.random.Generator) -> _Glyphs:
    shapes = {d: (DIGIT_VARIANTS[d] if d in DIGIT_VARIANTS and rng.random() < 0.3 else s)
              for d, s in DIGIT_SEGMENTS.items()}
    aspect = rng.uniform(0.38, 0.68)
    return _Glyphs(aspect=aspect, thickness=min(rng.uniform(0.06, 0.2), 0.28 * aspect),
                   gap=rng.uniform(0.0, 0.04), spacing=rng.uniform(0.1, 0.55) * aspect,
                   shear=rng.choice([0.0, rng.uniform(0.0, 0.35)]) * rng.choice([1, 1, 1, -0.3]),
                   ends=str(rng.choice(["hex", "hex", "square", "round"])), shapes=shapes)


def _segment(p: tuple[float, float], q: tuple[float, float], g: _Glyphs) -> np.ndarray:
    """Polygon (k, 2) of a segment from centre-line point ``p`` to ``q`` (axis-aligned)."""
    (x0, y0), (x1, y1) = p, q
    h, gap = g.thickness / 2, g.gap
    horizontal = y0 == y1
    a, b = (x0, x1) if horizontal else (y0, y1)
    if g.ends == "hex":
        a, b = a + gap, b - gap
        run = [(a, 0), (a + h, -h), (b - h, -h), (b, 0), (b - h, h), (a + h, h)]
    elif g.ends == "round":                        # the spine, drawn as a line with round caps
        run = [(a + h + gap, 0), (b - h - gap, 0)]
    else:
        a, b = a + h + gap, b - h - gap
        run = [(a, -h), (b, -h), (b, h), (a, h)]
    poly = np.array(run, float)
    return poly + (0, y0) if horizontal else poly[:, ::-1] + (x0, 0)


def _unit(g: _Glyphs) -> list[np.ndarray]:
    """Segments a…g and the decimal point of an upright glyph at the origin, height 1."""
    t, w = g.thickness, g.aspect
    xl, xr, yt, ym, yb = t / 2, w - t / 2, t / 2, 0.5, 1 - t / 2
    lines = [((xl, yt), (xr, yt)), ((xr, yt), (xr, ym)), ((xr, ym), (xr, yb)), ((xl, yb), (xr, yb)),
             ((xl, ym), (xl, yb)), ((xl, yt), (xl, ym)), ((xl, ym), (xr, ym))]
    polys = [_segment(p, q, g) for p, q in lines]
    s, cx = max(0.5 * t, 0.035), w + g.spacing / 2
    polys.append(np.array([(cx - s, 1 - 2 * s), (cx + s, 1 - 2 * s), (cx + s, 1.0), (cx - s, 1.0)]))
    return polys


@dataclass(frozen=True)
class _Cell:
    x: float              # left edge of the glyph's bottom (digit heights)
    scale: float          # glyph height (1, or smaller for a meter's trailing digit)
    char: str             # digit shown, ' ' blank
    point: bool           # a decimal point after it (in the text)
    point_shown: bool = True   # ... and lit (a meter's small tenths digit often has none)


def _reading(rng: np.random.Generator, g: _Glyphs) -> list[_Cell]:
    """Cells of one reading: leading blanks, digits, at most one decimal point, maybe a small tail."""
    n = int(rng.choice(np.arange(1, 10), p=np.array([3, 4, 6, 8, 9, 9, 8, 5, 3]) / 55))
    digits = list(rng.integers(0, 10, n).astype(str))
    blanks = int(rng.integers(0, n)) if rng.random() < 0.3 else 0
    if rng.random() < 0.35:                                     # leading zeros
        zeros = int(rng.integers(1, n + 1))
        digits[:zeros] = ["0"] * zeros
    chars = [" "] * blanks + digits[blanks:]
    if all(c == " " for c in chars):
        chars[-1] = digits[-1]
    point = int(rng.integers(blanks, n)) if rng.random() < 0.55 and n > 1 else -1
    if point == n - 1:
        point = -1
    small = point == n - 2 and rng.random() < 0.5
    point_shown = not small or rng.random() < 0.5
    cells, x = [], 0.0
    for i, c in enumerate(chars):
        scale = rng.uniform(0.5, 0.8) if small and i == n - 1 else 1.0
        cells.append(_Cell(x, scale, c, i == point, point_shown))
        x += (g.aspect + g.spacing) * scale + (g.spacing * rng.uniform(0, 2) if i == point else 0)
    return cells


def _text(cells: list[_Cell]) -> str:
    return "".join(c.char.strip() + ("." if c.point else "") for c in cells)


def _polygons(cells: list[_Cell], g: _Glyphs, lit: bool) -> list[np.ndarray]:
    """Lit (or unlit) element polygons of every cell, in digit heights, slanted, baseline y = 1."""
    unit = _unit(g)
    out = []
    for c in cells:
        on = set(g.shapes.get(c.char, "")) | ({"dp"} if c.point and c.point_shown else set())
        for name, poly in zip(list("abcdefg") + ["dp"], unit):
            if (name in on) == lit:
                p = poly * c.scale + (c.x, 1 - c.scale)
                p[:, 0] += (1 - p[:, 1]) * g.shear
                out.append(p)
    return out


def _fill(shape: tuple[int, int], polys: list[np.ndarray], origin: np.ndarray, px: float,
          thickness: float) -> np.ndarray:
    """(H, W) float32 coverage in [0, 1] of polygons given in digit heights, ``px`` pixels each;
    two-point "polygons" are spines, drawn as lines ``thickness`` thick with round caps."""
    mask = np.zeros(shape, np.uint8)
    pts = [np.round((p * px + origin) * (1 << _SUB)).astype(np.int32) for p in polys]
    cv2.fillPoly(mask, [p for p in pts if len(p) > 2], 255, cv2.LINE_AA, _SUB)
    width = max(1, int(round(thickness * px)))
    for p in (p for p in pts if len(p) == 2):
        cv2.line(mask, tuple(p[0]), tuple(p[1]), 255, width, cv2.LINE_AA, _SUB)
    return mask.astype(np.float32) / 255


def _colours(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Face colour, ink colour (BGR float), the glow of lit ink and the visibility of unlit ink."""
    kind = rng.choice(["lcd", "lcd_inverted", "led"], p=[0.6, 0.15, 0.25])
    if kind == "led":
        hue = [(40, 40, 255), (60, 255, 60), (0, 170, 255), (255, 140, 40), (235, 235, 235), (40, 255, 255)]
        ink = np.array(hue[rng.integers(len(hue))], float) * rng.uniform(0.7, 1.0)
        face = np.full(3, rng.uniform(5, 60)) + rng.uniform(-10, 10, 3)
        return face, ink, rng.uniform(0.2, 0.9), rng.uniform(0.0, 0.12)
    if rng.random() < 0.4:                               # a saturated backlight: green, blue, amber …
        hsv = np.uint8([[[rng.integers(0, 180), rng.integers(120, 256), rng.integers(150, 256)]]])
        face = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0].astype(float)
    else:
        face = np.clip(rng.uniform(130, 250) * rng.uniform(0.6, 1.0, 3), 60, 255)
    faint = rng.uniform(0.05, 0.6) if rng.random() < 0.7 else rng.uniform(0.6, 0.85)
    ink = face * faint if rng.random() < 0.85 else rng.uniform(0, 0.5 * face.mean(), 3)
    if kind == "lcd_inverted":
        face, ink = ink * rng.uniform(0.3, 1.0), face
    return face, ink, 0.0, rng.uniform(0.0, 0.3)


def _field(rng: np.random.Generator, shape: tuple[int, int], base: np.ndarray, amount: float) -> np.ndarray:
    """(H, W, 3) float32 ``base`` colour with a linear gradient and smooth blotches."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    ramp = (xx / w - 0.5) * rng.normal(0, 1) + (yy / h - 0.5) * rng.normal(0, 1)
    blot = cv2.resize(rng.normal(0, 1, (3, max(2, int(3 * w / h)))).astype(np.float32), (w, h),
                      interpolation=cv2.INTER_CUBIC)
    light = 1 + amount * (0.5 * ramp + 0.3 * blot)
    return base.astype(np.float32)[None, None] * light[..., None]


def _labels(rng: np.random.Generator, img: np.ndarray, box: tuple[int, int, int, int], ink: np.ndarray) -> None:
    """A few small labels around the reading's box (x0, y0, x1, y1), in pixels."""
    x0, y0, x1, y1 = box
    dh = y1 - y0
    mask = np.zeros(img.shape[:2], np.uint8)
    for _ in range(int(rng.integers(1, 4))):
        text, font = str(rng.choice(_LABELS)), int(rng.choice([0, 1, 2, 3]))
        scale = rng.uniform(0.25, 0.45) * dh / 22
        side = rng.integers(4)
        (tw, _), _ = cv2.getTextSize(text, font, scale, max(1, int(scale * 2)))
        x = {0: rng.uniform(x0, x1), 1: rng.uniform(x0, x1), 2: x1 + rng.uniform(0, 0.3) * dh,
             3: x0 - tw - rng.uniform(0.1, 0.5) * dh}[side]
        y = {0: y0 - rng.uniform(0.02, 0.15) * dh, 1: y1 + rng.uniform(0.25, 0.45) * dh,
             2: rng.uniform(y0 + 0.3 * dh, y1), 3: rng.uniform(y0 + 0.3 * dh, y1)}[side]
        cv2.putText(mask, text, (int(x), int(y)), font, scale, 255,
                    max(1, int(scale * 2)), cv2.LINE_AA)
    alpha = mask[..., None].astype(np.float32) / 255
    img[:] = img * (1 - alpha) + ink.astype(np.float32) * alpha


def _shapes(rng: np.random.Generator, img: np.ndarray, ink: np.ndarray) -> None:
    """Things that are not glyphs, in ink colour: window frames, rings, bars, lines, letters."""
    h, w = img.shape[:2]
    mask = np.zeros((h, w), np.uint8)
    for _ in range(int(rng.integers(1, 6))):
        x, y = int(rng.uniform(0, w)), int(rng.uniform(0, h))
        size = int(rng.uniform(0.2, 1.0) * h)
        width = max(1, int(rng.uniform(0.03, 0.15) * h))
        kind = rng.integers(5)
        if kind == 0:
            cv2.rectangle(mask, (x, y), (x + int(size * rng.uniform(0.5, 2)), y + size), 255, width, cv2.LINE_AA)
        elif kind == 1:
            cv2.ellipse(mask, (x, y), (size // 2, int(size * rng.uniform(0.3, 0.6))), rng.uniform(0, 180), 0, 360,
                        255, width, cv2.LINE_AA)
        elif kind == 2:
            cv2.line(mask, (x, y), (int(rng.uniform(0, w)), int(rng.uniform(0, h))), 255, width, cv2.LINE_AA)
        elif kind == 3:
            cv2.rectangle(mask, (x, y), (x + int(size * rng.uniform(0.1, 3)), y + int(size * rng.uniform(0.1, 0.5))),
                          255, -1, cv2.LINE_AA)
        else:
            text = "".join(rng.choice(list("ABCDEFGHKLMNPRSTUVWXYZ$%"), int(rng.integers(1, 6))))
            cv2.putText(mask, text, (x, y), int(rng.integers(4)), size / 30, 255, max(1, width // 2), cv2.LINE_AA)
    alpha = mask[..., None].astype(np.float32) / 255
    img[:] = img * (1 - alpha) + ink.astype(np.float32) * alpha


def _bezel(rng: np.random.Generator, img: np.ndarray, box: tuple[int, int, int, int]) -> None:
    """The display's frame edge: a band of another colour beyond the face, on some sides."""
    h, w = img.shape[:2]
    x0, y0, x1, y1 = box
    colour = rng.uniform(0, 255) * rng.uniform(0.8, 1.2, 3)
    dh = y1 - y0
    margin = [rng.uniform(0.05, 0.5) * dh for _ in range(4)]
    edges = [(0, 0, w, int(y0 - margin[0])), (0, int(y1 + margin[1]), w, h),
             (0, 0, int(x0 - margin[2]), h), (int(x1 + margin[3]), 0, w, h)]
    for e in edges:
        if rng.random() < 0.4:
            cv2.rectangle(img, e[:2], (e[2] - 1, e[3] - 1), tuple(float(c) for c in colour), -1, cv2.LINE_AA)


def _glare(rng: np.random.Generator, img: np.ndarray) -> None:
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.2, 1.0) * h
    spot = np.exp(-((xx - cx) ** 2 / (r * rng.uniform(1, 4)) ** 2 + (yy - cy) ** 2 / r ** 2))
    img += (rng.uniform(40, 200) * spot)[..., None]


def _specks(rng: np.random.Generator, img: np.ndarray) -> None:
    """Dust, bright reflections and scratches on the display's window."""
    h, w = img.shape[:2]
    mask = np.zeros((h, w), np.uint8)
    for _ in range(int(rng.integers(1, 8))):
        x, y = int(rng.uniform(0, w)), int(rng.uniform(0, h))
        if rng.random() < 0.6:
            cv2.circle(mask, (x, y), max(1, int(rng.uniform(0.02, 0.12) * h)), 255, -1, cv2.LINE_AA)
        else:
            end = (int(x + rng.normal(0, 0.5) * w), int(y + rng.normal(0, 0.5) * h))
            cv2.line(mask, (x, y), end, 255, max(1, int(rng.uniform(0.005, 0.02) * h)), cv2.LINE_AA)
    alpha = cv2.GaussianBlur(mask, (0, 0), rng.uniform(0.5, 2.0))[..., None].astype(np.float32) / 255
    img[:] = img * (1 - alpha) + rng.uniform(150, 255) * alpha


def _shadow(rng: np.random.Generator, img: np.ndarray) -> None:
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    a = rng.uniform(0, np.pi)
    d = (xx - rng.uniform(0, w)) * np.cos(a) + (yy - rng.uniform(0, h)) * np.sin(a)
    soft = 1 / (1 + np.exp(-d / (rng.uniform(0.02, 0.3) * h)))
    img *= (1 - rng.uniform(0.2, 0.6) * soft)[..., None]


def _warp(rng: np.random.Generator, img: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A small random perspective and rotation of the image; ``corners`` (4, 2) moved with it."""
    h, w = img.shape[:2]
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    jitter = rng.normal(0, 0.04, (4, 2)) * [w * 0.3, h]
    angle = np.radians(rng.normal(0, 2.5))
    c, s = np.cos(angle), np.sin(angle)
    centred = src - (w / 2, h / 2)
    dst = (centred @ np.array([[c, s], [-s, c]]) + (w / 2, h / 2) + jitter).astype(np.float32)
    homography = cv2.getPerspectiveTransform(src, dst)
    out = cv2.warpPerspective(img, homography, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    moved = cv2.perspectiveTransform(corners[None].astype(np.float32), homography)[0]
    return out, moved


def _camera(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Colour balance, low resolution, blur, noise and JPEG: (H, W, 3) float → uint8."""
    img = img * rng.uniform(0.8, 1.2, 3) + rng.normal(0, 12)
    img = 255 * np.clip(img / 255, 0, 1) ** rng.uniform(0.6, 1.6)
    h, w = img.shape[:2]
    height = int(rng.choice([rng.uniform(14, 30), rng.uniform(30, 80)]))
    small = (max(8, int(w * height / h)), height)
    sigma = rng.choice([0.0, rng.uniform(0.3, 1.0), rng.uniform(0.3, 1.0), rng.uniform(1.0, 2.0)])
    sigma = min(sigma, 0.08 * height) * h / height           # in drawing pixels
    if sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    if rng.random() < 0.2:
        k = int(rng.integers(3, max(4, h // 16)))
        kernel = np.zeros((k, k), np.float32)
        kernel[k // 2] = 1 / k
        img = cv2.filter2D(img, -1, cv2.warpAffine(kernel, cv2.getRotationMatrix2D((k / 2, k / 2),
                                                                                    rng.uniform(0, 180), 1), (k, k)))
    img = cv2.resize(img, small, interpolation=cv2.INTER_AREA)
    img = img + rng.normal(0, rng.uniform(0, 10), img.shape)
    out = np.clip(img, 0, 255).astype(np.uint8)
    if rng.random() < 0.6:
        ok, data = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(15, 95))])
        out = cv2.imdecode(data, cv2.IMREAD_COLOR)
    return out


def render_row(rng: np.random.Generator) -> Row:
    """One synthetic display reading, cropped as a found display would be, with its text."""
    g = _glyphs(rng)
    cells = _reading(rng, g)
    nothing = rng.random() < NOTHING
    if nothing:                                       # a display that is off, or no display at all
        cells = [_Cell(c.x, c.scale, " ", False) for c in cells]
    px = DRAW_HEIGHT
    width = cells[-1].x + (g.aspect + g.spacing) * cells[-1].scale + abs(g.shear)
    pad = np.array([rng.uniform(0.6, 1.6), rng.uniform(0.4, 1.0)])            # room to crop from
    shape = (int((1 + 2 * pad[1]) * px), int((width + 2 * pad[0]) * px))
    origin = pad * px + (min(0.0, g.shear) * -px, 0)
    face, ink, glow, ghost = _colours(rng)
    img = _field(rng, shape, face, rng.uniform(0, 0.6))
    x0, y0 = origin
    box = (int(x0), int(y0), int(x0 + width * px), int(y0 + px))
    if rng.random() < 0.5:
        _bezel(rng, img, box)
    lit = _fill(shape, _polygons(cells, g, True), origin, px, g.thickness)
    unlit = _fill(shape, _polygons(cells, g, False), origin, px, g.thickness)
    ink_img = np.broadcast_to(ink.astype(np.float32), img.shape)
    alpha = np.clip(lit + ghost * unlit, 0, 1)[..., None]
    img = img * (1 - alpha) + ink_img * alpha
    if glow > 0:
        halo = cv2.GaussianBlur(lit, (0, 0), g.thickness * px * rng.uniform(0.5, 1.5))
        img += glow * halo[..., None] * ink_img
    if rng.random() < 0.5:
        _labels(rng, img, box, ink)
    if nothing and rng.random() < 0.8:
        _shapes(rng, img, ink)
    if rng.random() < 0.25:
        _glare(rng, img)
    if rng.random() < 0.25:
        _shadow(rng, img)
    if rng.random() < 0.2:
        _specks(rng, img)
    corners = np.array([[box[0], box[1]], [box[2], box[1]], [box[2], box[3]], [box[0], box[3]]], float)
    if rng.random() < 0.7:
        img, corners = _warp(rng, img, corners)
    img = _crop(rng, img, corners, px)
    stretch = np.exp(rng.uniform(np.log(0.6), np.log(2.2)))     # crops resized to a fixed size
    img = cv2.resize(img, (max(8, int(img.shape[1] * stretch)), img.shape[0]), interpolation=cv2.INTER_AREA)
    return Row(_camera(rng, img), _text(cells))


def _crop(rng: np.random.Generator, img: np.ndarray, corners: np.ndarray, px: float) -> np.ndarray:
    """The reading's bounding box with loose or tight margins (a found display, or a user's crop)."""
    h, w = img.shape[:2]
    (x0, y0), (x1, y1) = corners.min(0), corners.max(0)
    tight = rng.random() < 0.6
    mx = px * (rng.uniform(-0.12, 0.15) if tight else rng.uniform(0.1, 0.6))
    my = px * (rng.uniform(-0.15, 0.08) if tight else rng.uniform(0.08, 0.4))
    xa, xb = int(max(0, x0 - mx * rng.uniform(0.5, 1.5))), int(min(w, x1 + mx * rng.uniform(0.5, 1.5)))
    ya, yb = int(max(0, y0 - my * rng.uniform(0.5, 1.5))), int(min(h, y1 + my * rng.uniform(0.5, 1.5)))
    return img[ya:yb, xa:xb]
