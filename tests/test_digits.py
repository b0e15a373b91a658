"""Reading one image of a seven-segment display: the glyph table, rendered panels with exact
truth, and the real gas-pump and meter photos against their file names and transcriptions."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from aeromap.digits import GLYPHS, code_of, read_image
from aeromap.panel_sim import PanelSpec, panel_sequence

from conftest import shared


def test_every_digit_and_its_variants_has_one_glyph():
    assert sorted(set(GLYPHS.values())) == list("-0123456789")
    assert GLYPHS[code_of("abcf")] == "7" and GLYPHS[code_of("abc")] == "7"
    assert GLYPHS[code_of("abcdefg")] == "8"
    assert len(GLYPHS) == len(set(GLYPHS))


def _crop(frame, margin: float = 0.35) -> np.ndarray:
    """The frame around its truth corners (the display with some wall around it)."""
    x0, y0 = frame.corners.min(axis=0)
    x1, y1 = frame.corners.max(axis=0)
    mx, my = margin * (x1 - x0), margin * (y1 - y0)
    h, w = frame.image.shape[:2]
    return frame.image[int(max(y0 - my, 0)):int(min(y1 + my, h)), int(max(x0 - mx, 0)):int(min(x1 + mx, w))]


@pytest.mark.parametrize("display", ["led", "lcd"])
def test_rendered_panels_read_exactly(display):
    """Multi-digit panels with a decimal point, in perspective, one frame per reading."""
    spec = PanelSpec(seed=31, display=display, digits=4, decimal_point=True, periods=12,
                     frames_per_period=1, noise=3.0, tilt_deg=15.0)
    frames = list(panel_sequence(spec))
    polarity = "bright" if display == "led" else "dark"
    read = [read_image(_crop(f), polarity).text for f in frames]
    truth = [f.text.strip() for f in frames]
    right = sum(r == t for r, t in zip(read, truth))
    assert right >= 11, list(zip(read, truth))


def test_a_blank_image_reads_nothing():
    reading = read_image(np.full((120, 300), 128, np.uint8))
    assert reading.text == "" and not reading.valid


def _gaspump(folder):
    return [(p, p.stem.rstrip("Z").replace("A", ".")) for p in sorted(folder.iterdir())]


def _rate(pairs) -> tuple[float, list]:
    misses = []
    for path, truth in pairs:
        text = read_image(cv2.imread(str(path))).text
        if text != truth:
            misses.append((path.name, text, truth))
    return 1 - len(misses) / len(pairs), misses


@pytest.mark.needs_shared_data
def test_gaspump_cropped_photos_read_at_least_95_percent():
    rate, misses = _rate(_gaspump(shared("sevenseg_gaspumpocr", "tests", "single_line")))
    assert rate >= 0.95, misses


@pytest.mark.needs_shared_data
def test_gaspump_uncropped_photos_read_at_least_85_percent():
    rate, misses = _rate(_gaspump(shared("sevenseg_gaspumpocr", "tests", "single_line_not_cropped")))
    assert rate >= 0.85, misses
