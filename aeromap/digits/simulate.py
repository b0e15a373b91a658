"""Synthetic videos of a seven-segment digit panel seen by a drone camera, with exact ground truth.

The IMAV2014 panel task: a panel on a building's wall shows a digit that changes every N frames and
the drone reads it, either landed (a static camera) or hovering (a moving camera with a rolling
shutter). This module renders such sequences for testing a digit reader:

* a wall in one plane: brick or block texture, smooth stains, unrelated clutter (windows, pipes,
  cables, posters, and one or two red or green objects that are *not* seven-segment glyphs), the
  panel's shadow;
* the panel in the same plane: a bezel, a dark (LED) or light (LCD) face, the digits as hexagonal
  segments with small gaps and an italic slant, faintly visible unlit segments, glowing lit LED
  segments, an optional decimal point, a faint glass sheen. The panel is drawn at 2x in its plane,
  warped with ``cv2.warpPerspective`` and area-downsampled (anti-aliased); the wall texture is drawn
  at about the output resolution;
* a camera looking at the wall in perspective (yaw and pitch within ±``tilt_deg``), plus per frame
  sub-pixel jitter (static) or a smooth hover drift with rolling-shutter wobble and motion blur
  (moving), lighting changes (reflected light only: the LEDs emit), optical blur and sensor noise;
* LED refresh flicker: in some frames a random subset of the lit segments is dark.

Everything is deterministic for a seed. The truth per frame is the reading shown, the period index
and the image corners of the panel's digit area (the rectangle around all glyph cells, with a small
margin), after every geometric effect including the rolling shutter.

Coordinate frames
-----------------
*plane*
    The wall's plane; origin at the panel's outer top-left corner, x right, y down. One unit is about
    one pixel of the 2x frame at the panel's centre (1 / 2 pixel of the output frame).
*frame2*
    Pixel centres of the 2x supersampled frame (x right, y down); the panel is rendered there and
    downsampled with area averaging.
*frame*
    Pixel centres of the output frame: ``frame = (frame2 - 0.5) / 2``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from aeromap.errors import InputError

#: Segment names in drawing order; index 7 of a digit's elements is its decimal point.
SEGMENT_NAMES = "abcdefg"

#: Lit segments per digit: a top, b top right, c bottom right, d bottom, e bottom left, f top left, g middle.
DIGIT_SEGMENTS: dict[str, str] = {
    "0": "abcdef", "1": "bc", "2": "abdeg", "3": "abcdg", "4": "bcfg",
    "5": "acdfg", "6": "acdefg", "7": "abc", "8": "abcdefg", "9": "abcdfg",
}

#: Shapes some displays use instead (chosen per sequence): 6 without a tail, 9 without d, 7 with f.
DIGIT_VARIANTS: dict[str, str] = {"6": "cdefg", "9": "abcfg", "7": "abcf"}

_DP = 7                       # element index of the decimal point
_MARGIN = 0.06                # digit-area margin around the glyphs, in digit heights
_FOCAL = 0.9                  # focal length in frame widths (horizontal field of view ≈ 58°)


@dataclass(frozen=True, kw_only=True)
class PanelSpec:
    """What to render. Sizes in pixels of the output frame unless said otherwise."""

    seed: int = 0
    width: int = 640
    height: int = 480
    #: Digits on the panel (1 for the IMAV panel; up to about 6 for meters).
    digits: int = 1
    #: With several digits, a lit decimal point at a random position in each period.
    decimal_point: bool = False
    #: "led": lit segments bright and saturated on a dark face; "lcd": dark segments on a light
    #: grey, green or orange face.
    display: str = "led"
    #: RGB of lit LED segments (not used for an LCD).
    color: tuple[int, int, int] = (255, 40, 30)
    #: The reading changes every this many frames.
    frames_per_period: int = 15
    periods: int = 8
    #: "static": a fixed camera (sub-pixel jitter only); "moving": a hovering drone, the panel
    #: drifting smoothly in the image (up to about 8 % of the frame, 5° of rotation, ±10 % of
    #: scale) with rolling-shutter wobble (rows shifted by a sinusoid of a few pixels whose phase
    #: changes per frame) and a little motion blur.
    motion: str = "static"
    #: Panel height as a fraction of the frame height (mean; reduced when a many-digit panel
    #: would be wider than about 70 % of the frame).
    panel_height: float = 0.35
    #: Largest out-of-plane view angle: random yaw and pitch within ±tilt per sequence.
    tilt_deg: float = 25.0
    #: Italic slant of the glyphs (0–12° is common on real displays).
    slant_deg: float = 8.0
    #: Gaussian noise sigma, grey levels.
    noise: float = 6.0
    #: Gaussian blur sigma, pixels.
    blur: float = 1.0
    #: A slow gain change of up to ±lighting over the sequence plus a soft brightness gradient.
    lighting: float = 0.3
    #: Probability per frame that a random subset of the lit segments is dark (LED multiplexing,
    #: refresh flicker): a reader must integrate over frames.
    blank_segments: float = 0.0

    def __post_init__(self) -> None:
        _validate(self)


@dataclass(frozen=True)
class PanelFrame:
    """One rendered frame and its truth."""

    #: (H, W, 3) uint8, BGR (OpenCV order).
    image: np.ndarray
    #: The reading shown, e.g. "7" or "12.5" ('.' the decimal point, ' ' an unlit digit).
    text: str
    #: Index of the period (the reading changes when this changes).
    period: int
    #: (4, 2) float image pixels (x, y) of the digit area's corners: TL, TR, BR, BL.
    corners: np.ndarray


# ----------------------------------------------------------------------------------- panel design


@dataclass(frozen=True)
class _Style:
    """The panel's look, drawn once per sequence. Lengths in digit heights, colours RGB float."""

    aspect: float            # digit width / height
    thickness: float         # segment thickness
    gap: float               # gap between neighbouring segments
    spacing: float           # horizontal gap between digit cells
    shear: float             # tan(slant): x shift of the glyph's top relative to its bottom
    shapes: dict[str, str]   # digit → lit segments (DIGIT_SEGMENTS with this sequence's variants)
    bezel: np.ndarray        # (3,) housing colour
    face: np.ndarray         # (3,) panel face colour
    unlit: np.ndarray        # (3,) colour of unlit segments
    segment: np.ndarray      # (3,) LED: emitted core colour (may exceed 255); LCD: colour of dark segments
    glow: float              # LED halo strength (0 for LCD)
    gains: np.ndarray        # (digits, 8) brightness of each element (a…g, dp), in (0, 1]
    sheen: float             # strength of the glass reflection on the face, grey levels


