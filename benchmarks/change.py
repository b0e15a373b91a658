#!/usr/bin/env python
"""Change detection on a large pair: seconds and peak memory for ~100 Mpx, and the methods'
scores, left out, on every labelled set.

    python benchmarks/change.py [--mpx 100] [--scores] [--sim DIR]

The large pair is a simulated site (``aeromap.simulate.make_scene``) tiled to the requested size,
with new roofs painted on the later image; both are written as tiled GeoTIFFs first (not timed).

``--scores`` runs Szada (7 pairs), LEVIR samples (11) and the classic SAR pairs (5) from
../shared/data, and simulated epochs of two sites, each epoch mapped by ``aeromap map`` (made in
DIR, default a temporary folder, if not there yet). Celik's method runs as published and
``multiscale`` as it stands. The parameters of ``irmad`` and ``learnt`` (``GRIDS``), and the
default's choice of method and parameters among all of them, are made by leave-one-set-out: for
each set, the candidate with the best mean F1 on the *other* sets is run on it, and that
left-out score is printed. The candidate best on all sets is what ``ChangeConfig``'s defaults
must be (the script prints both).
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


#: the leave-one-set-out grids of the statistical methods (the rest of ChangeConfig stays at its defaults)
GRIDS = {
    Method.IRMAD: [dict(significance=a, sigma=sigma, smoothness=k, shadows=s)
                   for a in (1e-2, 1e-4) for sigma in (1.0, 2.0) for k in (1.0, 2.0, 4.0) for s in (False, True)],
    Method.LEARNT: [dict(significance=a, sigma=1.0, shadows=s) for a in (1e-2, 1e-4) for s in (False, True)],
}


def counts(pair, config: ChangeConfig, out: Path) -> np.ndarray:
    """(tp, fp, fn, tn) of one pair (before, after, truth mask file) over its valid cells."""
    from aeromap.judge import mask_on

    before, after, truth = pair
    run_change([before, after], out, config)
    with rasterio.open(out / "change.tif") as src:
        found = src.read(1)
        if str(truth).endswith(".tif"):
            true = mask_on(truth, src)
        else:
            true = cv2.imread(str(truth), cv2.IMREAD_GRAYSCALE)[: found.shape[0], : found.shape[1]] > 128
    valid = found != 255
    f, t = (found == 1) & valid, true & valid
    return np.array([np.sum(f & t), np.sum(f & ~t), np.sum(~f & t), np.sum(~f & ~t & valid)])


def set_scores(sets: dict[str, list], config: ChangeConfig, out: Path) -> dict[str, dict]:
    """Pooled metrics of ``config`` on each set."""
    result = {}
    for name, pairs in sets.items():
        total = sum(counts(pair, config, out / f"{name}{i}") for i, pair in enumerate(pairs))
        result[name] = metrics(*(int(v) for v in total))
    return result


def leave_one_set_out(table: dict[str, dict], sets: list[str]) -> dict[str, tuple[dict, str]]:
    """Per set: the metrics of the candidate best on the *other* sets (by mean F1), and its name.
    ``table``: candidate name → set → metrics."""
    left_out = {}
    for name in sets:
        others = [o for o in sets if o != name]
        best = max(table, key=lambda c: np.mean([table[c][o]["f1"] for o in others]))
        left_out[name] = (table[best][name], best)
    return left_out


def benchmark_sets() -> dict[str, list]:
    """The labelled real sets in ../shared/data: (before, after, truth) per pair."""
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


def simulated_epochs(folder: Path) -> list[tuple]:
    """Two simulated sites, each flown on two dates and mapped by ``aeromap map --mode true``
    (the true orthophoto puts each roof on its footprint, so walls leaning another way on
    another flight are not change): (before map, after map, truth/changes.tif)."""
    from aeromap.epochs import simulate_epoch
    from aeromap.pipeline import MapConfig, Mode, run_map
    from aeromap.simulate import SurveySpec, simulate

    pairs = []
    for seed in (10, 11):
        site = folder / f"site{seed}"
        base, later = site / "t0", site / "t1"
        if not (later / "true_map" / "orthophoto.tif").exists():
            simulate(base, SurveySpec(seed=seed, lines=3, photos_per_line=8, image_width=800, image_height=600,
                                      sun=(135.0, 40.0), vehicles=8))
            simulate_epoch(later, base, changes=6, seed=seed + 1)
            for epoch in (base, later):
                run_map(epoch / "images", epoch / "true_map", MapConfig(mode=Mode.TRUE))
        pairs.append((base / "true_map", later / "true_map", later / "truth" / "changes.tif"))
    return pairs


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--mpx", type=float, default=100.0)
    parser.add_argument("--scores", action="store_true")
    parser.add_argument("--sim", type=Path, help="folder of the simulated epochs (made if missing)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="aeromap-change-") as tmp:
        tmp = Path(tmp)
        if args.mpx > 0:
            before, after = large_pair(tmp, args.mpx)
            with rasterio.open(before) as src:
                size = src.width * src.height / 1e6
            start = time.perf_counter()
            report = run_change([before, after], tmp / "out")
            seconds = time.perf_counter() - start
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            print(f"{size:.0f} Mpx pair: {seconds:.1f} s ({size / seconds:.1f} Mpx/s), {report['changes']} changes, "
                  f"process peak {peak:.0f} MB", flush=True)
        if args.scores:
            sets = benchmark_sets()
            sets["simulated"] = simulated_epochs(args.sim or tmp / "sim")
            print_scores(sets, tmp)
    return 0


def print_scores(sets: dict[str, list], tmp: Path) -> None:
    """The table of methods: F1 (precision / recall) per set; where a method has parameters to
    choose, the left-out score (chosen on the other sets); and the default's choice itself
    (method and parameters) left out."""
    names = list(sets)
    rows = {m.value: set_scores(sets, ChangeConfig(method=m), tmp / m.value) for m in (Method.CELIK, Method.MULTISCALE)}
    candidates = {m.value: rows[m.value] for m in (Method.CELIK, Method.MULTISCALE)}
    for method, grid in GRIDS.items():
        table = {}
        for g in grid:
            label = f"{method.value} {g}"
            table[label] = candidates[label] = set_scores(sets, ChangeConfig(method=method, **g), tmp / method.value)
            print(f"  {label}: " + ", ".join(f"{n} {table[label][n]['f1']:.3f}" for n in names), flush=True)
        rows[f"{method.value} (left out)"] = {n: s for n, (s, _) in leave_one_set_out(table, names).items()}
    chosen = leave_one_set_out(candidates, names)
    rows["the default's choice (left out)"] = {n: s for n, (s, _) in chosen.items()}
    print("| method | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for method, scores in rows.items():
        print(f"| {method} | " + " | ".join(f"{scores[n]['f1']:.3f} ({scores[n]['precision']:.2f} / "
                                           f"{scores[n]['recall']:.2f})" for n in names) + " |")
    for name, (_, label) in chosen.items():
        print(f"{name} left out: chosen on the others: {label}")
    overall = max(candidates, key=lambda c: np.mean([candidates[c][n]["f1"] for n in names]))
    print(f"best on all sets: {overall}; ChangeConfig() is {ChangeConfig().method.value} "
          f"significance={ChangeConfig().significance} sigma={ChangeConfig().sigma} smoothness={ChangeConfig().smoothness} "
          f"shadows={ChangeConfig().shadows}")


if __name__ == "__main__":
    sys.exit(main())
