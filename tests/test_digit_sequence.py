"""Sequences of a seven-segment panel: the vote over frames, the landed and hovering methods on
synthetic drone videos with exact truth, and the ``aeromap digits`` command's JSON Lines."""

from __future__ import annotations

import itertools
import json

import cv2
import pytest
from click.testing import CliRunner

from aeromap.cli import main
from aeromap.digits.sequence import READERS, FrameReading, SequenceReader, period_accuracy, vote
from aeromap.digits.simulate import PanelSpec, panel_sequence, true_periods, write_sequence


def _readings(texts: list[str]) -> list[FrameReading]:
    return [FrameReading(i, str(i), t, 1.0 if t else 0.0) for i, t in enumerate(texts)]


def test_vote_removes_isolated_misreadings_and_keeps_each_change():
    texts = list("3333833333") + ["", ""] + list("7777177777") + list("11111")
    periods = vote(_readings(texts))
    assert [(p.first, p.last, p.text) for p in periods] == [(0, 10, "3"), (11, 21, "7"), (22, 26, "1")]
    assert periods[0].agreement == pytest.approx(9 / 11)


def test_period_accuracy_counts_the_truth_periods_covered_by_the_right_reading():
    periods = vote(_readings(list("5555566666") + list("99999")))
    assert period_accuracy(periods, [(0, 4, "5"), (5, 9, "6"), (10, 14, "9")]) == 1.0
    assert period_accuracy(periods, [(0, 4, "5"), (5, 9, "8"), (10, 14, "9")]) == pytest.approx(2 / 3)


def _period_rate(specs: list[PanelSpec], mode: str, reader: str = "learnt") -> float:
    right = total = 0
    for spec in specs:
        frames = list(panel_sequence(spec))
        sequence = SequenceReader(mode, "dark" if spec.display == "lcd" else "bright", reader=reader)
        readings = [sequence.read(str(i), f.image) for i, f in enumerate(frames)]
        truth = true_periods(frames)
        right += period_accuracy(vote(readings), truth) * len(truth)
        total += len(truth)
    return right / total


@pytest.mark.slow
@pytest.mark.parametrize("reader", READERS)
def test_static_camera_reads_at_least_99_percent_of_periods(reader):
    """Landed: LED with refresh flicker (a fifth of the lit segments dark per frame) and LCD."""
    specs = [PanelSpec(seed=s, motion="static", periods=10, frames_per_period=12, blank_segments=0.2)
             for s in (101, 102, 103)]
    specs += [PanelSpec(seed=104, motion="static", display="lcd", periods=10, frames_per_period=12)]
    assert _period_rate(specs, "static", reader) >= 0.99


@pytest.mark.slow
@pytest.mark.parametrize("reader", READERS)
def test_hovering_camera_reads_at_least_95_percent_of_periods(reader):
    """Hovering: drift, rolling-shutter wobble and motion blur, LED and LCD."""
    specs = [PanelSpec(seed=s, motion="moving", periods=10, frames_per_period=12) for s in (201, 202, 203)]
    specs += [PanelSpec(seed=204, motion="moving", display="lcd", periods=10, frames_per_period=12)]
    assert _period_rate(specs, "moving", reader) >= 0.95


@pytest.mark.slow
def test_readings_of_four_frames_are_read_by_the_learnt_recogniser():
    """Readings that last 4 frames, on panels of 1 digit and of 4 (leading blanks, a decimal
    point), LED (landed: with refresh flicker) and LCD, landed and hovering: 90 % of periods."""
    specs = [PanelSpec(seed=400 + k, display=display, motion=motion, digits=digits, decimal_point=digits > 1,
                       periods=10, frames_per_period=4,
                       blank_segments=0.2 if display == "led" and motion == "static" else 0.0)
             for k, (display, motion, digits) in enumerate(itertools.product(("led", "lcd"), ("static", "moving"), (1, 4)))]
    rate = sum(_period_rate([s], s.motion) for s in specs) / len(specs)
    assert rate >= 0.9