@dataclass(frozen=True)
class _Layout:
    """Panel geometry in plane units. Rectangles as (x0, y0, x1, y1)."""

    digit_height: float
    cells: np.ndarray        # (digits,) x of each glyph's bottom-left corner
    top: float               # y of the glyphs' top
    area: tuple[float, float, float, float]   # digit area (the truth corners)
    face: tuple[float, float, float, float]
    outer: tuple[float, float, float, float]  # the housing; (0, 0, w, h)
    pad: float               # render margin around the housing (room for the LED glow)


def _led_colours(rng: np.random.Generator, colour: np.ndarray) -> dict[str, np.ndarray]:
    """Face, unlit, core and bezel colours of an LED display with lit colour ``colour`` (3,) RGB."""
    face = np.full(3, rng.uniform(14, 28)) + colour * rng.uniform(0.0, 0.06)
    unlit = face + rng.uniform(6, 12) + colour * 0.03
    core = colour * 1.15 + 30.0                       # sensor saturation: a hot, slightly pale core
    bezel = np.full(3, rng.uniform(25, 60)) * rng.uniform(0.92, 1.08, 3)
    return {"face": face, "unlit": unlit, "segment": core, "bezel": bezel}


def _lcd_colours(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Face, unlit, dark-segment and bezel colours of a reflective / backlit LCD."""
    faces = [(186, 190, 182), (160, 182, 138), (222, 158, 78)]   # grey, green, orange backlight
    face = np.array(faces[rng.integers(len(faces))], float) * rng.uniform(0.85, 1.0)
    unlit = face * rng.uniform(0.95, 0.975)
    dark = face * rng.uniform(0.12, 0.22) + rng.uniform(8, 18)
    bezel = np.full(3, rng.uniform(70, 150)) * rng.uniform(0.92, 1.08, 3)
    return {"face": face, "unlit": unlit, "segment": dark, "bezel": bezel}


def _style(rng: np.random.Generator, spec: PanelSpec) -> _Style:
    """Glyph proportions, digit-shape variants and colours for one sequence."""
    shapes = dict(DIGIT_SEGMENTS)
    for digit, shape in DIGIT_VARIANTS.items():
        if rng.random() < 0.25:
            shapes[digit] = shape
    led = spec.display == "led"
    colours = _led_colours(rng, np.asarray(spec.color, float)) if led else _lcd_colours(rng)
    return _Style(aspect=rng.uniform(0.5, 0.6), thickness=rng.uniform(0.12, 0.18),
                  gap=rng.uniform(0.018, 0.032), spacing=rng.uniform(0.26, 0.36),
                  shear=float(np.tan(np.radians(spec.slant_deg))), shapes=shapes,
                  glow=rng.uniform(0.5, 0.85) if led else 0.0,
                  gains=rng.uniform(0.85, 1.0, (spec.digits, 8)) if led else np.ones((spec.digits, 8)),
                  sheen=rng.uniform(0.0, 14.0), **colours)


def _layout(rng: np.random.Generator, spec: PanelSpec, style: _Style) -> _Layout:
    """Where the glyphs, digit area, face and housing lie in the plane (units: see module doc)."""
    n, m = spec.digits, _MARGIN
    pad_x, pad_y, bezel = rng.uniform(0.2, 0.35), rng.uniform(0.12, 0.22), rng.uniform(0.05, 0.1)
    area_w = 2 * m + (n - 1) * (style.aspect + style.spacing) + style.aspect + style.shear
    outer_w, outer_h = area_w + 2 * (pad_x + bezel), 1 + 2 * m + 2 * (pad_y + bezel)
    hd = min(2 * spec.panel_height * spec.height / outer_h, 0.7 * 2 * spec.width / outer_w)
    ax0, ay0 = (pad_x + bezel) * hd, (pad_y + bezel) * hd
    area = (ax0, ay0, ax0 + area_w * hd, ay0 + (1 + 2 * m) * hd)
    face = (bezel * hd, bezel * hd, (outer_w - bezel) * hd, (outer_h - bezel) * hd)
    cells = ax0 + m * hd + np.arange(n) * (style.aspect + style.spacing) * hd
    return _Layout(hd, cells, ay0 + m * hd, area, face, (0.0, 0.0, outer_w * hd, outer_h * hd), 0.45 * hd)


def _hexagon(p: tuple[float, float], q: tuple[float, float], t: float, gap: float) -> np.ndarray:
    """A segment from centre-line point ``p`` to ``q`` (axis-aligned), thickness ``t``: (6, 2)."""
    (x0, y0), (x1, y1) = p, q
    h = t / 2
    if y0 == y1:                                    # horizontal
        a, b = x0 + gap, x1 - gap
        return np.array([(a, y0), (a + h, y0 - h), (b - h, y0 - h), (b, y0), (b - h, y0 + h), (a + h, y0 + h)])
    a, b = y0 + gap, y1 - gap
    return np.array([(x0, a), (x0 + h, a + h), (x0 + h, b - h), (x0, b), (x0 - h, b - h), (x0 - h, a + h)])


def _unit_glyph(style: _Style) -> list[np.ndarray]:
    """The 7 segments a…g and the decimal point of an upright digit of height 1: 8 arrays (k, 2)."""
    t, g, w = style.thickness, style.gap, style.aspect
    xl, xr, yt, ym, yb = t / 2, w - t / 2, t / 2, 0.5, 1 - t / 2
    segments = [((xl, yt), (xr, yt)), ((xr, yt), (xr, ym)), ((xr, ym), (xr, yb)), ((xl, yb), (xr, yb)),
                ((xl, ym), (xl, yb)), ((xl, yt), (xl, ym)), ((xl, ym), (xr, ym))]
    polys = [_hexagon(p, q, t, g) for p, q in segments]
    cx, s = w + style.spacing / 2, 0.45 * t               # decimal point: in the gap, at the baseline
    polys.append(np.array([(cx - s, 1 - 2 * s), (cx + s, 1 - 2 * s), (cx + s, 1.0), (cx - s, 1.0)]))
    return polys


def _glyph_polygons(style: _Style, layout: _Layout, digit: int) -> list[np.ndarray]:
    """Digit ``digit``'s 8 elements (a…g, dp) in plane coordinates, slanted: 8 arrays (k, 2)."""
    out = []
    for poly in _unit_glyph(style):
        x = poly[:, 0] + (1 - poly[:, 1]) * style.shear
        out.append(np.stack([layout.cells[digit] + x * layout.digit_height,
                             layout.top + poly[:, 1] * layout.digit_height], axis=1))
    return out


# ----------------------------------------------------------------------------------- readings


@dataclass(frozen=True)
class _Reading:
    """What the panel shows during one period."""

    text: str                       # the truth, e.g. " 12.5"
    chars: tuple[str, ...]          # per digit position: '0'…'9' or ' ' (unlit)
    point: int | None               # index of the digit followed by the decimal point


def _reading(rng: np.random.Generator, spec: PanelSpec) -> _Reading:
    """A random reading: leading positions may be blank; a leading digit is not 0 unless it must be."""
    n = spec.digits
    if n == 1:
        c = str(rng.integers(10))
        return _Reading(c, (c,), None)
    point = int(rng.integers(n - 1)) if spec.decimal_point else None
    least = n - point if point is not None else 1           # the digit before the point is lit
    lit = n if rng.random() < 0.6 else int(rng.integers(least, n + 1))
    chars = [" "] * (n - lit) + [str(d) for d in rng.integers(10, size=lit)]
    first = n - lit
    if chars[first] == "0" and first != n - 1 and first != point:
        chars[first] = str(rng.integers(1, 10))
    text = "".join(c + ("." if i == point else "") for i, c in enumerate(chars))
    return _Reading(text, tuple(chars), point)


def _readings(rng: np.random.Generator, spec: PanelSpec) -> list[_Reading]:
    """One reading per period; each differs from the previous one."""
    out: list[_Reading] = []
    while len(out) < spec.periods:
        r = _reading(rng, spec)
        if not out or r.text != out[-1].text:
            out.append(r)
    return out


def _lit(reading: _Reading, style: _Style) -> frozenset[tuple[int, int]]:
    """The lit elements (digit, element index 0…7) of a reading."""
    lit = {(i, SEGMENT_NAMES.index(s)) for i, c in enumerate(reading.chars) if c != " "
           for s in style.shapes[c]}
    if reading.point is not None:
        lit.add((reading.point, _DP))
    return frozenset(lit)


def _flicker(rng: np.random.Generator, lit: frozenset, p: float) -> frozenset[tuple[int, int]]:
    """With probability ``p``, drop a random non-empty subset of the lit elements (refresh flicker)."""
    if not lit or rng.random() >= p:
        return lit
    items = sorted(lit)
    dark = rng.random(len(items)) < 0.5
    if not dark.any():
        dark[rng.integers(len(items))] = True
    return frozenset(e for e, d in zip(items, dark) if not d)


# ----------------------------------------------------------------------------------- panel image


def _fill(shape: tuple[int, int], polys: list[np.ndarray], origin: np.ndarray) -> np.ndarray:
    """Anti-aliased coverage (rows, cols) float32 in [0, 1] of plane polygons on a patch at ``origin``."""
    mask = np.zeros(shape, np.uint8)
    pts = [np.round((p - origin) * 16).astype(np.int32) for p in polys]
    cv2.fillPoly(mask, pts, 255, lineType=cv2.LINE_AA, shift=4)
    return mask.astype(np.float32) / 255


def _rect(r: tuple[float, float, float, float]) -> np.ndarray:
    """Rectangle (x0, y0, x1, y1) as a polygon (4, 2), clockwise from top-left."""
    x0, y0, x1, y1 = r
    return np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], float)


