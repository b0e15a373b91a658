"""``aeromap live`` against the batch quick-mode map of the same photos, in one run.

A simulated survey of 12 MP photos (4000 × 3000) is copied into a watched folder one photo at a
time, each written in chunks over ~0.2 s as from a card, every ``--interval`` seconds. For every
photo it measures the time from the moment its last byte was written to the moment its tiles (top
zoom and the pyramid above) are on disk. Then it compares the live map's top zoom with the batch
``aeromap map --mode quick`` orthophoto (phase correlation on blocks) and times the batch map.

    python benchmarks/live.py                      # renders the survey into /tmp/aeromap-live-bench
    python benchmarks/live.py --survey DIR         # reuse a rendered survey (DIR/images)

A plain live map and one with ``--refine`` (each photo moved onto the ones before it) are flown
over the level plane at the take-off height, and, where the survey has its truth, both again over
the true DTM (``--dem``); each map is then measured on bare ground against the true orthophoto
once one overall similarity is removed.

Targets (issue 5): median latency ≤ 2 s per photo; live map within 3 GSD of the batch map.
"""

from __future__ import annotations

import argparse
import json
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from aeromap.live import LiveConfig, LiveMap
from aeromap.pipeline import MapConfig, Mode, run_map
from aeromap.quality import bare_ground, measure_offsets
from aeromap.simulate import SurveySpec, simulate

SURVEY = SurveySpec(seed=5, image_width=4000, image_height=3000, lines=3, photos_per_line=8, altitude=80.0)


def land(src: Path, dest: Path, chunks: int = 4, pause_s: float = 0.05) -> float:
    """Write ``src`` to ``dest`` in chunks (as a card reader would); the time the last byte landed."""
    data = src.read_bytes()
    step = len(data) // chunks + 1
    with open(dest, "wb") as fh:
        for i in range(0, len(data), step):
            fh.write(data[i:i + step])
            fh.flush()
            time.sleep(pause_s)
    return time.time()


def run_live(images: list[Path], root: Path, interval_s: float, config: LiveConfig) -> tuple[list[float], list[dict], float]:
    """Latencies (s) per photo, the live map's results, and the wall time of the whole flight."""
    watch, out = root / "watch", root / "live"
    shutil.rmtree(root, ignore_errors=True)
    watch.mkdir(parents=True)
    live = LiveMap(out, config)
    done: dict[str, float] = {}
    results: list[dict] = []

    def on_photo(result: dict) -> None:
        done[result["image"]] = time.time()
        results.append(result)

    stop = threading.Event()
    watcher = threading.Thread(target=live.watch, args=(watch, stop), kwargs={"on_photo": on_photo})
    watcher.start()
    landed: dict[str, float] = {}
    start = time.time()
    try:
        for path in images:
            t0 = time.time()
            landed[path.name] = land(path, watch / path.name)
            time.sleep(max(0.0, interval_s - (time.time() - t0)))
        deadline = time.time() + 120
        while len(done) < len(images) and time.time() < deadline:
            time.sleep(0.05)
    finally:
        stop.set()
        watcher.join()
    wall = time.time() - start
    live.export(out / "orthophoto.tif")
    live.close()
    return [done[name] - landed[name] for name in landed if name in done], results, wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--survey", type=Path, help="a rendered survey (with images/)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/aeromap-live-bench"))
    parser.add_argument("--interval", type=float, default=2.5, help="seconds between photos (default 2.5)")
    args = parser.parse_args()
    survey = args.survey or args.work / "survey"
    if not (survey / "images").is_dir():
        print(f"rendering {SURVEY.lines * SURVEY.photos_per_line} photos of "
              f"{SURVEY.image_width} x {SURVEY.image_height} into {survey} ...")
        simulate(survey, SURVEY)
    images = sorted((survey / "images").glob("*.JPG"))

    t0 = time.perf_counter()
    batch = run_map(survey / "images", args.work / "batch", MapConfig(mode=Mode.QUICK))
    batch_s = time.perf_counter() - t0
    gsd = batch["gsd_m"]
    truth = survey / "truth"
    ground = bare_ground(truth / "dsm.tif", truth / "dtm.tif") if (truth / "dsm.tif").is_file() else None
    figures = {"photos": len(images), "interval_s": args.interval, "gsd_m": gsd, "batch_quick_s": batch_s}
    if ground:
        figures["batch_vs_truth_relative_rmse_m"] = measure_offsets(
            args.work / "batch" / "orthophoto.tif", truth / "ortho.tif", res=gsd, select=ground).relative_rmse_m
    flights = {"live": LiveConfig(), "live_refined": LiveConfig(refine=True)}
    if (truth / "dtm.tif").is_file():        # the same over the true terrain
        flights.update(live_dem=LiveConfig(dem=truth / "dtm.tif"),
                       live_refined_dem=LiveConfig(dem=truth / "dtm.tif", refine=True))
    for name, config in flights.items():
        latencies, results, wall = run_live(images, args.work / name, args.interval, config)
        live_map = args.work / name / "live" / "orthophoto.tif"
        offsets = measure_offsets(live_map, args.work / "batch" / "orthophoto.tif", res=gsd)
        mapped = [r for r in results if "tiles" in r]
        figures[name] = {
            "mapped": len(mapped), "latency_median_s": float(np.median(latencies)),
            "latency_p90_s": float(np.percentile(latencies, 90)), "latency_max_s": float(np.max(latencies)),
            "processing_median_s": float(np.median([r["seconds"] for r in mapped])),
            "tiles_per_photo_median": float(np.median([r["tiles"] + r["parents"] for r in mapped])),
            "flight_wall_s": wall, "vs_batch_rmse_gsd": offsets.rmse_m / gsd,
            "vs_batch_median_shift_gsd": float(np.hypot(*offsets.median_m)) / gsd,
            "blocks_compared": len(offsets.shifts),
        }
        if ground:
            figures[name]["vs_truth_relative_rmse_m"] = measure_offsets(
                live_map, truth / "ortho.tif", res=gsd, select=ground).relative_rmse_m
    print(json.dumps(figures, indent=1))
    live = figures["live"]
    print(f"median latency {live['latency_median_s']:.2f} s (target ≤ 2 s): "
          f"{'met' if live['latency_median_s'] <= 2 else 'NOT met'}; with --refine "
          f"{figures['live_refined']['latency_median_s']:.2f} s")
    print(f"live vs batch quick map: RMSE {live['vs_batch_rmse_gsd']:.2f} GSD (target ≤ 3): "
          f"{'met' if live['vs_batch_rmse_gsd'] <= 3 else 'NOT met'}")
    print(f"batch quick map of all {len(images)} photos: {batch_s:.1f} s = {batch_s / len(images):.2f} s per photo; "
          f"live: {live['processing_median_s']:.2f} s per photo while flying")
    if ground:
        print(f"bare ground vs truth once one similarity is removed: batch quick "
              f"{figures['batch_vs_truth_relative_rmse_m']:.2f} m; " + ", ".join(
                  f"{name} {figures[name]['vs_truth_relative_rmse_m']:.2f} m" for name in flights))


if __name__ == "__main__":
    main()
