"""Seven-segment reading: accuracy on the real sets beside ssocr, and speed and period accuracy on
synthetic drone sequences.

    python benchmarks/digits.py                 # everything
    python benchmarks/digits.py --json out.json
    python benchmarks/digits.py --show-misses   # list what was misread

Real sets (``../shared/data`` beside the repository, or ``--data``): gas-pump photos, cropped
and uncropped (reading = file name, 'A' = decimal point, trailing 'Z' = variant), and the
renjith meter crops (``gt.txt``). ssocr (Debian package ``ssocr``), when on the PATH, runs with
the best single configuration found for these photos (``-d -1 -c digits -T closing 1``); it has
no decimal point in that configuration, so both tools are also scored on the digits alone.

Three readers on each set: the hand-tuned rules (``read_image``, still the default), the learnt
recogniser on the whole image (``learnt row``: ``read_row``, the set's crops as they are) and on
the display it finds in the photo (``learnt photo``: ``read_photo``). None of these photos was
used to train or tune the learnt one. Per set:
exact, digits-only and integer-part rates, the share read with confidence ≥ 0.9 and how many of
those are right, and milliseconds per photo.

Synthetic sequences (``aeromap.digits.simulate``, 640 × 480): per sequence and reader (learnt,
rules), the share of periods whose voted reading is right and the frames per second of reading
alone (rendering not timed).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import cv2

from aeromap.digits.find import read_photo
from aeromap.digits.image import read_image
from aeromap.digits.recognise import read_row
from aeromap.digits.sequence import READERS as SEQUENCE_READERS
from aeromap.digits.sequence import FrameReading, SequenceReader, period_accuracy, vote
from aeromap.digits.simulate import PanelSpec, panel_sequence, true_periods
from aeromap.digits.skeleton import classifier

DATA = Path(os.environ.get("AEROMAP_SHARED_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data")
SSOCR = ["ssocr", "-d", "-1", "-c", "digits", "-T", "closing", "1"]


def gaspump(folder: Path) -> list[tuple[Path, str]]:
    """(photo, reading) of a GasPumpOCR test folder."""
    return [(p, p.stem.rstrip("Z").replace("A", ".")) for p in sorted(folder.iterdir())]


def renjith(folder: Path) -> list[tuple[Path, str]]:
    """(crop, reading) from ``gt.txt``."""
    pairs = []
    for line in (folder / "gt.txt").read_text().splitlines():
        name, _, text = line.partition("\t")
        if text and (folder / name).exists():
            pairs.append((folder / name, text.strip()))
    return pairs


def ssocr_read(path: Path) -> str:
    """ssocr's reading of one photo ('' on failure)."""
    try:
        out = subprocess.run(SSOCR + [str(path)], capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired:
        return ""
    return out.stdout.strip()


def digits_only(text: str) -> str:
    return re.sub(r"[^0-9]", "", text)


def _rules(image) -> tuple[str, float]:
    r = read_image(image)
    return r.text, r.confidence


def _learnt_row(image) -> tuple[str, float]:
    r = read_row(image)
    return r.text, r.confidence


def _learnt_photo(image) -> tuple[str, float]:
    r = read_photo(image)
    return r.text, r.confidence


#: name → (image → (text, confidence)): the hand-tuned rules (``read_image``, the default), the
#: learnt recogniser on the whole image (the set's crop as it is), and on the display it finds.
READERS = {"rules": _rules, "learnt row": _learnt_row, "learnt photo": _learnt_photo}


def simulated_frames(seeds: range = range(700, 730)) -> list[tuple[Path, str]]:
    """(frame file, reading) of single frames of the panel simulator (LED and LCD, 1–5 digits,
    a hovering camera), written to a temporary folder: photos with the display somewhere on a
    wall full of clutter, with exact truth."""
    folder = Path(tempfile.mkdtemp(prefix="aeromap-digit-frames-"))
    pairs = []
    for seed in seeds:
        for display in ("led", "lcd"):
            digits = 1 + seed % 5
            spec = PanelSpec(seed=seed, display=display, motion="moving", digits=digits, decimal_point=digits > 1,
                             periods=1, frames_per_period=1)
            frame = next(iter(panel_sequence(spec)))
            path = folder / f"{seed}_{display}.png"
            cv2.imwrite(str(path), frame.image)
            pairs.append((path, frame.text.strip()))
    return pairs


def score_set(name: str, pairs: list[tuple[Path, str]], show: bool) -> list[dict]:
    """Per reader (and ssocr, if installed): exact and digits-only rates, integer part right,
    milliseconds per photo, and the calibration: the share of readings with confidence ≥ 0.9 and
    how many of them are right."""
    images = [(cv2.imread(str(p)), truth, p) for p, truth in pairs]
    rows = []
    for reader, read in READERS.items():
        row = {"set": name, "reader": reader, "photos": len(pairs), "exact": 0, "digits": 0, "integer": 0,
               "sure": 0, "sure_right": 0}
        seconds = 0.0
        for image, truth, path in images:
            t = time.perf_counter()
            text, confidence = read(image) if image is not None else ("", 0.0)
            seconds += time.perf_counter() - t
            row["exact"] += text == truth
            row["digits"] += digits_only(text) == digits_only(truth)
            row["integer"] += text.split(".")[0] == truth.split(".")[0]
            row["sure"] += confidence >= 0.9
            row["sure_right"] += confidence >= 0.9 and text == truth
            if show and text != truth:
                print(f"  {name} [{reader}]: {path.name}: read {text!r} ({confidence:.2f}), truth {truth!r}")
        row["ms_per_photo"] = round(1000 * seconds / max(len(pairs), 1), 1)
        rows.append(row)
    if shutil.which("ssocr") is not None:
        reads = [ssocr_read(p) if p.exists() else "" for _, _, p in images]
        rows.append({"set": name, "reader": "ssocr", "photos": len(pairs),
                     "exact": sum(s == t for s, (_, t, _) in zip(reads, images)),
                     "digits": sum(digits_only(s) == digits_only(t) for s, (_, t, _) in zip(reads, images)),
                     "integer": sum(s.split(".")[0] == t.split(".")[0] for s, (_, t, _) in zip(reads, images)),
                     "sure": None, "sure_right": None, "ms_per_photo": None})
    return rows


def _print_rows(rows: list[dict]) -> None:
    for r in rows:
        n = r["photos"]
        sure = "-" if r["sure"] is None else f"{r['sure'] / n:6.0%} {r['sure_right'] / max(r['sure'], 1):6.0%}"
        ms = "-" if r["ms_per_photo"] is None else f"{r['ms_per_photo']:.0f}"
        print(f"{r['set']:32s} {r['reader']:13s} {n:5d} {r['exact'] / n:6.1%} {r['digits'] / n:7.1%} "
              f"{r['integer'] / n:8.1%} {sure:>14s} {ms:>6s}")


def _sequences() -> dict[str, PanelSpec]:
    """LED (with refresh flicker) and LCD, landed and hovering, 1 and 4 digits, readings that
    last 15 frames and 4 frames: 16 sequences of 12 periods, each its own seed."""
    specs = {}
    for k, (display, motion, digits, frames) in enumerate(itertools.product(
            ("led", "lcd"), ("static", "moving"), (1, 4), (15, 4))):
        flicker = 0.2 if display == "led" and motion == "static" else 0.0
        name = f"{motion} {digits}-digit {display.upper()}, {frames} frames"
        specs[name] = PanelSpec(seed=300 + k, display=display, motion=motion, digits=digits, decimal_point=digits > 1,
                                periods=12, frames_per_period=frames, blank_segments=flicker)
    return specs


def score_sequence(name: str, spec: PanelSpec, reader: str) -> dict:
    """Voted period accuracy and reading speed of one reader (``SequenceReader``'s ``reader``) on
    one synthetic sequence."""
    frames = list(panel_sequence(spec))
    mode = "static" if spec.motion == "static" else "moving"
    sequence = SequenceReader(mode, "dark" if spec.display == "lcd" else "bright", reader=reader)
    t = time.perf_counter()
    readings: list[FrameReading] = [sequence.read(f"{i}", f.image) for i, f in enumerate(frames)]
    seconds = time.perf_counter() - t
    frame_rate = sum(r.text == f.text.strip() for r, f in zip(readings, frames)) / len(frames)
    return {"sequence": name, "reader": reader, "frames": len(frames), "periods": len(true_periods(frames)),
            "periods_right": round(period_accuracy(vote(readings), true_periods(frames)), 3),
            "frames_right": round(frame_rate, 3), "fps": round(len(frames) / seconds, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--show-misses", action="store_true")
    args = parser.parse_args()
    results = {"sets": [], "sequences": []}
    gas = args.data / "sevenseg_gaspumpocr" / "tests"
    sets = [("gaspump single_line", gas / "single_line", gaspump),
            ("gaspump single_line_not_cropped", gas / "single_line_not_cropped", gaspump),
            ("renjith meter crops", args.data / "sevenseg_renjith_meter_crops" / "data" / "ocr_training_data", renjith)]
    print(f"{'set':32s} {'reader':13s} {'n':>5s} {'exact':>6s} {'digits':>7s} {'integer':>8s} "
          f"{'conf>=0.9, right':>16s} {'ms':>6s}")
    for name, folder, load in sets:
        if not folder.exists():
            print(f"{name}: {folder} not found, skipped")
            continue
        rows = score_set(name, load(folder), args.show_misses)
        results["sets"].extend(rows)
        _print_rows(rows)
    rows = score_set("simulated panel frames", simulated_frames(), args.show_misses)
    results["sets"].extend(rows)
    _print_rows(rows)
    classifier()           # the hovering method's decision tree, trained once per process (not timed)
    print(f"\n{'sequence (640x480)':32s} {'reader':7s} {'frames':>6s} {'periods':>7s} {'voted right':>11s} "
          f"{'frames right':>12s} {'fps':>6s}")
    for (name, spec), reader in itertools.product(_sequences().items(), SEQUENCE_READERS):
        r = score_sequence(name, spec, reader)
        results["sequences"].append(r)
        print(f"{name:32s} {reader:7s} {r['frames']:6d} {r['periods']:7d} {r['periods_right']:11.1%} "
              f"{r['frames_right']:12.1%} {r['fps']:6.1f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