class _Panel:
    """The panel rendered in its plane: a (rows, cols, 7) float32 patch per lit state.

    Channels: premultiplied reflective RGB (3), alpha (1), emitted RGB (3). Patch pixel (i, j)
    is plane point ``origin + (i, j)``.
    """

    def __init__(self, spec: PanelSpec, style: _Style, layout: _Layout):
        self.spec, self.style, self.layout = spec, style, layout
        x1, y1 = layout.outer[2:]
        self.origin = np.array([-layout.pad, -layout.pad])
        self.shape = (int(np.ceil(y1 + 2 * layout.pad)), int(np.ceil(x1 + 2 * layout.pad)))
        self.glyphs = [_glyph_polygons(style, layout, i) for i in range(spec.digits)]
        self.masks = {(i, e): self._mask(self.glyphs[i][e])
                      for i in range(spec.digits) for e in range(8 if self._points() else 7)}
        self.base = self._base()
        self._cache: tuple[frozenset, np.ndarray] | None = None

    def _points(self) -> bool:
        return self.spec.digits > 1 and self.spec.decimal_point

    def _mask(self, poly: np.ndarray) -> tuple[tuple[slice, slice], np.ndarray]:
        """Coverage of one element, cropped to its bounding box: (rows, cols) slices and array."""
        x0, y0 = np.floor(poly.min(0) - self.origin).astype(int) - 2
        x1, y1 = np.ceil(poly.max(0) - self.origin).astype(int) + 3
        box = (slice(y0, y1), slice(x0, x1))
        return box, _fill((y1 - y0, x1 - x0), [poly], self.origin + (x0, y0))

    def _base(self) -> np.ndarray:
        """The housing, face, unlit elements and sheen: (rows, cols, 4) premultiplied RGB + alpha."""
        s, lay = self.style, self.layout
        outer = _fill(self.shape, [_rect(lay.outer)], self.origin)
        face = _fill(self.shape, [_rect(lay.face)], self.origin)[..., None]
        rows = np.arange(self.shape[0], dtype=np.float32)[:, None] + self.origin[1]
        bevel = 1 + 0.35 * np.clip(1 - 2 * rows / lay.outer[3], -1, 1)      # lit from above
        rgb = s.bezel * bevel[..., None] * (1 - face) + self._face_colour(rows) * face
        unlit = np.zeros(self.shape, np.float32)
        for (box, m) in self.masks.values():
            unlit[box] = np.maximum(unlit[box], m)
        rgb = rgb * (1 - unlit[..., None]) + s.unlit * unlit[..., None]
        rgb += self._sheen() * face
        return np.dstack([rgb * outer[..., None], outer]).astype(np.float32)

    def _face_colour(self, rows: np.ndarray) -> np.ndarray:
        """Face colour (rows, 1, 3) with a slight vertical backlight / shading gradient."""
        y0, y1 = self.layout.face[1], self.layout.face[3]
        v = np.clip((rows - y0) / (y1 - y0), 0, 1)
        return self.style.face * (1.04 - 0.08 * v)[..., None]

    def _sheen(self) -> np.ndarray:
        """A soft diagonal reflection band on the glass, (rows, cols, 1) grey levels."""
        h, w = self.shape
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        d = (xx - 0.3 * w) + 0.8 * (yy - 0.5 * h)
        return (self.style.sheen * np.exp(-(d / (0.12 * w + 1)) ** 2))[..., None]

    def patch(self, lit: frozenset[tuple[int, int]]) -> np.ndarray:
        """The (rows, cols, 7) patch with the elements ``lit`` on (the last one is cached)."""
        if self._cache is None or self._cache[0] != lit:
            self._cache = (lit, self._render(lit))
        return self._cache[1]

    def _render(self, lit: frozenset[tuple[int, int]]) -> np.ndarray:
        s = self.style
        on = np.zeros(self.shape, np.float32)
        for key in lit:
            box, m = self.masks[key]
            on[box] = np.maximum(on[box], m * s.gains[key])
        base = self.base.copy()
        if self.spec.display == "lcd":
            base[..., :3] = base[..., :3] * (1 - on[..., None]) + s.segment * on[..., None]
            return np.dstack([base, np.zeros(self.shape + (3,), np.float32)])
        hd = self.layout.digit_height
        halo = 0.6 * cv2.GaussianBlur(on, (0, 0), 0.03 * hd) + 0.4 * cv2.GaussianBlur(on, (0, 0), 0.11 * hd)
        emit = s.segment * on[..., None] + np.asarray(self.spec.color, float) * (s.glow * halo)[..., None]
        return np.dstack([base, emit.astype(np.float32)])


