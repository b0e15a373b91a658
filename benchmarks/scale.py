#!/usr/bin/env python
"""Full mode as the survey grows: simulated blocks of 100, 500 and 2,000 photos over one scene.

Each survey is rendered once (``aeromap.simulate``, 1200 × 900 px photos, GSD 6.7 cm, the
simulator's tag noise: GPS 1.5 m, angles 1.5°) into ``--work`` and kept there for the next run;
then ``aeromap map IMAGES -o OUT`` (full mode, the local process pool) runs in a process of its
own, after waiting for a quiet machine. Per size it prints:

* wall seconds per photo, and each stage's share (from ``report.json``);
* peak memory: the RSS of the map process and all its workers summed, sampled every 0.5 s;
* registered photos (of all), and the camera-centre RMSE against the truth (m);
* throughput: photos per hour per core, as they are and in 12 MP equivalents (pixels / 12e6).

Besides the three sizes, block ``12mp`` is 64 photos of 4000 × 3000 px (GSD 3.3 cm): the
throughput of real 12 MP photos, measured rather than scaled by pixels.

The bars (issue 20): time per photo at the largest size ≤ 1.5 × at 100, peak memory ≤ 1.5 ×,
every photo registered, the centre RMSE no worse than at 100; ≥ 300 12-MP photos per hour per core.

    python benchmarks/scale.py [--blocks 100 500 2000 12mp] [--work DIR] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import peers  # noqa: E402
from peers import run_process, wait_for_quiet  # noqa: E402

from aeromap.camera import load_cameras  # noqa: E402
from aeromap.simulate import SurveySpec, simulate  # noqa: E402

#: Memory is sampled every this many seconds (runs take minutes; sampling costs CPU).
peers.SAMPLE_S = 0.5

#: Each block's survey: the three sizes of 1200 × 900 px photos, and 64 photos of 12 MP.
BLOCKS = {
    "100": SurveySpec(lines=10, photos_per_line=10, image_width=1200, image_height=900),
    "500": SurveySpec(lines=20, photos_per_line=25, image_width=1200, image_height=900),
    "2000": SurveySpec(lines=40, photos_per_line=50, image_width=1200, image_height=900),
    "12mp": SurveySpec(lines=8, photos_per_line=8, image_width=4000, image_height=3000, altitude=100.0,
                       texture_res=0.03),
}
#: The block the others of its photo size are compared with (time and memory per photo).
BASE = "100"


def survey(work: Path, block: str) -> Path:
    """The folder (images/, truth/) of ``block``'s survey, rendered if not there yet."""
    root = work / f"survey{block}"
    if not (root / "truth" / "survey.json").exists():
        start = time.perf_counter()
        simulate(root, BLOCKS[block])
        print(f"rendered block {block} in {time.perf_counter() - start:.0f} s", flush=True)
    return root


def centre_rmse(cameras: Path, truth: Path) -> float:
    """RMS distance (m) of the mapped camera centres from the true ones."""
    _, ours = load_cameras(cameras)
    _, true = load_cameras(truth)
    errors = [ours[name][1].C - true[name][1].C for name in ours]
    return float(np.sqrt(np.mean(np.sum(np.square(errors), axis=1))))


def measure(root: Path, block: str, out: Path) -> dict:
    cmd = [sys.executable, "-c", "from aeromap.cli import main; main()", "map", str(root / "images"),
           "-o", str(out), "--quiet"]
    run = run_process(cmd, out.with_suffix(".log"))
    if run["returncode"] != 0:
        return {"block": block, "error": f"exit {run['returncode']}: see {out.with_suffix('.log')}"}
    report = json.loads((out / "report.json").read_text())
    stages = {name: round(s["seconds"], 1) for name, s in report["stages"].items()}
    spec = BLOCKS[block]
    size = spec.lines * spec.photos_per_line
    megapixels = spec.image_width * spec.image_height / 1e6
    cores = os.cpu_count() or 1
    return {"block": block, "size": size, "seconds": run["seconds"], "seconds_per_photo": round(run["seconds"] / size, 3),
            "peak_mb": run["peak_mb"], "registered": report["stages"]["sfm"].get("registered"),
            "centre_rmse_m": round(centre_rmse(out / "cameras.json", root / "truth" / "poses.json"), 3),
            "photos_per_core_hour": round(size / (run["seconds"] / 3600) / cores, 1),
            "photos_12mp_per_core_hour": round(size * megapixels / 12 / (run["seconds"] / 3600) / cores, 1),
            "stages_s": stages, "sfm_steps_s": report["stages"]["sfm"].get("steps_s")}


def print_table(results: list[dict]) -> None:
    print("\nblock | photos | s/photo | peak MB | registered | centre RMSE m | photos/h/core | 12-MP photos/h/core")
    print("---|---:|---:|---:|---:|---:|---:|---:")
    done = [r for r in results if "error" not in r]
    for r in results:
        if "error" in r:
            print(f"{r['block']} | {r['error']}")
            continue
        print(f"{r['block']} | {r['size']} | {r['seconds_per_photo']:.2f} | {r['peak_mb']:.0f} | "
              f"{r['registered']}/{r['size']} | {r['centre_rmse_m']:.3f} | {r['photos_per_core_hour']:.0f} | "
              f"{r['photos_12mp_per_core_hour']:.0f}")
    for r in done:
        print(f"{r['block']}: stages {r['stages_s']}, sfm steps {r['sfm_steps_s']}")
    base = next((r for r in done if r["block"] == BASE), None)
    for r in done:
        same_photos = (BLOCKS[r["block"]].image_width, BLOCKS[r["block"]].image_height) == (
            BLOCKS[BASE].image_width, BLOCKS[BASE].image_height)
        if base and r is not base and same_photos:
            print(f"{r['block']} vs {BASE}: time per photo ×{r['seconds_per_photo'] / base['seconds_per_photo']:.2f} "
                  f"(bar 1.5), peak memory ×{r['peak_mb'] / base['peak_mb']:.2f} (bar 1.5)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--blocks", nargs="+", default=list(BLOCKS), choices=list(BLOCKS))
    parser.add_argument("--work", type=Path, default=Path("/tmp/aeromap-scale"))
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--max-load", type=float, default=0.5, help="wait for a 1-minute load at most this")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    results = []
    for block in args.blocks:
        root = survey(args.work, block)
        quiet = wait_for_quiet(args.max_load, 300)
        out = args.work / f"map{block}"
        shutil.rmtree(out, ignore_errors=True)
        results.append({**measure(root, block, out), "quiet": quiet})
        print(json.dumps(results[-1]), flush=True)
    print_table(results)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
