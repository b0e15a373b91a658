"""Reading a seven-segment display across the frames of a sequence, and voting over periods.

A drone watching a panel sees the same reading for many frames, then a new one. The panel's
face is found in each frame (:mod:`aeromap.digits.face`) and the frame rectified into the face's
own frame, where the digits stay put: landed (``static``, the first corners kept) or hovering
(``moving``, the corners followed frame by frame through drift and rolling-shutter wobble). There
the frames since the reading last changed (at most the last three) are integrated (the
brightest value per pixel, ink made bright), so that segments
dark in one frame (LED multiplexing, flicker) are lit, and the integrated face is read by the
learnt recogniser (:mod:`aeromap.digits.recognise`; blanks, points and any number of digits
need no layout). With ``reader="rules"``, once the integral of all frames shows an '8' in every
digit cell, the layout is learnt once and each frame is read by templates
(:mod:`aeromap.digits.static`); until then the integrated frames are read on their own
(:func:`aeromap.digits.read_image`). Without a face, the learnt reader finds the display in the
whole frame (:func:`aeromap.digits.find.read_photo`).

The per-frame readings are then smoothed by a sliding majority vote and cut into *periods*: runs
of frames showing one reading. Frame indices count from 0 in input order.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from aeromap.digits.face import face_homography, face_size, find_faces, rectify
from aeromap.digits.find import read_photo
from aeromap.digits.image import Reading, read_image
from aeromap.digits.recognise import read_row
from aeromap.digits.static import PanelModel, fit_panel, read_panel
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
    b, g, r = cv2.split(frame)
    value = cv2.max(cv2.max(b, g), r)             # numpy's max over the channel axis is 10 × slower
    if color == "any":
        return value
    hue = cv2.cvtColor(cv2.GaussianBlur(frame, (0, 0), 2.0), cv2.COLOR_BGR2HSV)[..., 0].astype(np.float32)
    d = np.abs(hue - HUES[color])
    weight = np.clip(1 - np.minimum(d, 180 - d) / 25.0, 0, 1)
    return (value * weight).astype(np.uint8)


class SequenceReader:
    """Reads frame after frame, keeping what the previous frames taught: where the display's
    face is, and once the frames integrated in the face's frame show every segment, its layout.

    With a face found (:mod:`aeromap.digits.face`), each frame is rectified into the face frame,
    where the display stays put whether the camera is still or hovering; the last frames are
    integrated there (segments dark in one frame are lit in another) and read by the learnt
    recogniser (``reader="learnt"``), or by the rules (:func:`aeromap.digits.read_image`) until
    the integral of all frames shows an '8' in every cell and from then on each cell through
    that layout (:mod:`aeromap.digits.static`).

    ``mode`` "static" (landed) keeps the face's first corners (the rules read cells by templates);
    "moving" (hovering) follows the corners frame by frame (the rules read cells by their skeleton,
    :mod:`aeromap.digits.skeleton`); "auto" is static until the face moves by more than 2 % of
    the frame. Without a face (a crop of a display, no panel around it), frames are read whole.
    ``polarity`` as in :func:`aeromap.digits.read_image`, and the face is sought only when it
    is known; ``color``: an LED colour of :data:`HUES`, "any" or "auto": LED segments (bright
    polarity) are read from their brightest channel (:func:`color_likeness`), LCD segments from
    the grey levels.
    """

    def __init__(self, mode: str = "auto", polarity: str = "auto", color: str = "auto", integrate: int = 3,
                 reader: str = "learnt"):
        if color not in {"auto", "any", *HUES}:
            raise InputError(f"colour {color!r}: choose auto, any or one of {', '.join(HUES)}")
        if reader not in READERS:
            raise InputError(f"reader {reader!r}: choose {' or '.join(READERS)}")
        self.mode = mode
        self.learnt = reader == "learnt"
        self.polarity = "bright" if color != "auto" else polarity
        self.color = "any" if color == "auto" and polarity == "bright" else color
        self._recent: deque[np.ndarray] = deque(maxlen=integrate)
        self._moving = mode == "moving"
        self._index = 0
        self._reset(())

    def _reset(self, shape: tuple[int, ...]) -> None:
        """Forget the display (a new camera, or the display lost)."""
        self._shape = shape
        self._face: np.ndarray | None = None
        self._face_size: tuple[int, int] | None = None
        self._lost = 0
        self._forget_layout()

    def _forget_layout(self) -> None:
        self._recent.clear()
        self._gone: np.ndarray | None = None
        self._integral: np.ndarray | None = None
        self._model: PanelModel | None = None
        self._misses = 0

    def read(self, source: str, frame: np.ndarray) -> FrameReading:
        """The reading of the next frame ((H, W, 3) BGR or (H, W) grey uint8)."""
        image = self._ink_image(frame)
        if image.shape != self._shape:
            self._reset(image.shape)
        text, confidence, quad = "", 0.0, None
        if self.polarity != "auto":
            # a named colour darkens the wall as much as the face: the face is sought by value
            track = color_likeness(frame, "any") if self.color not in ("auto", "any") else image
            text, confidence, quad = self._read_face(image, track)
        if not text and self.learnt:
            found = read_photo(frame)
            text, confidence = found.text, found.confidence
            quad = None if found.box is None else found.box.corners
        elif not text:
            reading = read_image(image, self._reader_polarity)
            if reading.valid:
                text, confidence, quad = reading.text, reading.confidence, reading.quad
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

    def _read_face(self, image: np.ndarray, track: np.ndarray) -> tuple[str, float, np.ndarray | None]:
        """Find the face in ``track`` (near where it was), rectify ``image`` (the ink, bright)
        into it, integrate the frames since the reading last changed (at most the last few) and
        read them: through the layout learnt from
        the integral of all frames once there is one, else on their own."""
        quad = self._track(track, image)
        if quad is None:
            return "", 0.0, None
        face = rectify(image, face_homography(quad, self._face_size), self._face_size)
        self._end_window_on_change(face)
        self._recent.append(face)
        recent = np.max(np.stack(self._recent), axis=0)
        if self.learnt:
            reading = read_row(recent)
            return (reading.text, reading.confidence, quad) if reading.confidence >= FACE_CONFIDENCE else ("", 0.0, quad)
        self._integral = face.copy() if self._integral is None else np.maximum(self._integral, face)
        learn = self._model is None and self._index % 5 == 0
        if self._model is not None:
            text, confidence = read_panel(self._model, recent, "skeleton" if self._moving else "templates")
            if text and "?" not in text:
                self._misses = 0
                return text, confidence, quad
            self._misses += 1
            if self._misses > 10:          # the layout no longer fits
                self._forget_layout()
        reading = read_image(recent, "bright")
        if learn:
            self._fit_layout(recent, reading)
        return (reading.text, reading.confidence, quad) if reading.valid else ("", 0.0, quad)

    def _end_window_on_change(self, face: np.ndarray) -> None:
        """Empty the integration window if ``face`` shows another reading than the window: ink
        where no frame of it had ink, or (two frames in a row) no ink where it had ink. One
        frame missing ink is LED flicker; the same ink missing twice is a reading that changed."""
        if not self._recent:
            self._gone = None
            return
        before = np.max(np.stack(self._recent), axis=0)
        level, _ = cv2.threshold(before, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        lit_before, lit_now = _solid(before > level), _solid(face > level)
        ink = max(int(lit_before.sum()), 1)
        gone = lit_before & ~lit_now
        if (lit_now & ~lit_before).sum() > CHANGED * ink:
            self._recent.clear()
        elif self._gone is not None and (gone & self._gone).sum() > CHANGED * ink:
            last = self._recent[-1]
            self._recent.clear()
            self._recent.append(last)
        self._gone = gone

    def _track(self, track: np.ndarray, image: np.ndarray) -> np.ndarray | None:
        """The face's corners in ``track``: near the last ones, else anew among the candidates
        (the first in which ``image``, rectified, reads as digits)."""
        if self._face is not None:
            near = find_faces(track, self._face)
            if near:
                self._lost = 0
                return self._follow(min(near, key=lambda q: np.abs(q - self._face).max()))
            self._lost += 1
            if self._lost <= (30 if not self._moving else 2):
                return self._face         # not seen this time (glare, a cable): still there
            self._reset(self._shape)
        for quad in find_faces(track):
            size = face_size(quad)
            if self._reads(rectify(image, face_homography(quad, size), size)):
                self._face, self._face_size = quad, size
                return quad
        return None

    def _reads(self, face: np.ndarray) -> bool:
        """Whether a rectified face candidate (ink bright) reads as digits."""
        if self.learnt:
            return read_row(face).confidence >= FACE_CONFIDENCE
        return read_image(face, "bright").valid

    def _follow(self, quad: np.ndarray) -> np.ndarray:
        """The corners to use, given those found nearest the last: a still camera keeps its
        first ones (in auto mode until the face moves by more than 2 % of the frame, when the
        moving method takes over); a moving camera takes the new ones."""
        if not self._moving:
            if self.mode == "static" or np.abs(quad - self._face).max() <= 0.02 * max(self._shape):
                return self._face
            self._moving = True
        self._face = quad
        return quad

    def _fit_layout(self, recent: np.ndarray, now: Reading) -> None:
        """Learn the layout from the integral once it shows an '8' in every digit cell; kept
        only if it reads the last frames (``recent``, read as ``now``) as the reader does."""
        reading = read_image(self._integral, "bright")
        model = fit_panel(self._integral, reading) if reading.valid else None
        if model is not None and (not now.valid or read_panel(model, recent)[0] == now.text):
            self._model = model


#: The readers of a display's face: the learnt recogniser (:mod:`aeromap.digits.recognise`) or
#: the hand-tuned rules with the layout learnt per panel (:mod:`aeromap.digits.static`).
READERS = ("learnt", "rules")
#: The learnt recogniser's readings of a face below this confidence are not taken.
FACE_CONFIDENCE = 0.3
#: A reading changed when ink appears or disappears over more than this share of the ink.
CHANGED = 0.08


def _solid(mask: np.ndarray) -> np.ndarray:
    """``mask`` without specks of noise (an opening by 3 × 3)."""
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)).astype(bool)


def read_frames(frames: Iterable[tuple[str, np.ndarray]], mode: str = "auto", polarity: str = "auto",
                color: str = "auto", reader: str = "learnt") -> Iterator[FrameReading]:
    """Per-frame readings of a sequence of (name, BGR frame); arguments as :class:`SequenceReader`."""
    sequence = SequenceReader(mode, polarity, color, reader=reader)
    for source, frame in frames:
        yield sequence.read(source, frame)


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
            longer_left = left is not None and (right is None or left[1] - left[0] >= right[1] - right[0])
            target = left if longer_left else right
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
