"""Synthetic seven-segment panel videos: determinism, the truth's consistency with the pixels, motion."""

from __future__ import annotations

import json
from dataclasses import asdict, replace

import cv2
import numpy as np
import pytest

from aeromap.digits.simulate import DIGIT_SEGMENTS, DIGIT_VARIANTS, PanelSpec, panel_sequence, write_sequence

#: Small and short: renders in a fraction of a second.
SMALL = PanelSpec(width=320, height=240, frames_per_period=3, periods=4)

#: Normalised digit-area (x, y) of the segments a…g of one upright digit, and of the two loops' centres.
SEGMENT_POINTS = {"a": (0.5, 0.12), "b": (0.8, 0.3), "c": (0.8, 0.7), "d": (0.5, 0.88),
                  "e": (0.2, 0.7), "f": (0.2, 0.3), "g": (0.5, 0.5)}
FACE_POINTS = [(0.5, 0.31), (0.5, 0.69)]


def render(spec: PanelSpec = SMALL, **changes) -> list:
    return list(panel_sequence(replace(spec, **changes)))


def inside(quad: np.ndarray, pts: np.ndarray, tolerance: float = 1.0) -> np.ndarray:
    """Whether points (k, 2) lie in the quadrilateral (4, 2), up to ``tolerance`` pixels outside."""
    contour = quad.astype(np.float32).reshape(-1, 1, 2)
    return np.array([cv2.pointPolygonTest(contour, (float(x), float(y)), True) >= -tolerance for x, y in pts])


def decode(frame, lcd: bool) -> str:
    """Read a one-digit, unslanted panel by sampling the rectified digit area at the segment centres."""
    size = (64, 112)
    target = np.float32([(0, 0), (size[0] - 1, 0), (size[0] - 1, size[1] - 1), (0, size[1] - 1)])
    m = cv2.getPerspectiveTransform(frame.corners.astype(np.float32), target)
    grey = cv2.warpPerspective(frame.image, m, size).max(axis=2).astype(float)
    value = lambda p: grey[int(p[1] * size[1]) - 1:int(p[1] * size[1]) + 2,      # noqa: E731
                           int(p[0] * size[0]) - 1:int(p[0] * size[0]) + 2].mean()
    seg = {s: value(p) for s, p in SEGMENT_POINTS.items()}
    face = np.mean([value(p) for p in FACE_POINTS])
    if lcd:
        lit = {s for s, v in seg.items() if v < face - 0.5 * (face - min(seg.values()))}
    else:
        lit = {s for s, v in seg.items() if v > face + 0.5 * (max(seg.values()) - face)}
    shapes = {d: {s, DIGIT_VARIANTS.get(d, s)} for d, s in DIGIT_SEGMENTS.items()}
    return next((d for d, options in shapes.items() if "".join(sorted(lit)) in options), "?")


def test_deterministic_frames_of_the_stated_shape():
    spec = replace(SMALL, seed=3, motion="moving", blank_segments=0.3)
    a, b, c = render(spec), render(spec), render(spec, seed=4)
    assert len(a) == spec.frames_per_period * spec.periods
    for fa, fb in zip(a, b):
        assert fa.image.shape == (240, 320, 3) and fa.image.dtype == np.uint8 and fa.corners.shape == (4, 2)
        assert np.array_equal(fa.image, fb.image) and fa.text == fb.text and np.array_equal(fa.corners, fb.corners)
    assert not np.array_equal(a[0].image, c[0].image)


