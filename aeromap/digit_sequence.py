"""Reading a seven-segment display across the frames of a sequence, and voting over periods.

A drone watching a panel sees the same reading for many frames, then a new one. Two modes:

* ``static`` (camera landed or on a tripod): frames are integrated over a short window (the
  brightest value per pixel for an LED panel, the darkest for an LCD), so that segments dark in
  one frame (LED multiplexing, flicker) are lit in the integral; once the display is found, only
  the window around it is read in the following frames.
* ``moving`` (hovering, rolling shutter): every frame is read on its own, around where the
  display was last seen, and the vote over neighbouring frames removes the misreadings.

Either way, the per-frame readings are smoothed by a sliding majority vote and cut into
*periods*: runs of frames showing one reading. Frame indices count from 0 in input order.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from aeromap.digit_static import PanelModel, fit_panel, read_panel
from aeromap.digits import NO_READING, Reading, read_image
from aeromap.errors import InputError

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm"}
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


@dataclass(frozen=True)
class FrameReading:
    """One frame's reading: ``text`` ('' when nothing was read), confidence in [0, 1], and the
    display's corners in the frame's pixels ((4, 2) TL, TR, BR, BL, or None)."""

    index: int
    source: str
    text: str
    confidence: float
    quad: np.ndarray | None = None


@dataclass(frozen=True)
class Period:
    """Frames ``first`` … ``last`` (inclusive) showing one voted reading; ``agreement`` is the
    share of them whose own reading equals it."""

    first: int
    last: int
    text: str
    agreement: float

    @property
    def frames(self) -> int:
        return self.last - self.first + 1


# --------------------------------------------------------------------------- input


def frames_of(inputs: Iterable[Path]) -> Iterator[tuple[str, np.ndarray]]:
    """(name, BGR frame) for images, folders of images (sorted by name) and videos, in order.

    Raises :class:`InputError` naming the file for a missing input or an empty folder; an
    undecodable image is skipped with a warning that names it.
    """
    for path in inputs:
        path = Path(path)
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES | VIDEO_SUFFIXES)
            if not files:
                raise InputError(f"{path}: no images or videos in this folder")
            yield from frames_of(files)
        elif not path.exists():
            raise InputError(f"{path}: no such file")
        elif path.suffix.lower() in VIDEO_SUFFIXES:
            yield from _video_frames(path)
        else:
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                log.warning("%s: not an image OpenCV can decode; skipped", path)
                continue
            yield path.name, image


def _video_frames(path: Path) -> Iterator[tuple[str, np.ndarray]]:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise InputError(f"{path}: not a video OpenCV can decode")
    try:
        index = 0
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            yield f"{path.name}#{index}", frame
            index += 1
    finally:
        capture.release()


# --------------------------------------------------------------------------- per frame

#: Hues of LED colours, OpenCV's scale (0–180).
HUES = {"red": 0, "orange": 15, "yellow": 30, "green": 60, "cyan": 90, "blue": 120, "magenta": 150}


def color_likeness(frame: np.ndarray, color: str) -> np.ndarray:
    """(H, W) uint8: how bright each pixel of a BGR frame is in its brightest channel (value), so
    that a red or green LED is as bright as a white one; for a named ``color``, weighted by how
    close the hue of its neighbourhood (the segment's glow: a lit core is nearly white) is to that
    colour's, fading to 0 at 25 hue steps (of 180)."""
    value = frame.max(axis=2)
    if color == "any":
        return value
    hue = cv2.cvtColor(cv2.GaussianBlur(frame, (0, 0), 2.0), cv2.COLOR_BGR2HSV)[..., 0].astype(np.float32)
    d = np.abs(hue - HUES[color])
    weight = np.clip(1 - np.minimum(d, 180 - d) / 25.0, 0, 1)
    return (value * weight).astype(np.uint8)


def display_windows(image: np.ndarray, count: int = 3) -> list[tuple[int, int, int, int]]:
    """Where in a frame ((H, W) uint8, ink bright) displays may be: (x0, y0, x1, y1) windows
    around the ``count`` strongest clusters of thin bright strokes, strongest first.

    Strokes: a top-hat at a tenth of the frame's smaller side, above Otsu's level and 40 % of
    the strongest response; clusters: closed at a 25th of that side. Windows reach half a
    cluster's height beyond it on each side.
    """
    h, w = image.shape
    k = max(9, min(h, w) // 10) | 1
    response = cv2.morphologyEx(image, cv2.MORPH_TOPHAT, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k)))
    otsu, _ = cv2.threshold(response, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    strokes = (response > max(otsu, 0.4 * float(np.percentile(response, 99.9)))).astype(np.uint8)
    c = max(3, min(h, w) // 25)
    clusters = cv2.morphologyEx(strokes, cv2.MORPH_CLOSE, np.ones((c, c), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(clusters, connectivity=8)
    strength = np.bincount(labels.ravel(), weights=(response * strokes).ravel(), minlength=n)
    windows = []
    for i in np.argsort(-strength[1:])[:count] + 1:
        x, y, bw, bh, area = stats[i]
        if area < 0.0005 * h * w:
            continue
        m = 0.5 * bh
        windows.append((int(max(x - m, 0)), int(max(y - m, 0)), int(min(x + bw + m, w)), int(min(y + bh + m, h))))
    return windows


class SequenceReader:
    """Reads frame after frame, keeping what the previous frames taught (mode, place, layout).

    ``mode``: "static" (the landed method, :mod:`aeromap.digit_static`, once the integral of the
    frames shows every segment), "moving" (every frame read on its own) or "auto" (static until
    the display is seen to move by more than 2 % of the frame); ``polarity`` as in
    :func:`aeromap.digits.read_image`; ``color``: an LED colour of :data:`HUES`, "any" or
    "auto": LED segments (bright polarity) are read from their brightest channel
    (:func:`color_likeness`), LCD segments from the grey levels.
    """

    def __init__(self, mode: str = "auto", polarity: str = "auto", color: str = "auto", integrate: int = 3):
        if color not in {"auto", "any", *HUES}:
            raise InputError(f"colour {color!r}: choose auto, any or one of {', '.join(HUES)}")
        self.mode = mode
        self.polarity = "bright" if color != "auto" else polarity
        self.color = "any" if color == "auto" and polarity == "bright" else color
        self._recent: deque[np.ndarray] = deque(maxlen=integrate)
        self._moving = mode == "moving"
        self._index = 0
        self._reset(())

    def _reset(self, shape: tuple[int, ...]) -> None:
        """Forget the display's place and layout (a new camera, or the camera moved)."""
        self._shape = shape
        self._recent.clear()
        self._quad: np.ndarray | None = None
        self._integral: np.ndarray | None = None
        self._model: PanelModel | None = None
        self._misses = 0

    def read(self, source: str, frame: np.ndarray) -> FrameReading:
        """The reading of the next frame ((H, W, 3) BGR or (H, W) grey uint8)."""
        image = self._ink_image(frame)
        if image.shape != self._shape:
            self._reset(image.shape)
        if self._moving:
            text, confidence, quad = self._read_frame(image)
        else:
            text, confidence, quad = self._read_still(image)
        out = FrameReading(self._index, source, text, confidence, quad)
        self._index += 1
        return out

    def _ink_image(self, frame: np.ndarray) -> np.ndarray:
        """(H, W) uint8 the reader works on: the colour likeness for LEDs, grey levels
        otherwise, inverted for an LCD so that ink is always bright when the polarity is known."""
        if frame.ndim == 3 and self.color != "auto":
            return color_likeness(frame, self.color)
        gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
        return 255 - gray if self.polarity == "dark" else gray

    @property
    def _reader_polarity(self) -> str:
        return "auto" if self.polarity == "auto" else "bright"

    def _read_frame(self, image: np.ndarray) -> tuple[str, float, np.ndarray | None]:
        """One frame on its own, around where the display was last seen."""
        reading = self._read_near(image, self._quad)
        if (not reading.valid or reading.confidence < 0.5) and self._quad is not None:
            reading = max([reading, self._read_near(image, None)], key=lambda r: (r.valid, r.confidence))
        if not reading.valid:
            return "", 0.0, None
        self._learn(reading)
        return reading.text, reading.confidence, reading.quad

    def _read_still(self, image: np.ndarray) -> tuple[str, float, np.ndarray | None]:
        """A still camera's frame: integrated over the last frames (segments dark in one frame
        are lit in another); through the rectified layout once the integral yields it."""
        self._recent.append(image)
        recent = np.max(np.stack(self._recent), axis=0)
        self._integral = image.copy() if self._integral is None else np.maximum(self._integral, image)
        if self._model is None:
            text, confidence, quad = self._read_frame(recent)
            if self.polarity != "auto" and self._index % 5 == 0 and not self._moving:
                self._fit_model()
            return text, confidence, quad
        text, confidence = read_panel(self._model, recent)
        if text and "?" not in text:
            self._misses = 0
            return text, confidence, self._quad
        self._misses += 1
        if self._misses > 10:             # the layout no longer fits: the camera moved
            self._reset(self._shape)
        return self._read_frame(recent)

    def _fit_model(self) -> None:
        reading = self._read_near(self._integral, self._quad)
        if reading.quad is not None:
            self._model = fit_panel(self._integral, reading)

    def _read_near(self, image: np.ndarray, quad: np.ndarray | None) -> Reading:
        """Read a window around ``quad`` (twice its size), or, without one, the windows where
        displays may be (:func:`display_windows`; the whole frame when the ink's polarity is
        not known)."""
        if quad is None:
            if self.polarity == "auto":
                return read_image(image, "auto")
            readings = [self._read_window(image, win) for win in display_windows(image)]
            return max(readings, key=lambda r: (r.valid, r.confidence), default=NO_READING)
        x0, y0 = quad.min(axis=0)
        x1, y1 = quad.max(axis=0)
        mx, my = (x1 - x0) * 0.5 + 8, (y1 - y0) * 0.75 + 8
        return self._read_window(image, (x0 - mx, y0 - my, x1 + mx, y1 + my))

    def _read_window(self, image: np.ndarray, window) -> Reading:
        """Read the part (x0, y0, x1, y1) of ``image``; the quad in the frame's pixels."""
        h, w = image.shape
        xa, ya = int(max(window[0], 0)), int(max(window[1], 0))
        xb, yb = int(min(window[2], w)), int(min(window[3], h))
        if xb - xa < 16 or yb - ya < 16:
            return NO_READING
        r = read_image(image[ya:yb, xa:xb], self._reader_polarity)
        return r if r.quad is None else Reading(r.text, r.confidence, r.digits, r.quad + (xa, ya))

    def _learn(self, reading: Reading) -> None:
        """Keep the display's place; in auto mode, switch to moving when it moves."""
        if self.mode == "auto" and self._quad is not None and reading.quad is not None:
            shift = np.abs(reading.quad.mean(axis=0) - self._quad.mean(axis=0)).max()
            if shift > 0.02 * max(self._shape):
                self._moving = True
        self._quad = reading.quad


def read_frames(frames: Iterable[tuple[str, np.ndarray]], mode: str = "auto",
                polarity: str = "auto", color: str = "auto") -> Iterator[FrameReading]:
    """Per-frame readings of a sequence of (name, BGR frame); arguments as :class:`SequenceReader`."""
    reader = SequenceReader(mode, polarity, color)
    for source, frame in frames:
        yield reader.read(source, frame)


# --------------------------------------------------------------------------- voting


def vote(readings: list[FrameReading], window: int = 5, min_frames: int = 3) -> list[Period]:
    """Periods of one reading: each frame takes the majority of the readings within
    ``window // 2`` frames of it (empty readings do not vote), then runs shorter than
    ``min_frames`` are given to their neighbours."""
    texts = [r.text for r in readings]
    half = window // 2
    smoothed = []
    for i in range(len(texts)):
        votes = Counter(t for t in texts[max(0, i - half): i + half + 1] if t)
        smoothed.append(votes.most_common(1)[0][0] if votes else "")
    runs = _runs(smoothed)
    runs = _absorb_short(runs, min_frames)
    periods = []
    for first, last, text in runs:
        own = texts[first: last + 1]
        periods.append(Period(first, last, text, own.count(text) / len(own)))
    return periods


def _runs(labels: list[str]) -> list[list]:
    """[first, last, label] of each run of equal labels."""
    runs: list[list] = []
    for i, label in enumerate(labels):
        if runs and runs[-1][2] == label:
            runs[-1][1] = i
        else:
            runs.append([i, i, label])
    return runs


def _absorb_short(runs: list[list], min_frames: int) -> list[list]:
    """Runs shorter than ``min_frames`` (or unread) join the longer neighbour; equal neighbours
    then merge."""
    changed = True
    while changed and len(runs) > 1:
        changed = False
        for i, (first, last, label) in enumerate(runs):
            if last - first + 1 >= min_frames and label:
                continue
            left = runs[i - 1] if i > 0 else None
            right = runs[i + 1] if i + 1 < len(runs) else None
            if left is None and right is None:
                break
            target = left if right is None or (left is not None and left[1] - left[0] >= right[1] - right[0]) else right
            target[0], target[1] = min(target[0], first), max(target[1], last)
            runs.pop(i)
            changed = True
            break
    merged: list[list] = []
    for run in runs:
        if merged and merged[-1][2] == run[2]:
            merged[-1][1] = run[1]
        else:
            merged.append(run)
    return merged


def period_accuracy(periods: list[Period], truth: list[tuple[int, int, str]]) -> float:
    """Share of true periods (first, last, text) whose frames are mostly covered by a voted
    period of the same text."""
    right = 0
    for first, last, text in truth:
        cover = Counter()
        for p in periods:
            overlap = min(last, p.last) - max(first, p.first) + 1
            if overlap > 0:
                cover[p.text] += overlap
        if cover and cover.most_common(1)[0][0] == text:
            right += 1
    return right / len(truth) if truth else 0.0