# ----------------------------------------------------------------------------------- camera


@dataclass(frozen=True)
class _Trajectory:
    """Per-frame geometry of the sequence (N frames)."""

    H: np.ndarray            # (N, 3, 3) plane → frame2 homographies
    shutter: np.ndarray      # (N, 3) rolling shutter: amplitude (px), wavelength (rows), phase (rad)
    smear: np.ndarray        # (N, 2) motion-blur vector in frame pixels


_TO_FRAME = np.array([[0.5, 0, -0.25], [0, 0.5, -0.25], [0, 0, 1]])   # frame2 → frame


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Rz(roll) Ry(yaw) Rx(pitch), angles in degrees, (3, 3)."""
    y, p, r = np.radians([yaw, pitch, roll])
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    return rz @ ry @ rx


def _view(rng: np.random.Generator, spec: PanelSpec, layout: _Layout) -> np.ndarray:
    """Plane → frame2 homography (3, 3) of the mean view: panel centre at the frame centre, seen in
    perspective (yaw, pitch within ±tilt, roll within ±3°), one plane unit ≈ one frame2 pixel there."""
    f = 2 * _FOCAL * spec.width
    k = np.array([[f, 0, spec.width - 0.5], [0, f, spec.height - 0.5], [0, 0, 1]])
    r = _rotation(*rng.uniform(-spec.tilt_deg, spec.tilt_deg, 2), rng.uniform(-3, 3))
    uc, vc = layout.outer[2] / 2, layout.outer[3] / 2
    h = k @ np.column_stack([r[:, 0], r[:, 1], (0, 0, f)]) @ np.array([[1, 0, -uc], [0, 1, -vc], [0, 0, 1]])
    return h / h[2, 2]


def _smooth(rng: np.random.Generator, n: int, periods: tuple[float, float], k: int = 3) -> np.ndarray:
    """Smooth random signal (n,) in [−1, 1]: a normalised sum of ``k`` sinusoids (periods in frames)."""
    t = np.arange(n)[:, None]
    p, phase, w = rng.uniform(*periods, k), rng.uniform(0, 2 * np.pi, k), rng.uniform(0.5, 1, k)
    return (np.sin(2 * np.pi * t / p + phase) @ w) / w.sum()


def _drift(rng: np.random.Generator, spec: PanelSpec, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame translation (n, 2) frame pixels, rotation (n,) degrees and scale (n,) of the image."""
    if spec.motion == "static":
        return np.clip(rng.normal(0, 0.1, (n, 2)), -0.3, 0.3), np.zeros(n), np.ones(n)
    amp = 0.08 * np.array([spec.width, spec.height]) * rng.uniform(0.6, 1.0, 2)
    move = np.stack([amp[0] * _smooth(rng, n, (40, 200)), amp[1] * _smooth(rng, n, (40, 200))], 1)
    shake = rng.uniform(0.5, 1.5) * np.stack([_smooth(rng, n, (4, 10)), _smooth(rng, n, (4, 10))], 1)
    angle = 5 * rng.uniform(0.5, 1.0) * _smooth(rng, n, (50, 250))
    scale = 1 + 0.1 * rng.uniform(0.5, 1.0) * _smooth(rng, n, (60, 300))
    return move + shake, angle, scale


def _similarity(spec: PanelSpec, shift: np.ndarray, angle: float, scale: float) -> np.ndarray:
    """frame2 → frame2 (3, 3): rotate and scale about the centre, then translate by ``shift`` frame px."""
    c = np.array([spec.width - 0.5, spec.height - 0.5])
    a = np.radians(angle)
    m = np.eye(3)
    m[:2, :2] = scale * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    m[:2, 2] = c + 2 * shift - m[:2, :2] @ c
    return m


