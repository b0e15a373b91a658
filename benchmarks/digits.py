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

Synthetic sequences (``aeromap.digits.simulate``, 640 × 480): per mode, the share of periods whose
voted reading is right and the frames per second of reading alone (rendering not timed; the
hovering method's decision tree is trained once before).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import cv2

from aeromap.digits.image import read_image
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


def score_set(name: str, pairs: list[tuple[Path, str]], show: bool) -> dict:
    """Exact and digits-only rates of aeromap and (if installed) ssocr on one set."""
    have_ssocr = shutil.which("ssocr") is not None
    row = {"set": name, "photos": len(pairs), "exact": 0, "digits": 0, "ssocr_exact": None, "ssocr_digits": None}
    if have_ssocr:
        row["ssocr_exact"] = row["ssocr_digits"] = 0
    seconds = 0.0
    for path, truth in pairs:
        image = cv2.imread(str(path))
        t = time.perf_counter()
        text = read_image(image).text if image is not None else ""
        seconds += time.perf_counter() - t
        row["exact"] += text == truth
        row["digits"] += digits_only(text) == digits_only(truth)
        if show and text != truth:
            print(f"  {name}: {path.name}: read {text!r}, truth {truth!r}")
        if have_ssocr:
            s = ssocr_read(path)
            row["ssocr_exact"] += s == truth
            row["ssocr_digits"] += digits_only(s) == digits_only(truth)
    row["ms_per_photo"] = round(1000 * seconds / max(len(pairs), 1), 1)
    return row


SEQUENCES = {
    "static LED, flicker": PanelSpec(seed=11, motion="static", periods=12, frames_per_period=15, blank_segments=0.2),
    "moving LED": PanelSpec(seed=12, motion="moving", periods=12, frames_per_period=15),
    "static LCD": PanelSpec(seed=13, motion="static", display="lcd", periods=12, frames_per_period=15),
    "moving LCD": PanelSpec(seed=15, motion="moving", display="lcd", periods=12, frames_per_period=15),
    "static 4-digit LED": PanelSpec(seed=16, motion="static", digits=4, decimal_point=True,
                                    periods=12, frames_per_period=15),
    "moving 4-digit LED": PanelSpec(seed=14, motion="moving", digits=4, decimal_point=True,
                                    periods=12, frames_per_period=15),
}


def score_sequence(name: str, spec: PanelSpec) -> dict:
    """Voted period accuracy and reading speed on one synthetic sequence."""
    frames = list(panel_sequence(spec))
    mode = "static" if spec.motion == "static" else "moving"
    reader = SequenceReader(mode, "dark" if spec.display == "lcd" else "bright")
    t = time.perf_counter()
    readings: list[FrameReading] = [reader.read(f"{i}", f.image) for i, f in enumerate(frames)]
    seconds = time.perf_counter() - t
    frame_rate = sum(r.text == f.text.strip() for r, f in zip(readings, frames)) / len(frames)
    return {"sequence": name, "frames": len(frames), "periods": len(true_periods(frames)),
            "periods_right": round(period_accuracy(vote(readings), true_periods(frames)), 3),
            "frames_right": round(frame_rate, 3), "fps": round(len(frames) / seconds, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--show-misses", action="store_true")
    args = parser.parse_args()
    results = {"real": [], "synthetic": []}
    gas = args.data / "sevenseg_gaspumpocr" / "tests"
    sets = [("gaspump single_line", gas / "single_line", gaspump),
            ("gaspump single_line_not_cropped", gas / "single_line_not_cropped", gaspump),
            ("renjith meter crops", args.data / "sevenseg_renjith_meter_crops" / "data" / "ocr_training_data", renjith)]
    print(f"{'set':34s} {'photos':>6s} {'exact':>7s} {'digits':>7s} {'ssocr exact':>12s} {'ssocr digits':>13s} {'ms':>6s}")
    for name, folder, load in sets:
        if not folder.exists():
            print(f"{name}: {folder} not found, skipped")
            continue
        r = score_set(name, load(folder), args.show_misses)
        results["real"].append(r)
        print(f"{name:34s} {r['photos']:6d} {r['exact']:7d} {r['digits']:7d} "
              f"{r['ssocr_exact'] if r['ssocr_exact'] is not None else '-':>12} "
              f"{r['ssocr_digits'] if r['ssocr_digits'] is not None else '-':>13} {r['ms_per_photo']:6.1f}")
    t = time.perf_counter()
    classifier()           # the hovering method's decision tree, trained once per process
    print(f"\nskeleton decision tree trained in {time.perf_counter() - t:.1f} s (once per process, not timed below)")
    print(f"\n{'sequence (640x480)':22s} {'frames':>6s} {'periods':>7s} {'voted right':>11s} "
          f"{'frames right':>12s} {'fps':>6s}")
    for name, spec in SEQUENCES.items():
        r = score_sequence(name, spec)
        results["synthetic"].append(r)
        print(f"{name:22s} {r['frames']:6d} {r['periods']:7d} {r['periods_right']:11.1%} "
              f"{r['frames_right']:12.1%} {r['fps']:6.1f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
