#!/usr/bin/env python
"""Change detection on a large pair: seconds and peak memory for ~100 Mpx, and the scores of
aeromap's default and the published method on the real benchmark sets.

    python benchmarks/change.py [--mpx 100] [--scores]

The large pair is a simulated site (``aeromap.simulate.make_scene``) tiled to the requested size,
with new roofs painted on the later image; both are written as tiled GeoTIFFs first (not timed).
``--scores`` also runs Szada (7 pairs), LEVIR samples (11) and the classic SAR pairs (5) from
../shared/data and prints precision, recall, F1 and kappa pooled over each set.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import rasterio

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from aeromap.change import ChangeConfig, Method, metrics, run_change  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def large_pair(folder: Path, mpx: float) -> tuple[Path, Path]:
    from aeromap.geodesy import lla_to_world, utm_crs
    from aeromap.simulate import SurveySpec, make_scene

    spec = SurveySpec(seed=2, texture_res=0.1, buildings=10, trees=40)
    crs = utm_crs(spec.lat, spec.lon)
    e, n = lla_to_world(crs, spec.lat, spec.lon, 0.0)[:2, 0]
    tile = make_scene(spec, (e - 100, n - 100, e + 100, n + 100), crs).texture
    side = int(np.sqrt(mpx * 1e6))
    reps = -(-side // tile.shape[0])
    paths = []
    for k, name in enumerate(("before.tif", "after.tif")):
        path = folder / name
        profile = dict(driver="GTiff", width=side, height=side, count=3, dtype="uint8", crs=crs,
                       transform=rasterio.Affine(0.1, 0, e, 0, -0.1, n), tiled=True, blockxsize=512,
                       blockysize=512, compress="deflate", BIGTIFF="IF_SAFER")
        rng = np.random.default_rng(k)
        with rasterio.open(path, "w", **profile) as dst:
            for r in range(reps):
                rows = min(tile.shape[0], side - r * tile.shape[0])
                strip = np.tile(tile[:rows], (1, reps, 1))[:, :side].copy()
                if k:
                    for _ in range(20):                      # new roofs
                        y, x = rng.integers(0, rows - 80), rng.integers(0, side - 120)
                        strip[y:y + 60, x:x + 100] = (170, 70, 60)
                    strip = np.clip(strip * 1.05 + 4, 0, 255).astype(np.uint8)
                dst.write(np.moveaxis(strip, 2, 0), window=rasterio.windows.Window(0, r * tile.shape[0], side, rows))
        paths.append(path)
    return paths[0], paths[1]


def pooled(pairs, method: Method, out: Path) -> dict:
    total = np.zeros(4, int)
    for i, (a, b, gt) in enumerate(pairs):
        run_change([a, b], out / str(i), ChangeConfig(method=method))
        with rasterio.open(out / str(i) / "change.tif") as src:
            found = src.read(1) == 1
        truth = cv2.imread(str(gt), cv2.IMREAD_GRAYSCALE) > 128
        truth = truth[: found.shape[0], : found.shape[1]]
        total += [np.sum(found & truth), np.sum(found & ~truth), np.sum(~found & truth), np.sum(~found & ~truth)]
    return metrics(*(int(v) for v in total))


def benchmark_sets() -> dict[str, list]:
    sets = {}
    szada = DATA / "cd_sztaki_airchange_szada" / "szada"
    if szada.is_dir():
        sets["szada"] = [(szada / f"{i}/im1.png", szada / f"{i}/im2.png", szada / f"{i}/gt.png") for i in range(1, 8)]
    levir = DATA / "cd_levir_samples"
    if levir.is_dir():
        sets["levir"] = [(p, levir / "B" / p.name, levir / "label" / p.name) for p in sorted((levir / "A").glob("*.png"))
                         if (levir / "label" / p.name).exists()]
    sar = DATA / "cd_sar_classic"
    if sar.is_dir():
        sets["sar"] = [(sar / f"{n}_1.bmp", sar / f"{n}_2.bmp", sar / f"{n}_gt.bmp")
                       for n in ("bern", "ottawa", "Yellow_River", "san", "Sulzberger1")]
    return sets


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--mpx", type=float, default=100.0)
    parser.add_argument("--scores", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="aeromap-change-") as tmp:
        tmp = Path(tmp)
        before, after = large_pair(tmp, args.mpx)
        with rasterio.open(before) as src:
            size = src.width * src.height / 1e6
        start = time.perf_counter()
        report = run_change([before, after], tmp / "out")
        seconds = time.perf_counter() - start
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"{size:.0f} Mpx pair: {seconds:.1f} s ({size / seconds:.1f} Mpx/s), {report['changes']} changes, "
              f"process peak {peak:.0f} MB")
        if args.scores:
            for name, pairs in benchmark_sets().items():
                for method in (Method.CELIK, Method.MULTISCALE):
                    s = pooled(pairs, method, tmp / f"{name}_{method.value}")
                    print(f"{name:6s} {method.value:10s} " + "  ".join(f"{k} {v:.3f}" for k, v in s.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
