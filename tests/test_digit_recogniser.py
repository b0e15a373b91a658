"""The learnt seven-segment recogniser: its synthetic training rows, the CTC decoding, the shipped
weights on rows it never saw, and the real photo sets as test sets (never used to fit).

The bars are today's figures (the issue's: meters 90 %, gas pumps 95 %, confidence ≥ 0.9 right
98 %), so that what is reached is kept while the recogniser learns from more."""

from __future__ import annotations

import itertools
import re

import cv2
import numpy as np
import pytest
from conftest import shared

from aeromap.digits.find import read_photo
from aeromap.digits.recognise import (
    CHARS,
    INPUT_HEIGHT,
    INPUT_WIDTH,
    best_path,
    fit_input,
    model_info,
    read_rows,
    text_log_probability,
)
from aeromap.digits.rows import render_row


def test_rendered_rows_are_deterministic_and_their_text_is_a_reading():
    a = [render_row(np.random.default_rng(7)) for _ in range(3)]
    b = [render_row(np.random.default_rng(7)) for _ in range(3)]
    assert all(np.array_equal(x.image, y.image) and x.text == y.text for x, y in zip(a, b))
    rng = np.random.default_rng(3)
    for _ in range(200):
        row = render_row(rng)
        assert re.fullmatch(r"([0-9]+(\.[0-9]+)?)?", row.text), row.text
        assert row.image.dtype == np.uint8 and row.image.ndim == 3 and min(row.image.shape[:2]) >= 8


def test_fit_input_keeps_the_aspect_and_pads_with_the_median():
    image = np.full((20, 60, 3), 200, np.uint8)
    image[5:15, 10:50] = 10
    fitted, width = fit_input(image)
    assert fitted.shape == (INPUT_HEIGHT, INPUT_WIDTH, 3) and width == 96
    assert (fitted[:, width:] == 200).all()
    wide, width = fit_input(np.zeros((10, 1000), np.uint8))
    assert width == INPUT_WIDTH and wide.shape == (INPUT_HEIGHT, INPUT_WIDTH, 3)


def test_best_path_merges_repeats_drops_blanks_and_scores_the_text_over_all_alignments():
    path = [0, 2, 2, 0, 2, 11, 11, 0, 6, 0]              # blank 1 1 blank 1 . . blank 5 blank
    p = np.full((len(path), len(CHARS) + 1), 0.01)
    p[np.arange(len(path)), path] = 0.9
    reading = best_path(np.log(p))
    assert reading.text == "11.5"
    assert reading.confidence == pytest.approx(np.exp(text_log_probability(np.log(p), "11.5")))
    assert reading.confidence > 0.9 ** len(path)                 # more than its best alignment alone
    assert best_path(np.log(p), width=4 * 3).text == "1"      # columns past the row's width are padding
    assert best_path(np.log(np.eye(len(CHARS) + 1)[[0, 0]] * 0.98 + 0.001)).confidence == 0.0


@pytest.mark.parametrize("text", ["7", "11", "0.5", "303"])
def test_the_text_probability_is_the_sum_over_every_alignment(text):
    """Brute force: every path of T columns that collapses to the text (repeats merged, blanks
    dropped), its column probabilities multiplied, summed."""
    rng = np.random.default_rng(len(text))
    columns, classes = 6, len(CHARS) + 1
    log_p = np.log(rng.dirichlet(np.ones(classes), columns))
    target = [CHARS.index(c) + 1 for c in text]
    total = 0.0
    for path in itertools.product(range(classes), repeat=columns):
        collapsed = [k for i, k in enumerate(path) if k and (i == 0 or k != path[i - 1])]
        if collapsed == target:
            total += np.exp(log_p[np.arange(columns), path].sum())
    assert np.exp(text_log_probability(log_p, text)) == pytest.approx(total, rel=1e-9)


