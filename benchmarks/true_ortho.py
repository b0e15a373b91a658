"""True orthophotos of a simulated town with tall buildings, beside full mode and orthority over
the same DSM, judged against the simulator's truth (:class:`aeromap.judge.SurveyTruth`).

    python benchmarks/true_ortho.py                    # renders the town into /tmp/aeromap-town
    python benchmarks/true_ortho.py --work DIR         # elsewhere (a rendered town is reused)

Runs, each timed:

1. ``aeromap map --mode true --dsm truth/dsm.tif --cameras truth/poses.json``: the true
   orthophoto over the true DSM and cameras (what issue 4 judges);
2. ``aeromap map --mode full --dem truth/dsm.tif`` with the same cameras: an ordinary
   orthophoto over the DSM, with ghosts;
3. orthority over the DSM, one ortho per photo, mosaicked nearest-nadir
   (``tests/peer_orthority.py``; skipped without ``pip install --no-deps orthority``);
4. ``aeromap map --mode true`` from the photos alone: bundle adjustment, DSM matched from
   the photos (``dsm.tif``), then as 1.

Targets (issue 4): ghosts ≤ 1 % of the occluded area, roof outlines within 2 GSD, offsets RMSE
≤ 1.5 GSD on the ground and on roofs.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from aeromap.judge import SurveyTruth  # noqa: E402
from aeromap.pipeline import MapConfig, Mode, run_map  # noqa: E402
from aeromap.simulate import SurveySpec, simulate  # noqa: E402

TOWN = SurveySpec(building_height=(15.0, 30.0))


def timed(fn, *args, **kwargs) -> tuple[object, float]:
    start = time.perf_counter()
    result = fn(*args, **kwargs)
    return result, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/aeromap-town"))
    parser.add_argument("--json", type=Path, help="Also write the figures here.")
    args = parser.parse_args()
    town, truth_dir = args.work, args.work / "truth"
    if not (truth_dir / "survey.json").exists():
        simulate(town, TOWN)
    known = dict(cameras=truth_dir / "poses.json")
    runs = [("aeromap true (true DSM)", "true", MapConfig(mode=Mode.TRUE, dsm=truth_dir / "dsm.tif", **known)),
            ("aeromap full over the DSM", "full_dsm", MapConfig(mode=Mode.FULL, dem=truth_dir / "dsm.tif", **known))]
    results, truth = {}, None
    for label, folder, config in runs:
        report, seconds = timed(run_map, town / "images", town / folder, config)
        truth = truth or SurveyTruth.on(town, town / folder / "orthophoto.tif")
        results[label] = {**truth.score(town / folder / "orthophoto.tif"), "seconds": seconds,
                          "occlusion": report.get("occlusion")}
    if importlib.util.find_spec("orthority"):
        from tests.peer_orthority import nearest_nadir_mosaic

        mosaic, seconds = timed(nearest_nadir_mosaic, town / "images", truth_dir / "poses.json",
                                truth_dir / "dsm.tif", truth.grid, town / "orthority")
        results["orthority over the DSM"] = {**truth.score(mosaic), "seconds": seconds}
    out = town / "true_from_photos"
    report, seconds = timed(run_map, town / "images", out, MapConfig(mode=Mode.TRUE))
    results["aeromap true (SfM, matched DSM)"] = {**SurveyTruth.on(town, out / "orthophoto.tif").score(
        out / "orthophoto.tif"), "seconds": seconds, "occlusion": report.get("occlusion")}
    print(f"{'run':34} {'ghosts %':>9} {'roof edge':>10} {'RMSE ground':>12} {'RMSE roofs':>11} "
          f"{'unseen filled %':>16} {'time s':>7}")
    for label, r in results.items():
        print(f"{label:34} {100 * r['ghost_share']:9.2f} {r['roof_shift_max_gsd']:10.2f} {r['ground_rmse_gsd']:12.2f} "
              f"{r['roof_rmse_gsd']:11.2f} {100 * r['unseen_filled_share']:16.1f} {r['seconds']:7.1f}")
    print("(roof edge: largest roof outline shift; RMSE of 64-px block offsets; both in GSD)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