def _apply(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Homography (3, 3) applied to points (k, 2)."""
    q = np.column_stack([pts, np.ones(len(pts))]) @ h.T
    return q[:, :2] / q[:, 2:]


def _placement(rng: np.random.Generator, spec: PanelSpec, view: np.ndarray, outer: np.ndarray,
               drift: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """An offset (2,) frame px of the panel from the frame centre and the (possibly damped) translation
    (n, 2), such that the housing ``outer`` (4, 2) plane stays inside the frame in every frame."""
    move, angle, scale = drift
    size, margin = np.array([spec.width, spec.height]), 0.03 * spec.width
    for _ in range(12):
        pts = np.concatenate([_apply(_TO_FRAME @ _similarity(spec, d, a, s) @ view, outer)
                              for d, a, s in zip(move, angle, scale)])
        lo, hi = margin - pts.min(0), size - 1 - margin - pts.max(0)
        if np.all(lo <= hi):
            break
        move = 0.8 * move
    reach = 0.12 * size
    a, b = np.maximum(lo, -reach), np.minimum(hi, reach)
    a, b = np.where(a <= b, a, lo), np.where(a <= b, b, hi)
    offset = np.where(lo <= hi, rng.uniform(0, 1, 2) * (b - a) + a, (lo + hi) / 2)
    return offset, move


def _trajectory(rng: np.random.Generator, spec: PanelSpec, layout: _Layout) -> _Trajectory:
    """Homographies, rolling-shutter parameters and motion-blur vectors of all frames."""
    n = spec.frames_per_period * spec.periods
    view = _view(rng, spec, layout)
    drift = _drift(rng, spec, n)
    offset, move = _placement(rng, spec, view, _rect(layout.outer), drift)
    hs = np.stack([_similarity(spec, offset + d, a, s) @ view for d, a, s in zip(move, *drift[1:])])
    centre = np.concatenate([_apply(_TO_FRAME @ h, _rect(layout.outer).mean(0, keepdims=True)) for h in hs])
    shutter, smear = np.zeros((n, 3)), np.zeros((n, 2))
    if spec.motion == "moving":
        amp = rng.uniform(1.5, 3.5) * rng.uniform(0.6, 1.0, n)
        wave = np.full(n, rng.uniform(0.6, 1.5) * spec.height)
        phase = rng.uniform(0, 2 * np.pi) + np.cumsum(rng.uniform(0.8, 2.4, n))
        shutter = np.stack([amp, wave, phase], 1)
        smear = 0.6 * np.gradient(centre, axis=0) if n > 1 else smear
    return _Trajectory(hs, shutter, smear)


def _shutter_shift(params: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Rolling-shutter x offset of image rows ``rows``: frame row y shows scene x + offset(y)."""
    amp, wave, phase = params
    if amp == 0:
        return np.zeros_like(rows)
    return amp * np.sin(2 * np.pi * rows / wave + phase)


# ----------------------------------------------------------------------------------- wall


@dataclass(frozen=True)
class _Wall:
    """The wall texture: ``image`` (rows, cols, 3) uint8 RGB; pixel (i, j) is plane point
    ``origin + step * (i, j)``."""

    image: np.ndarray
    origin: np.ndarray
    step: float

    @property
    def to_plane(self) -> np.ndarray:
        """Wall pixel → plane (3, 3)."""
        return np.array([[self.step, 0, self.origin[0]], [0, self.step, self.origin[1]], [0, 0, 1]])


def _noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Smooth value noise (rows, cols) float32 with unit-ish amplitude, varying over ``cell`` pixels."""
    small = rng.uniform(-1, 1, (int(shape[0] / cell) + 3, int(shape[1] / cell) + 3)).astype(np.float32)
    big = cv2.resize(small, (int(small.shape[1] * cell), int(small.shape[0] * cell)), interpolation=cv2.INTER_CUBIC)
    return big[:shape[0], :shape[1]]


def _extent(spec: PanelSpec, hs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plane bounding box (min (2,), max (2,)) of everything any frame sees."""
    w, h = spec.width, spec.height
    frame = np.array([(-0.5, -0.5), (w - 0.5, -0.5), (w - 0.5, h - 0.5), (-0.5, h - 0.5)])
    pts = np.concatenate([_apply(np.linalg.inv(_TO_FRAME @ hh), frame) for hh in hs])
    return pts.min(0), pts.max(0)


def _masonry(rng: np.random.Generator, uu: np.ndarray, vv: np.ndarray, course: float, brick: bool,
             step: float) -> tuple[np.ndarray, np.ndarray]:
    """Running-bond bricks or blocks at plane points (rows, cols): per-unit shade in ≈[−1, 1] and
    joint coverage in [0, 1]."""
    length = course * (rng.uniform(2.6, 3.2) if brick else rng.uniform(1.8, 2.2))
    joint = course * (0.14 if brick else 0.05)
    row = np.floor(vv / course)
    x = uu + (row % 2) * 0.5 * length
    col = np.floor(x / length)
    table = rng.uniform(-1, 1, 4096).astype(np.float32)
    shade = table[((row.astype(np.int64) * 7919 + col.astype(np.int64) * 104729) % 4096)]
    d = np.minimum(vv - row * course, x - col * length)        # distance past a joint's start
    return shade, np.clip((joint - d) / step + 0.5, 0, 1)


def _wall_colours(rng: np.random.Generator, brick: bool) -> tuple[np.ndarray, np.ndarray]:
    """Unit colour and joint colour (3,) RGB of brick or concrete-block masonry."""
    if brick:
        unit = np.array([rng.uniform(115, 150), rng.uniform(55, 75), rng.uniform(40, 58)])
        return unit, np.array([150.0, 145, 135]) * rng.uniform(0.8, 1.0)
    unit = np.full(3, rng.uniform(95, 140)) * np.array([1.0, 1.0, rng.uniform(0.9, 1.0)])
    return unit, unit * rng.uniform(0.6, 0.75)


def _wall_texture(rng: np.random.Generator, shape: tuple[int, int], origin: np.ndarray, step: float,
                  course: float) -> np.ndarray:
    """Masonry with stains and grain, (rows, cols, 3) float32 RGB."""
    brick = rng.random() < 0.6
    unit, joint_colour = _wall_colours(rng, brick)
    vv, uu = (np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32) * step
              + origin[::-1, None, None].astype(np.float32))
    shade, joint = _masonry(rng, uu, vv, course if brick else 3 * course, brick, step)
    tint = 1 + 0.1 * shade[..., None] * np.array([1.0, 0.9, 0.8], np.float32)
    rgb = unit.astype(np.float32) * tint * (1 - joint[..., None]) + joint_colour.astype(np.float32) * joint[..., None]
    stains = 1 + 0.12 * _noise(rng, shape, 120) + 0.06 * _noise(rng, shape, 30)
    grain = 1 + 0.05 * cv2.GaussianBlur(rng.uniform(-1, 1, shape).astype(np.float32), (0, 0), 0.7)
    return rgb * (stains * grain)[..., None]


def _shadow(image: np.ndarray, rect: np.ndarray, blur: float) -> None:
    """Darken ``image`` (rows, cols, 3) float32 in place under a soft shadow of polygon ``rect`` (4, 2) px."""
    mask = np.zeros(image.shape[:2], np.float32)
    cv2.fillPoly(mask, [np.round(rect).astype(np.int32)], 1.0)
    image *= (1 - 0.4 * cv2.GaussianBlur(mask, (0, 0), blur))[..., None]