@pytest.mark.parametrize("digits, point", [(1, False), (4, True), (3, False)])
def test_readings_change_exactly_at_period_boundaries(digits, point):
    spec = replace(SMALL, width=160, height=120, digits=digits, decimal_point=point, frames_per_period=2, periods=12)
    frames = render(spec)
    assert [f.period for f in frames] == [t // 2 for t in range(24)]
    texts = [frames[2 * p].text for p in range(12)]
    assert all(frames[2 * p + 1].text == texts[p] for p in range(12))
    assert all(a != b for a, b in zip(texts, texts[1:]))
    for text in texts:
        if digits == 1:
            assert text in "0123456789" and len(text) == 1
            continue
        assert len(text) == digits + point and text.count(".") == point
        if point:
            assert text.index(".") > 0 and text[text.index(".") - 1].isdigit()
        shown = text.replace(".", "")
        assert shown.lstrip(" ").isdigit()                 # blanks only lead


@pytest.mark.parametrize("motion", ["static", "moving"])
def test_corners_hold_the_brightest_led_pixels(motion):
    frames = render(seed=5, motion=motion, lighting=0.0, noise=0.0)
    for f in frames:
        assert np.all(f.corners >= 0) and np.all(f.corners <= [319, 239])
        red = f.image[..., 2].astype(int)
        ys, xs = np.nonzero(red >= red.max() - 3)
        assert inside(f.corners, np.column_stack([xs, ys])).all()


def test_pixels_that_change_with_the_reading_lie_in_the_digit_area():
    frames = render(seed=6)                                 # static, default noise and lighting
    for t in range(SMALL.frames_per_period, len(frames), SMALL.frames_per_period):
        before, after = frames[t - 1], frames[t]
        diff = np.abs(after.image.astype(int) - before.image.astype(int)).max(axis=2)
        ys, xs = np.nonzero(diff > 100)
        assert len(xs) > 20 and inside(after.corners, np.column_stack([xs, ys])).all()


@pytest.mark.parametrize("display, motion", [("led", "static"), ("lcd", "static"), ("led", "moving")])
def test_the_truth_reads_back_from_the_pixels(display, motion):
    spec = replace(SMALL, seed=8, display=display, motion=motion, slant_deg=0.0, frames_per_period=1, periods=10)
    frames = render(spec)
    assert [decode(f, display == "lcd") for f in frames] == [f.text for f in frames]


def test_static_corners_jitter_below_a_pixel_moving_ones_drift():
    still = np.stack([f.corners for f in render(seed=2)])
    assert np.abs(still - still[0]).max() < 1.0
    moving = np.stack([f.corners for f in render(seed=2, motion="moving", frames_per_period=10)])
    steps = np.linalg.norm(np.diff(moving, axis=0), axis=2)
    assert steps.mean() > 0.3 and np.ptp(moving, axis=0).max() > 5


def test_flicker_darkens_segments_only():
    steady, flicker = render(seed=9), render(seed=9, blank_segments=1.0)
    for a, b in zip(steady, flicker):
        area = np.full((240, 320), 255, np.uint8)
        cv2.fillPoly(area, [np.round(a.corners).astype(np.int32)], 0)
        glow = 0.5 * np.linalg.norm(a.corners[3] - a.corners[0])       # the LED halo's reach
        outside = cv2.distanceTransform(area, cv2.DIST_L2, 5) > glow
        assert np.array_equal(a.image[outside], b.image[outside])
        assert b.image[..., 2].astype(int).sum() < a.image[..., 2].astype(int).sum()


def test_write_sequence_round_trips(tmp_path):
    spec = replace(SMALL, digits=2, decimal_point=True, periods=2)
    out = write_sequence(tmp_path / "seq", spec)
    truth = json.loads((out / "truth.json").read_text())
    assert truth["spec"] == json.loads(json.dumps(asdict(spec)))
    frames = render(spec)
    assert [f["file"] for f in truth["frames"]] == [f"frame_{i:04d}.png" for i in range(len(frames))]
    for rec, f in zip(truth["frames"], frames):
        assert np.array_equal(cv2.imread(str(out / rec["file"])), f.image)
        assert rec["text"] == f.text and rec["period"] == f.period
        np.testing.assert_allclose(rec["corners"], f.corners, atol=1e-3)


def test_invalid_spec_is_refused():
    with pytest.raises(ValueError):
        next(panel_sequence(PanelSpec(display="oled")))