def test_digits_command_writes_json_lines_for_frames_then_periods(tmp_path):
    spec = PanelSpec(seed=5, periods=3, frames_per_period=6, noise=2.0)
    folder = write_sequence(tmp_path / "seq", spec)
    (folder / "zz_broken.png").write_bytes(b"not an image")
    result = CliRunner().invoke(main, ["digits", str(folder), "--json", "--polarity", "bright", "--mode", "static"])
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    frames = [x for x in lines if x["type"] == "frame"]
    periods = [x for x in lines if x["type"] == "period"]
    assert len(frames) == 18                       # the broken file is skipped, not fatal
    assert lines.index(periods[0]) == len(frames)  # periods come after all frames
    assert {"frame", "source", "text", "confidence", "quad"} <= set(frames[0])
    assert {"period", "first_frame", "last_frame", "text", "frames", "agreement"} <= set(periods[0])
    assert sum(p["frames"] for p in periods) == 18
    truth = json.loads((folder / "truth.json").read_text())["frames"]
    assert [p["text"] for p in periods] == [truth[i]["text"].strip() for i in (0, 6, 12)]


def test_digits_command_reads_red_leds_by_their_colour(tmp_path):
    spec = PanelSpec(seed=8, periods=3, frames_per_period=6, noise=2.0, color=(255, 40, 30))
    folder = write_sequence(tmp_path / "seq", spec)
    result = CliRunner().invoke(main, ["digits", str(folder), "--json", "--color", "red"])
    assert result.exit_code == 0, result.output
    periods = [x["text"] for x in map(json.loads, result.stdout.splitlines()) if x["type"] == "period"]
    truth = json.loads((folder / "truth.json").read_text())["frames"]
    assert periods == [truth[i]["text"].strip() for i in (0, 6, 12)]


def test_digits_command_refuses_an_unknown_colour(tmp_path):
    result = CliRunner().invoke(main, ["digits", str(tmp_path), "--color", "purple"])
    assert result.exit_code == 1 and "colour 'purple'" in result.output


def test_digits_command_names_a_missing_input(tmp_path):
    result = CliRunner().invoke(main, ["digits", str(tmp_path / "nothing.png")])
    assert result.exit_code == 1
    assert "nothing.png: no such file" in result.output


def test_digits_command_reads_a_video(tmp_path):
    spec = PanelSpec(seed=6, periods=2, frames_per_period=8, noise=2.0)
    frames = list(panel_sequence(spec))
    path = tmp_path / "panel.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (spec.width, spec.height))
    for f in frames:
        writer.write(f.image)
    writer.release()
    result = CliRunner().invoke(main, ["digits", str(path), "--json", "--polarity", "bright"])
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert sum(x["type"] == "frame" for x in lines) == 16
    periods = [x["text"] for x in lines if x["type"] == "period"]
    assert periods == [frames[0].text.strip(), frames[8].text.strip()]


def test_a_change_of_reading_ends_the_integration(tmp_path):
    """Two readings of four frames each: two periods, "6" then "3" (integrated together, the
    frames across the change would read "8")."""
    runner = CliRunner()
    assert runner.invoke(main, ["simulate-panel", str(tmp_path / "p"), "--periods", "2",
                                "--frames-per-period", "4"]).exit_code == 0
    truth = json.loads((tmp_path / "p" / "truth.json").read_text())["frames"]
    result = runner.invoke(main, ["digits", str(tmp_path / "p"), "--json", "--polarity", "bright"])
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    periods = [x for x in lines if x["type"] == "period"]
    assert [p["text"] for p in periods] == [truth[0]["text"], truth[4]["text"]] == ["6", "3"]
    assert [(p["first_frame"], p["last_frame"]) for p in periods] == [(0, 3), (4, 7)]