def _wall(rng: np.random.Generator, spec: PanelSpec, layout: _Layout, hs: np.ndarray) -> _Wall:
    """The wall around the panel, covering what every frame sees, with clutter and the panel's shadow."""
    lo, hi = _extent(spec, hs)
    lo, hi = lo - 16, hi + 16
    step = max(2.0, float(np.sqrt((hi - lo).prod() / 6e6)))    # ≈ output resolution, ≤ 6 Mpx
    shape = (int((hi[1] - lo[1]) / step) + 2, int((hi[0] - lo[0]) / step) + 2)
    ph = layout.outer[3]
    rgb = _wall_texture(rng, shape, lo, step, ph * rng.uniform(0.07, 0.1))
    to_px = lambda p: (np.asarray(p, float) - lo) / step        # noqa: E731  plane → wall pixel
    _shadow(rgb, to_px(_rect(layout.outer) + ph * np.array([0.04, 0.06])), 0.05 * ph / step)
    image = np.clip(rgb, 0, 255).astype(np.uint8)
    view = _apply(np.linalg.inv(_TO_FRAME @ hs[0]),
                  np.array([(0, 0), (spec.width, 0), (spec.width, spec.height), (0, spec.height)], float))
    keep_out = _rect(layout.outer) + ph * np.array([(-0.3, -0.3), (0.3, -0.3), (0.3, 0.3), (-0.3, 0.3)])
    _clutter(rng, image, to_px(view), to_px(keep_out), ph / step)
    return _Wall(image, lo, step)


# ----------------------------------------------------------------------------------- clutter


def _free(box: np.ndarray, taken: list[np.ndarray]) -> bool:
    """Whether box (x0, y0, x1, y1) overlaps none of ``taken``."""
    return all(box[2] < t[0] or box[0] > t[2] or box[3] < t[1] or box[1] > t[3] for t in taken)


def _spot(rng: np.random.Generator, view: np.ndarray, size: np.ndarray, taken: list[np.ndarray]) -> np.ndarray | None:
    """A free box (x0, y0, x1, y1) of ``size`` (2,) px whose centre the first frame sees, or None."""
    lo, hi = view.min(0), view.max(0)
    for _ in range(40):
        c = rng.uniform(lo, hi)
        box = np.concatenate([c - size / 2, c + size / 2])
        if _free(box, taken):
            taken.append(box)
            return box
    return None


def _colour(rng: np.random.Generator, kind: str) -> tuple[float, float, float]:
    """A clutter colour: 'red', 'green' or a muted 'any' (RGB, kept darker than lit LEDs)."""
    if kind == "red":
        return (rng.uniform(150, 195), rng.uniform(20, 60), rng.uniform(20, 55))
    if kind == "green":
        return (rng.uniform(20, 60), rng.uniform(115, 165), rng.uniform(45, 90))
    return tuple(rng.uniform(40, 185) * rng.uniform(0.7, 1.0, 3))


def _pt(p: np.ndarray) -> tuple[int, int]:
    return int(round(p[0])), int(round(p[1]))