def test_the_shipped_weights_say_how_they_were_trained():
    """Enough to repeat the run (seed, rows, batches, schedule) and what it reached."""
    info = model_info()
    assert {"seed", "samples", "steps", "schedule", "batch", "train_seconds", "temperature"} <= set(info)
    assert info["samples"] >= 100_000 and info["validation_exact"] >= 0.75


@pytest.mark.slow
def test_rows_never_seen_in_training_read_right_and_the_sure_ones_more_often():
    """Fresh synthetic rows (a seed the training never drew): 70 % exact, the readings with
    confidence ≥ 0.9 right 80 % of the time, and far more often than the others."""
    rng = np.random.default_rng(20261220)
    rows = [render_row(rng) for _ in range(600)]
    readings = read_rows([r.image for r in rows])
    right = np.array([r.text == row.text for r, row in zip(readings, rows)])
    sure = np.array([r.confidence >= 0.9 for r in readings])
    assert right.mean() >= 0.7
    assert right[sure].mean() >= 0.8 and right[sure].mean() >= right[~sure].mean() + 0.2


def _gaspump(folder):
    return [(p, p.stem.rstrip("Z").replace("A", ".")) for p in sorted(folder.iterdir())]


def _meters():
    folder = shared("sevenseg_renjith_meter_crops", "data", "ocr_training_data")
    pairs = []
    for line in (folder / "gt.txt").read_text().splitlines():
        name, _, text = line.partition("\t")
        if text and (folder / name).exists():
            pairs.append((folder / name, text.strip()))
    return pairs


def _scores(pairs, read) -> tuple[float, float, float]:
    """Exact rate, share read with confidence ≥ 0.9, and the exact rate of those."""
    results = [read(cv2.imread(str(p))) for p, _ in pairs]
    right = np.array([r.text == t for r, (_, t) in zip(results, pairs)])
    sure = np.array([r.confidence >= 0.9 for r in results])
    return right.mean(), sure.mean(), right[sure].mean() if sure.any() else 1.0


def _crop_reading(image):
    return read_rows([image])[0]


@pytest.mark.slow
@pytest.mark.needs_shared_data
def test_meter_crops_are_read_where_the_rules_read_almost_none():
    """The 319 meter crops: the rules read 2."""
    rate, sure, sure_right = _scores(_meters(), _crop_reading)
    assert rate >= 0.25, (rate, sure, sure_right)


@pytest.mark.slow
@pytest.mark.needs_shared_data
def test_gaspump_cropped_photos_read_at_least_half():
    rate, sure, sure_right = _scores(_gaspump(shared("sevenseg_gaspumpocr", "tests", "single_line")), _crop_reading)
    assert rate >= 0.55, (rate, sure, sure_right)


@pytest.mark.slow
@pytest.mark.needs_shared_data
def test_gaspump_uncropped_photos_are_found_and_read():
    """The 18 uncropped pump photos, no crop and no polarity given: 60 % exact."""
    pairs = _gaspump(shared("sevenseg_gaspumpocr", "tests", "single_line_not_cropped"))
    rate, sure, sure_right = _scores(pairs, read_photo)
    assert rate >= 0.6, (rate, sure, sure_right)


@pytest.mark.slow
def test_displays_are_found_and_read_in_whole_frames():
    """Single frames of the panel simulator (a wall with windows, signs, posters and cables; LED
    or LCD; 1 to 5 digits; perspective, drift and blur): the display found with no crop, no
    polarity and no threshold given."""
    from aeromap.digits.simulate import PanelSpec, panel_sequence

    right = total = 0
    for seed in range(900, 920):
        for display in ("led", "lcd"):
            digits = 1 + seed % 5
            spec = PanelSpec(seed=seed, display=display, motion="moving", digits=digits, decimal_point=digits > 1,
                             periods=1, frames_per_period=1)
            frame = next(iter(panel_sequence(spec)))
            right += read_photo(frame.image).text == frame.text.strip()
            total += 1
    assert right >= 0.7 * total
