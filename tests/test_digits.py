"""Reading one image of a seven-segment display: the glyph table, rendered panels with exact
truth, and the real gas-pump and meter photos against their file names and transcriptions."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import shared

from aeromap.digits.image import _SHAPES, GLYPHS, code_of, read_image
from aeromap.digits.sequence import read_frames
from aeromap.digits.simulate import PanelSpec, panel_sequence


def test_every_digit_and_its_variants_has_one_glyph():
    assert sorted(set(GLYPHS.values())) == list("-0123456789")
    assert GLYPHS[code_of("abcf")] == "7" and GLYPHS[code_of("abc")] == "7"
    assert GLYPHS[code_of("abcdefg")] == "8"
    assert len(GLYPHS) == sum(len(shapes) for shapes in _SHAPES.values())   # no two shapes share a code


@pytest.mark.slow
@pytest.mark.parametrize("display, at_least", [("led", 22), ("lcd", 16)])
def test_single_rendered_frames_read_without_help_from_other_frames(display, at_least):
    """24 panels on 24 walls (12 from a still camera, 12 hovering), one frame each: the face
    found and rectified, the reading from that frame alone (no integration, no layout learnt).
    LCD digits, dark on a light face, are the harder ones in a single frame."""
    right = 0
    for seed in range(40, 52):
        for motion in ("static", "moving"):
            spec = PanelSpec(seed=seed, display=display, motion=motion, periods=1, frames_per_period=1)
            frame = next(iter(panel_sequence(spec)))
            polarity = "bright" if display == "led" else "dark"
            right += next(read_frames([("f", frame.image)], polarity=polarity)).text == frame.text.strip()
    assert right >= at_least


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


@pytest.mark.slow
@pytest.mark.needs_shared_data
def test_gaspump_cropped_photos_read_at_least_95_percent():
    rate, misses = _rate(_gaspump(shared("sevenseg_gaspumpocr", "tests", "single_line")))
    assert rate >= 0.95, misses


@pytest.mark.slow
@pytest.mark.needs_shared_data
def test_gaspump_uncropped_photos_read_at_least_85_percent():
    rate, misses = _rate(_gaspump(shared("sevenseg_gaspumpocr", "tests", "single_line_not_cropped")))
    assert rate >= 0.85, misses


def test_skeleton_tree_names_held_out_glyphs():
    """The hovering method's classifier on glyphs drawn with other random styles than it was
    trained on (thickness, gaps, slant, scale, offset, blur)."""
    from aeromap.digits.skeleton import _render, classify

    rng = np.random.default_rng(5)
    shapes = [(code, char) for code, char in GLYPHS.items() if char.isdigit()]
    right = sum(classify(_render(code, rng))[0] == char for code, char in shapes for _ in range(20))
    assert right >= 0.9 * 20 * len(shapes)