def _window(img: np.ndarray, box: np.ndarray, rng: np.random.Generator) -> None:
    """A window: light frame, dark bluish glass with a reflection gradient, a mullion cross."""
    frame = tuple(float(v) for v in np.full(3, rng.uniform(140, 185)) * rng.uniform(0.9, 1.0, 3))
    b = int(max(2, 0.06 * (box[2] - box[0])))
    cv2.rectangle(img, _pt(box[:2]), _pt(box[2:]), frame, -1, cv2.LINE_AA)
    x0, y0, x1, y1 = (int(v) for v in (box[0] + b, box[1] + b, box[2] - b, box[3] - b))
    if x1 <= x0 or y1 <= y0:
        return
    h, w = img.shape[:2]
    gy, gx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    sky = ((gx - x0) / max(1, x1 - x0)) * ((y1 - gy) / max(1, y1 - y0))          # reflection gradient
    glass = (45 + 40 * sky)[..., None] * np.array([0.8, 0.9, 1.1])
    ys, xs = slice(max(y0, 0), min(y1, h)), slice(max(x0, 0), min(x1, w))
    img[ys, xs] = glass[ys.start - y0:ys.stop - y0, xs.start - x0:xs.stop - x0].astype(np.uint8)
    cv2.line(img, ((x0 + x1) // 2, y0), ((x0 + x1) // 2, y1), frame, b, cv2.LINE_AA)
    cv2.line(img, (x0, (y0 + y1) // 2), (x1, (y0 + y1) // 2), frame, b, cv2.LINE_AA)


def _sign(img: np.ndarray, box: np.ndarray, rng: np.random.Generator) -> None:
    """A red or green object that is no seven-segment glyph: a round sign, an alarm box, an exit sign or tape."""
    kind = ("red", "green")[rng.integers(2)]
    col, white = _colour(rng, kind), (rng.uniform(150, 180),) * 3
    c, r = (box[:2] + box[2:]) / 2, (box[2:] - box[:2]) / 2
    shape = rng.integers(4)
    if shape == 0:                                              # round sign with a bar
        cv2.circle(img, _pt(c), int(r.min()), col, -1, cv2.LINE_AA)
        bar = r.min() * np.array([0.65, 0.16])
        cv2.rectangle(img, _pt(c - bar), _pt(c + bar), white, -1, cv2.LINE_AA)
    elif shape == 1:                                            # alarm / switch box
        cv2.rectangle(img, _pt(box[:2]), _pt(box[2:]), col, -1, cv2.LINE_AA)
        cv2.circle(img, _pt(c), int(0.45 * r.min()), tuple(0.6 * v for v in col), -1, cv2.LINE_AA)
    elif shape == 2:                                            # exit sign: a pictogram and an arrow
        cv2.rectangle(img, _pt(box[:2]), _pt(box[2:]), col, -1, cv2.LINE_AA)
        cv2.rectangle(img, _pt(c - r * [0.8, 0.6]), _pt(c - r * [0.35, -0.6]), white, -1, cv2.LINE_AA)
        cv2.arrowedLine(img, _pt(c + r * [-0.1, 0]), _pt(c + r * [0.75, 0]), white, max(2, int(0.15 * r[1])),
                        cv2.LINE_AA, tipLength=0.4)
    else:                                                       # a long tape or pipe across the box
        cv2.line(img, _pt(box[:2]), _pt(box[2:]), col, max(2, int(0.12 * r.min())), cv2.LINE_AA)


def _poster(img: np.ndarray, box: np.ndarray, rng: np.random.Generator) -> None:
    """A muted rectangle (poster, vent, box), sometimes with slats or a border."""
    col = _colour(rng, "any")
    cv2.rectangle(img, _pt(box[:2]), _pt(box[2:]), col, -1, cv2.LINE_AA)
    if rng.random() < 0.5:                                      # vent slats
        dark = tuple(0.6 * v for v in col)
        for y in np.linspace(box[1], box[3], int(rng.integers(4, 9)) + 2)[1:-1]:
            cv2.line(img, _pt((box[0] + 3, y)), _pt((box[2] - 3, y)), dark, 2, cv2.LINE_AA)
    else:
        cv2.rectangle(img, _pt(box[:2]), _pt(box[2:]), _colour(rng, "any"), 2, cv2.LINE_AA)


def _cables(img: np.ndarray, view: np.ndarray, keep_out: np.ndarray, rng: np.random.Generator,
            scale: float) -> None:
    """A few sagging dark cables and a light vertical pipe with brackets that passes beside the panel
    (``keep_out`` (4, 2) wall px)."""
    lo, hi = view.min(0), view.max(0)
    for _ in range(int(rng.integers(1, 4))):
        a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
        t = np.linspace(0, 1, 24)[:, None]
        pts = a + (b - a) * t + np.array([0, 1]) * rng.uniform(0, 0.1) * scale * np.sin(np.pi * t)
        cv2.polylines(img, [np.round(pts).astype(np.int32)], False, (rng.uniform(15, 45),) * 3,
                      int(rng.integers(1, 4)), cv2.LINE_AA)
    x = rng.uniform(lo[0], hi[0])
    for _ in range(20):
        if not keep_out[:, 0].min() - 0.1 * scale < x < keep_out[:, 0].max() + 0.1 * scale:
            break
        x = rng.uniform(lo[0], hi[0])
    else:
        return
    grey, w = (rng.uniform(130, 175),) * 3, max(3, int(0.08 * scale))
    cv2.line(img, (int(x), int(lo[1]) - 10), (int(x), int(hi[1]) + 10), grey, w, cv2.LINE_AA)
    cv2.line(img, (int(x + w / 3), int(lo[1]) - 10), (int(x + w / 3), int(hi[1]) + 10), tuple(0.7 * g for g in grey),
             max(1, w // 4), cv2.LINE_AA)
    for y in np.arange(lo[1], hi[1], 1.5 * scale):
        cv2.rectangle(img, (int(x - w), int(y)), (int(x + w), int(y + w / 2)), tuple(0.6 * g for g in grey), -1,
                      cv2.LINE_AA)


def _clutter(rng: np.random.Generator, img: np.ndarray, view: np.ndarray, keep_out: np.ndarray, scale: float) -> None:
    """Windows, posters, signs and cables drawn in place on the wall ``img`` (rows, cols, 3) uint8.

    ``view`` (4, 2): the first frame's footprint in wall pixels; ``keep_out`` (4, 2): the panel's
    surroundings; ``scale``: the panel height in wall pixels."""
    taken = [np.concatenate([keep_out.min(0), keep_out.max(0)])]
    if rng.random() < 0.7:
        _cables(img, view, keep_out, rng, scale)
    for _ in range(int(rng.integers(0, 3))):
        box = _spot(rng, view, scale * rng.uniform([0.8, 1.0], [1.5, 1.8]), taken)
        if box is not None:
            _window(img, box, rng)
    for _ in range(int(rng.integers(2, 5))):
        box = _spot(rng, view, scale * rng.uniform([0.3, 0.3], [1.2, 0.9]), taken)
        if box is not None:
            _poster(img, box, rng)
    for _ in range(int(rng.integers(1, 3))):
        box = _spot(rng, view, scale * rng.uniform(0.25, 0.6) * np.array([rng.uniform(1, 1.8), 1]), taken)
        if box is not None:
            _sign(img, box, rng)


# ----------------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class _Lighting:
    """Reflected-light gain: ``gain`` (N,) per frame times ``ramp`` (H, W, 1) float32 across the frame."""

    gain: np.ndarray
    ramp: np.ndarray


def _lighting(rng: np.random.Generator, spec: PanelSpec, n: int) -> _Lighting:
    """A slow gain change of up to ±lighting and a soft linear brightness gradient."""
    t = np.arange(n) / max(n, 1)
    cycles, phase = rng.uniform(0.3, 1.0), rng.uniform(0, 2 * np.pi)
    gain = 1 + spec.lighting * rng.uniform(0.6, 1.0) * np.sin(2 * np.pi * cycles * t + phase)
    a = rng.uniform(0, 2 * np.pi)
    yy, xx = np.mgrid[0:spec.height, 0:spec.width].astype(np.float32)
    d = ((xx / spec.width - 0.5) * np.cos(a) + (yy / spec.height - 0.5) * np.sin(a))
    return _Lighting(gain, (1 + spec.lighting * 0.6 * d)[..., None].astype(np.float32))


def _roi(spec: PanelSpec, h: np.ndarray, panel: _Panel) -> tuple[int, int, int, int] | None:
    """Even-aligned frame2 box (x0, y0, x1, y1) holding the warped panel patch, or None if unseen."""
    hp, wp = panel.shape
    pts = _apply(h, np.array([(0, 0), (wp, 0), (wp, hp), (0, hp)], float) + panel.origin)
    x0, y0 = (np.floor(pts.min(0) / 2).astype(int) * 2).clip(0, None)
    x1, y1 = np.minimum(np.ceil(pts.max(0) / 2).astype(int) * 2 + 2, [2 * spec.width, 2 * spec.height])
    return (int(x0), int(y0), int(x1), int(y1)) if x1 > x0 and y1 > y0 else None


def _composite(spec: PanelSpec, wall: _Wall, panel: _Panel, patch: np.ndarray, h: np.ndarray,
               gain: np.ndarray) -> np.ndarray:
    """Wall and panel seen through plane → frame2 homography ``h``: (H, W, 3) float32 RGB, reflected
    light scaled by ``gain`` (H, W, 1), the emitted light added."""
    size = (spec.width, spec.height)
    img = cv2.warpPerspective(wall.image, _TO_FRAME @ h @ wall.to_plane, size, flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REFLECT).astype(np.float32)
    roi = _roi(spec, h, panel)
    if roi is None:
        return img * gain
    x0, y0, x1, y1 = roi
    shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]]) @ h @ np.array(
        [[1, 0, panel.origin[0]], [0, 1, panel.origin[1]], [0, 0, 1]])
    big = cv2.warpPerspective(patch, shift, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    small = cv2.resize(big, ((x1 - x0) // 2, (y1 - y0) // 2), interpolation=cv2.INTER_AREA)
    win = (slice(y0 // 2, y1 // 2), slice(x0 // 2, x1 // 2))
    img[win] = img[win] * (1 - small[..., 3:4]) + small[..., :3]
    img *= gain
    img[win] += small[..., 4:]
    return img


class _Grain:
    """Sensor noise: white Gaussian (H, W, 3) float32 fields of sigma ``sigma`` grey levels.

    Drawing a fresh field per frame dominates the frame time, so each frame takes a random crop
    (and sign) of one of two larger pre-drawn fields: per pixel still independent N(0, sigma²)."""

    def __init__(self, rng: np.random.Generator, shape: tuple[int, int], sigma: float, slack: int = 64):
        self.rng, self.shape, self.slack = rng, shape, slack
        big = (2, shape[0] + slack, shape[1] + slack, 3)
        self.pool = rng.standard_normal(big, dtype=np.float32) * np.float32(sigma)

    def draw(self) -> np.ndarray:
        k, dy, dx = self.rng.integers(2), *self.rng.integers(self.slack, size=2)
        field = self.pool[k, dy:dy + self.shape[0], dx:dx + self.shape[1]]
        return field if self.rng.random() < 0.5 else -field


def _smear_kernel(v: np.ndarray) -> np.ndarray | None:
    """A centred line kernel along ``v`` (2,) frame px, or None when shorter than a pixel."""
    length = float(np.hypot(*v))
    if length < 1:
        return None
    r = int(np.ceil(length / 2)) + 1
    k = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    for s in np.linspace(-0.5, 0.5, int(4 * length) + 1):
        x, y = r + s * v
        ix, iy = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - ix, y - iy
        k[iy:iy + 2, ix:ix + 2] += np.outer([1 - fy, fy], [1 - fx, fx]).astype(np.float32)
    return k / k.sum()


def _camera_effects(spec: PanelSpec, img: np.ndarray, traj: _Trajectory, t: int,
                    grain: _Grain | None) -> np.ndarray:
    """Motion blur, optical blur, rolling shutter and noise on (H, W, 3) float32 → uint8 RGB."""
    kernel = _smear_kernel(traj.smear[t])
    if kernel is not None:
        img = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)
    if spec.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), spec.blur)
    if spec.motion == "moving":
        rows = np.arange(spec.height, dtype=np.float32)
        shift = _shutter_shift(traj.shutter[t], rows).astype(np.float32)
        mx = np.arange(spec.width, dtype=np.float32)[None, :] + shift[:, None]
        my = np.repeat(rows[:, None], spec.width, 1)
        img = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if grain is not None:
        img += grain.draw()
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _corners(layout: _Layout, traj: _Trajectory, t: int) -> np.ndarray:
    """Digit-area corners (4, 2) in frame pixels, rolling shutter included."""
    pts = _apply(_TO_FRAME @ traj.H[t], _rect(layout.area))
    pts[:, 0] -= _shutter_shift(traj.shutter[t], pts[:, 1])
    return pts


def _validate(spec: PanelSpec) -> None:
    """:class:`InputError` naming the field of ``spec`` that cannot be rendered, and its value."""
    if spec.display not in ("led", "lcd"):
        raise InputError(f"display must be 'led' or 'lcd', not {spec.display!r}")
    if spec.motion not in ("static", "moving"):
        raise InputError(f"motion must be 'static' or 'moving', not {spec.motion!r}")
    for name in ("digits", "frames_per_period", "periods"):
        if getattr(spec, name) < 1:
            raise InputError(f"{name}={getattr(spec, name)}: should be at least 1")
    if spec.seed < 0:
        raise InputError(f"seed={spec.seed}: should be at least 0")
    if spec.width < 32 or spec.height < 32 or not 0 < spec.panel_height <= 0.8:
        raise InputError(f"frame must be ≥ 32 px and panel_height in (0, 0.8], not {spec.width} × "
                         f"{spec.height} px and {spec.panel_height}")
    if not 0 <= spec.tilt_deg <= 40 or not 0 <= spec.slant_deg <= 20:
        raise InputError(f"tilt_deg must be in [0, 40] and slant_deg in [0, 20], not {spec.tilt_deg} "
                         f"and {spec.slant_deg}")


def panel_sequence(spec: PanelSpec = PanelSpec()) -> Iterator[PanelFrame]:
    """The frames of ``spec``: ``frames_per_period × periods`` of them, rendered lazily."""
    scene, reads, motion, flicker, noise = (np.random.default_rng(s)
                                            for s in np.random.SeedSequence(spec.seed).spawn(5))
    style = _style(scene, spec)
    layout = _layout(scene, spec, style)
    readings = _readings(reads, spec)
    traj = _trajectory(motion, spec, layout)
    wall = _wall(scene, spec, layout, traj.H)
    panel = _Panel(spec, style, layout)
    light = _lighting(scene, spec, len(traj.H))
    grain = _Grain(noise, (spec.height, spec.width), spec.noise) if spec.noise > 0 else None
    for t in range(len(traj.H)):
        period = t // spec.frames_per_period
        lit = _flicker(flicker, _lit(readings[period], style), spec.blank_segments)
        img = _composite(spec, wall, panel, panel.patch(lit), traj.H[t], light.ramp * np.float32(light.gain[t]))
        rgb = _camera_effects(spec, img, traj, t, grain)
        yield PanelFrame(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), readings[period].text, period,
                         _corners(layout, traj, t))


def true_periods(frames: list[PanelFrame]) -> list[tuple[int, int, str]]:
    """(first, last, reading) of each run of frames showing one reading (blanks stripped)."""
    runs: list[list] = []
    for i, frame in enumerate(frames):
        if runs and runs[-1][2] == frame.text.strip():
            runs[-1][1] = i
        else:
            runs.append([i, i, frame.text.strip()])
    return [tuple(r) for r in runs]


def write_sequence(out: Path, spec: PanelSpec) -> Path:
    """Frames as out/frame_0000.png … and out/truth.json ({"spec": asdict(spec), "frames":
    [{"file","text","period","corners"}]}); returns out."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    frames = []
    for i, frame in enumerate(panel_sequence(spec)):
        name = f"frame_{i:04d}.png"
        cv2.imwrite(str(out / name), frame.image)
        frames.append({"file": name, "text": frame.text, "period": frame.period,
                       "corners": [[round(float(x), 4), round(float(y), 4)] for x, y in frame.corners]})
    (out / "truth.json").write_text(json.dumps({"spec": asdict(spec), "frames": frames}, indent=1))
    return out
