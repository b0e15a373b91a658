#!/usr/bin/env python
"""Per-photo orthorectification throughput: aeromap against orthority, same photos, same DEM.

Both tools orthorectify each photo on its own, onto a north-up GeoTIFF in the site's UTM CRS at
0.02 m, with bilinear sampling of the photo and of the DEM, DEFLATE compression, 512 px tiles
and no overviews. Poses come from the photos' EXIF/XMP tags on both sides. Each side is warmed
up on one photo (numba compilation, GDAL and OS caches) and then timed photo by photo,
interleaved and alternating which tool goes first.

Two pixel counts are reported for each tool:

* **grid** pixels: width × height of the written raster. Both tools crop the photo's footprint
  to where the DEM has data, but the bounding boxes differ a little.
* **filled** pixels: output pixels that carry data (aeromap: alpha 255; orthority: not nodata).
  Both tools fill the same ground, so ``filled px/s`` is the like-for-like throughput and the
  headline ratio.

Then one photo's two orthos are compared (grey difference, ``cv2.phaseCorrelate`` offset) and
the two camera models are checked against each other directly on DEM points.

``--extend-dem`` fills the DEM's holes and pads it to cover every footprint (the same extended
DEM for both tools), so that both fill whole footprints.

    python benchmarks/ortho.py [--photos N] [--data DIR] [--json PATH] [--extend-dem]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import resource
import sys
import tempfile
import threading
import time
import warnings
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path

import numpy as np

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
DATASET = "brighton_beach_dji"
DEM_PATH = Path("reference_nodeodm") / "odm_dem" / "dtm.tif"
RES = 0.02
COMPRESS = "deflate"
CROP = 1024


# ------------------------------------------------------------------------------------ inputs


def dataset_paths(data: Path) -> tuple[Path, Path, list[Path]]:
    """``(dataset dir, DEM, photos)``; exits with a message if anything is missing."""
    root = data / DATASET if not (data / "images").is_dir() else data
    images, dem = root / "images", root / DEM_PATH
    photos = sorted(images.glob("*.JPG")) if images.is_dir() else []
    missing = [str(p) for p, ok in ((images, bool(photos)), (dem, dem.is_file())) if not ok]
    if missing:
        sys.exit(f"benchmarks/ortho.py: benchmark data not found: {', '.join(missing)}\n"
                 f"  expected {DATASET}/images/*.JPG and {DATASET}/{DEM_PATH} under {data}; "
                 "give --data DIR")
    return root, dem, photos


def extended_dem(dem: Path, bounds: tuple[float, float, float, float], out: Path) -> Path:
    """``dem`` with its holes filled (GDAL fillnodata) and padded with its edge values, same CRS
    and cell size, out to cover ``bounds``.

    For ``--extend-dem``: with the DEM covering whole footprints, every output pixel is filled
    on both sides and the grid counts become comparable.
    """
    import rasterio
    from rasterio.fill import fillnodata

    with rasterio.open(dem) as src:
        z = src.read(1, masked=True)
        profile, t = src.profile, src.transform
        left, bottom, right, top = src.bounds
    valid = ~np.ma.getmaskarray(z)
    z = fillnodata(z.filled(0).astype(np.float32), mask=valid.astype(np.uint8),
                   max_search_distance=float(max(z.shape)), smoothing_iterations=0)
    w, s, e, n = bounds
    pad = [int(np.ceil(max(0.0, d) / size)) for d, size in (
        (n - top, -t.e), (bottom - s, -t.e), (left - w, t.a), (e - right, t.a))]
    z = np.pad(z, ((pad[0], pad[1]), (pad[2], pad[3])), mode="edge").astype(np.float32)
    profile.update(width=z.shape[1], height=z.shape[0], transform=rasterio.Affine(
        t.a, 0.0, t.c - pad[2] * t.a, 0.0, t.e, t.f - pad[0] * t.e), nodata=-9999.0,
        tiled=False, compress="deflate")
    profile.pop("blockysize", None)
    profile.pop("blockxsize", None)
    with rasterio.open(out, "w", **profile) as dst:
        dst.write(z, 1)
    return out


def dem_height_range(dem: Path) -> tuple[float, float]:
    import rasterio

    with rasterio.open(dem) as src:
        z = src.read(1, masked=True)
    return float(z.min()), float(z.max())


# ----------------------------------------------------------------------------- measurement


class PeakRss:
    """Samples the process RSS in a background thread; peak per label (``with rss.track(l)``).

    Both tools run in this one process, so a peak includes what the other tool has loaded.
    """

    def __init__(self, interval: float = 0.01):
        self.interval = interval
        self.peaks: dict[str, int] = {}
        self._label: str | None = None
        self._page = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
        self.available = Path("/proc/self/statm").is_file()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        if self.available:
            self._thread.start()

    def _rss(self) -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * self._page

    def _sample(self) -> None:
        label = self._label
        if label is not None:
            self.peaks[label] = max(self.peaks.get(label, 0), self._rss())

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self._sample()

    @contextmanager
    def track(self, label: str):
        if not self.available:
            yield
            return
        self._label = label
        self._sample()
        try:
            yield
        finally:
            self._sample()
            self._label = None

    def stop(self) -> None:
        self._stop.set()

    def mb(self, label: str) -> float | None:
        return round(self.peaks[label] / 2**20, 1) if label in self.peaks else None


def filled_pixels(path: Path, alpha: bool) -> int:
    """Pixels carrying data: alpha > 0 (aeromap), or any band not nodata 0 (orthority)."""
    import rasterio

    total = 0
    with rasterio.open(path) as src:
        for _, window in src.block_windows(1):
            if alpha:
                total += int(np.count_nonzero(src.read(src.count, window=window)))
            else:
                total += int(np.count_nonzero(src.read(window=window).any(axis=0)))
    return total


def raster_size(path: Path) -> int:
    import rasterio

    with rasterio.open(path) as src:
        return src.width * src.height


# -------------------------------------------------------------------------------- the tools


class Aeromap:
    name = "aeromap"

    def __init__(self, images: Path, dem: Path, z_range: tuple[float, float]):
        from aeromap.geodesy import site_crs
        from aeromap.photos import scan
        from aeromap.poses import frames_from_tags, takeoff_height

        t = time.perf_counter()
        photos = scan(images).photos
        self.crs = site_crs([p.lat for p in photos], [p.lon for p in photos])
        self.frames = {f.path.name: f for f in frames_from_tags(photos, self.crs, takeoff_height(photos), [])}
        self.setup_s = time.perf_counter() - t
        self.dem, self.z_range = dem, z_range

    def run(self, photo: Path, out: Path) -> int:
        from aeromap.ortho import ortho_photo
        from aeromap.terrain import Terrain

        terrain = Terrain.from_dem(self.dem, self.crs)     # per photo, as orthority does
        r = ortho_photo(self.frames[photo.name], terrain, RES, out, compress=COMPRESS)
        return int(r["pixels"])

    def filled(self, out: Path) -> int:
        return filled_pixels(out, alpha=True)

    def run_batch(self, photos: list[Path], folder: Path) -> None:
        """All photos in one call: the next photo is decoded while the current one is mapped."""
        from aeromap.ortho import ortho_photos
        from aeromap.terrain import Terrain

        frames = [self.frames[p.name] for p in photos]
        results = ortho_photos(frames, Terrain.from_dem(self.dem, self.crs), RES, folder, compress=COMPRESS)
        errors = [r["error"] for r in results.values() if "error" in r]
        if errors:
            sys.exit(f"benchmarks/ortho.py: aeromap failed: {errors}")


class Orthority:
    name = "orthority"

    def __init__(self, photos: list[Path], dem: Path, crs: str):
        import orthority as oty

        self.oty = oty
        t = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.cameras = oty.FrameCameras.from_images([str(p) for p in photos], io_kwargs={"crs": crs})
        self.setup_s = time.perf_counter() - t
        self.dem, self.crs = dem, crs
        self.not_covered: set[str] = set()

    def camera(self, photo: Path):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return self.cameras.get(str(photo))

    def run(self, photo: Path, out: Path) -> None:
        """Orthorectify ``photo`` to ``out``; its grid size is read from the file afterwards."""
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ortho = self.oty.Ortho(str(photo), str(self.dem), self.cameras.get(str(photo)), crs=self.crs)
            ortho.process(str(out), resolution=(RES, RES), interp="bilinear", dem_interp="bilinear",
                          compress=COMPRESS, build_ovw=False, overwrite=True)
        if any("not fully covered by the DEM" in str(w.message) for w in caught):
            self.not_covered.add(photo.name)

    def filled(self, out: Path) -> int:
        return filled_pixels(out, alpha=False)

    def run_batch(self, photos: list[Path], folder: Path) -> None:
        """One photo after the other, as ``oty exif`` does."""
        for photo in photos:
            self.run(photo, folder / f"{photo.stem}.tif")


# ---------------------------------------------------------------------------- sanity check


def compare_orthos(a_path: Path, o_path: Path) -> dict:
    """Put orthority's ortho on aeromap's grid; grey difference and phase-correlation offset."""
    import cv2
    import rasterio
    from rasterio.warp import Resampling, reproject

    with rasterio.open(a_path) as a:
        rgba, transform, crs = a.read(), a.transform, a.crs
    o_rgb = np.zeros((3,) + rgba.shape[1:], np.uint8)
    with rasterio.open(o_path) as o:
        reproject(rasterio.band(o, [1, 2, 3]), o_rgb, dst_transform=transform, dst_crs=crs,
                  src_nodata=0, dst_nodata=0, resampling=Resampling.bilinear)
    kernel = np.ones((7, 7), np.uint8)  # stay clear of the nodata edges the resampling blurs
    valid_a = cv2.erode((rgba[3] > 0).view(np.uint8), kernel) > 0
    valid_o = cv2.erode(o_rgb.any(axis=0).view(np.uint8), kernel) > 0
    both = valid_a & valid_o
    if both.sum() < 1000:
        return {"error": f"the two orthos overlap on only {int(both.sum())} pixels"}
    grey_a = cv2.cvtColor(np.ascontiguousarray(np.moveaxis(rgba[:3], 0, 2)), cv2.COLOR_RGB2GRAY).astype(np.float64)
    grey_o = cv2.cvtColor(np.ascontiguousarray(np.moveaxis(o_rgb, 0, 2)), cv2.COLOR_RGB2GRAY).astype(np.float64)
    diff = grey_a[both] - grey_o[both]

    # central CROP x CROP window of the common area, centred on its centroid
    rows, cols = np.nonzero(both)
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    h, w = min(CROP, r1 - r0), min(CROP, c1 - c0)
    rc, cc = int(rows.mean()), int(cols.mean())
    top = int(np.clip(rc - h // 2, r0, r1 - h))
    left = int(np.clip(cc - w // 2, c0, c1 - w))
    win = (slice(top, top + h), slice(left, left + w))
    m = both[win]
    ca, co = grey_a[win].copy(), grey_o[win].copy()
    ca[~m], co[~m] = ca[m].mean(), co[m].mean()
    hann = cv2.createHanningWindow((w, h), cv2.CV_64F)
    (dx, dy), response = cv2.phaseCorrelate(ca, co, hann)
    return {
        "overlap_px": int(both.sum()),
        "median_abs_grey_diff": float(np.median(np.abs(diff))),
        "mean_grey_diff_aeromap_minus_orthority": float(diff.mean()),
        "p95_abs_grey_diff": float(np.percentile(np.abs(diff), 95)),
        "crop": {"rows": [top, top + h], "cols": [left, left + w], "valid_fraction": float(m.mean())},
        "phase_offset_px": [float(dx), float(dy)],
        "phase_offset_m": [float(dx * RES), float(-dy * RES)],
        "phase_response": float(response),
    }


def compare_cameras(aero: Aeromap, oty_side: Orthority, photo: Path, dem: Path) -> dict:
    """Project the DEM's cells through both camera models: pixel positions should agree."""
    import rasterio

    frame = aero.frames[photo.name]
    cam = oty_side.camera(photo)
    with rasterio.open(dem) as src:
        z = src.read(1, masked=True)
        rows, cols = np.nonzero(~np.ma.getmaskarray(z))
        e, n = rasterio.transform.xy(src.transform, rows, cols)
    xyz = np.vstack([np.asarray(e, float), np.asarray(n, float), z.data[rows, cols].astype(float)])
    ji_a = frame.camera.project(xyz, frame.pose)
    ji_o = cam.world_to_pixel(xyz)
    inside = ((ji_a[0] >= 0) & (ji_a[0] <= frame.camera.width - 1) & (ji_a[1] >= 0)
              & (ji_a[1] <= frame.camera.height - 1))
    if not inside.any():
        return {"error": "no DEM cell is seen by the photo"}
    d = np.hypot(*(ji_a[:, inside] - ji_o[:, inside]))
    K = np.asarray(cam._K)
    return {
        "points": int(inside.sum()),
        "median_px": float(np.median(d)), "max_px": float(d.max()),
        "aeromap": {"f_px": frame.camera.fx, "cx": frame.camera.cx, "cy": frame.camera.cy,
                    "C": [float(v) for v in frame.pose.C]},
        "orthority": {"f_px": float(K[0, 0]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
                      "C": [float(v) for v in np.ravel(cam.pos)]},
    }


# ------------------------------------------------------------------------------------- main


def timed(tool, rss: PeakRss, photo: Path, out: Path) -> tuple[float, int, int]:
    """``(seconds, grid pixels, filled pixels)`` of one photo; only the tool's call is timed."""
    gc.collect()
    with rss.track(tool.name):
        t = time.perf_counter()
        pixels = tool.run(photo, out)
        seconds = time.perf_counter() - t
    grid = pixels if pixels is not None else raster_size(out)
    return seconds, grid, tool.filled(out)


def summary(tool, runs: list[dict], rss: PeakRss) -> dict:
    seconds = sum(r["seconds"] for r in runs)
    grid = sum(r["grid_px"] for r in runs)
    filled = sum(r["filled_px"] for r in runs)
    return {
        "photos": len(runs), "seconds": seconds, "setup_seconds": tool.setup_s,
        "grid_mpx": grid / 1e6, "filled_mpx": filled / 1e6,
        "grid_mpx_per_s": grid / 1e6 / seconds, "filled_mpx_per_s": filled / 1e6 / seconds,
        "seconds_per_photo": seconds / len(runs), "peak_rss_mb": rss.mb(tool.name),
        "per_photo": runs,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA,
                        help=f"folder holding {DATASET}/ (default: {DEFAULT_DATA})")
    parser.add_argument("--photos", type=int, default=None, help="number of photos to time (default: all)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    parser.add_argument("--extend-dem", action="store_true",
                        help="fill the DEM's holes and pad it to cover every footprint (both tools "
                             "get the same extended DEM), so that every output pixel is filled")
    args = parser.parse_args(argv)

    root, dem_file, photo_files = dataset_paths(args.data)
    dem = dem_file
    try:
        import orthority  # noqa: F401
    except ImportError:
        sys.exit("benchmarks/ortho.py: orthority is not installed (pip install 'aeromap[bench]')")
    import cv2
    import numba

    from aeromap import __version__ as aeromap_version

    n = len(photo_files) if args.photos is None else args.photos
    if not 1 <= n <= len(photo_files):
        sys.exit(f"benchmarks/ortho.py: --photos must be between 1 and {len(photo_files)}")
    selected = photo_files[:n]

    with tempfile.TemporaryDirectory(prefix="aeromap-bench-") as tmp:
        tmp = Path(tmp)
        z_range = dem_height_range(dem)
        aero = Aeromap(root / "images", dem, z_range)
        if set(aero.frames) != {p.name for p in photo_files}:
            sys.exit(f"benchmarks/ortho.py: aeromap could not place every photo: {sorted(aero.frames)}")
        crs = aero.crs.to_string()
        if args.extend_dem:
            from aeromap.frame import footprint

            boxes = np.array([footprint(f, *z_range) for f in aero.frames.values()])
            bounds = (boxes[:, 0].min() - 5, boxes[:, 1].min() - 5, boxes[:, 2].max() + 5, boxes[:, 3].max() + 5)
            dem = extended_dem(dem, bounds, tmp / "dtm_extended.tif")
            z_range = dem_height_range(dem)
            aero.dem, aero.z_range = dem, z_range
        oty_side = Orthority(photo_files, dem, crs)
        tools = (aero, oty_side)
        cv_threads = cv2.getNumThreads()

        for p in photo_files:  # both tools then read the JPEGs from the OS page cache
            p.read_bytes()
        print(f"{DATASET}: {n} of {len(photo_files)} photos, DEM {dem.name}"
              f"{' (holes filled, padded to cover the footprints)' if args.extend_dem else ''} "
              f"(heights {z_range[0]:.1f}-{z_range[1]:.1f} m), {crs}, {RES} m, bilinear, {COMPRESS}; "
              f"{os.cpu_count()} CPUs", flush=True)

        rss = PeakRss()
        runs: dict[str, list[dict]] = {t.name: [] for t in tools}
        for tool in tools:  # warm-up, not counted
            out = tmp / f"warmup_{tool.name}.tif"
            tool.run(selected[0], out)
            out.unlink()
        for i, photo in enumerate(selected):
            order = tools if i % 2 == 0 else tools[::-1]
            for tool in order:
                out = tmp / f"{photo.stem}_{tool.name}.tif"
                seconds, grid, filled = timed(tool, rss, photo, out)
                out.unlink()
                runs[tool.name].append({"photo": photo.name, "seconds": seconds, "grid_px": grid,
                                        "filled_px": filled})
            a, o = runs["aeromap"][-1], runs["orthority"][-1]
            print(f"  {photo.name}: aeromap {a['seconds']:.2f} s ({a['filled_px'] / 1e6:.2f} of "
                  f"{a['grid_px'] / 1e6:.2f} Mpx filled), orthority {o['seconds']:.2f} s "
                  f"({o['filled_px'] / 1e6:.2f} of {o['grid_px'] / 1e6:.2f} Mpx)", flush=True)
        batch = {}
        for tool in tools:  # the whole set in one call each: what a user waits for
            folder = tmp / f"batch_{tool.name}"
            folder.mkdir()
            gc.collect()
            t = time.perf_counter()
            tool.run_batch(selected, folder)
            seconds = time.perf_counter() - t
            filled = sum(tool.filled(f) for f in folder.glob("*.tif"))
            batch[tool.name] = {"seconds": seconds, "filled_mpx": filled / 1e6,
                                "filled_mpx_per_s": filled / 1e6 / seconds}
            for f in folder.glob("*.tif"):
                f.unlink()
        rss.stop()
        if cv2.getNumThreads() != cv_threads:
            print(f"warning: OpenCV threads changed from {cv_threads} to {cv2.getNumThreads()} during the run")

        # sanity check on the photo with the most ground covered by the DEM
        check = max(range(n), key=lambda i: runs["orthority"][i]["filled_px"])
        photo = selected[check]
        a_out, o_out = tmp / "check_aeromap.tif", tmp / "check_orthority.tif"
        aero.run(photo, a_out)
        oty_side.run(photo, o_out)
        sanity = {"photo": photo.name, **compare_orthos(a_out, o_out),
                  "camera_models": compare_cameras(aero, oty_side, photo, dem)}

    result = {"dataset": DATASET, "dem": str(dem_file),
              "dem_extended": args.extend_dem, "crs": crs, "resolution_m": RES, "compress": COMPRESS,
              "interpolation": "bilinear", "z_range": list(z_range), "photos": n,
              "tools": {t.name: summary(t, runs[t.name], rss) for t in tools},
              "batch": batch,
              "photos_not_fully_covered_by_dem": sorted(oty_side.not_covered),
              "process_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
              "sanity_check": sanity,
              "environment": {"python": platform.python_version(), "cpus": os.cpu_count(),
                              "aeromap": aeromap_version, "orthority": metadata.version("orthority"),
                              "numba": numba.__version__, "numba_threads": numba.config.NUMBA_NUM_THREADS,
                              "opencv": cv2.__version__, "opencv_threads": cv_threads,
                              "machine": platform.machine()}}
    sa, so = result["tools"]["aeromap"], result["tools"]["orthority"]
    result["ratio_filled_px_per_s"] = sa["filled_mpx_per_s"] / so["filled_mpx_per_s"]
    result["ratio_grid_px_per_s"] = sa["grid_mpx_per_s"] / so["grid_mpx_per_s"]
    result["ratio_time_orthority_over_aeromap"] = so["seconds"] / sa["seconds"]
    ba, bo = batch["aeromap"], batch["orthority"]
    result["ratio_batch_filled_px_per_s"] = ba["filled_mpx_per_s"] / bo["filled_mpx_per_s"]

    print()
    head = (f"{'tool':<10} {'photos':>6} {'grid Mpx':>9} {'filled Mpx':>10} {'seconds':>8} "
            f"{'grid Mpx/s':>10} {'filled Mpx/s':>12} {'peak RSS MB':>11}")
    print(head)
    print("-" * len(head))
    for name, s in result["tools"].items():
        rss_mb = f"{s['peak_rss_mb']:.0f}" if s["peak_rss_mb"] is not None else "-"
        print(f"{name:<10} {s['photos']:>6} {s['grid_mpx']:>9.1f} {s['filled_mpx']:>10.1f} "
              f"{s['seconds']:>8.2f} {s['grid_mpx_per_s']:>10.2f} {s['filled_mpx_per_s']:>12.2f} {rss_mb:>11}")
    print()
    print(f"ratio aeromap/orthority: {result['ratio_filled_px_per_s']:.2f}   (filled px/s, photo by photo)")
    print(f"ratio aeromap/orthority (grid px/s): {result['ratio_grid_px_per_s']:.2f}")
    print(f"batch of {n} photos: aeromap {ba['seconds']:.2f} s ({ba['filled_mpx_per_s']:.2f} filled Mpx/s), "
          f"orthority {bo['seconds']:.2f} s ({bo['filled_mpx_per_s']:.2f} filled Mpx/s): "
          f"ratio {result['ratio_batch_filled_px_per_s']:.2f}")
    print(f"time ratio orthority/aeromap: {result['ratio_time_orthority_over_aeromap']:.2f}")
    print(f"setup (EXIF/XMP, not timed above): aeromap {sa['setup_seconds']:.2f} s, "
          f"orthority {so['setup_seconds']:.2f} s for {len(photo_files)} photos")
    if oty_side.not_covered:
        print(f"photos whose footprint the DEM does not fully cover: {len(oty_side.not_covered)} of {n}")

    print()
    print(f"sanity check on {sanity['photo']}:")
    if "error" in sanity:
        print(f"  {sanity['error']}")
    else:
        dx, dy = sanity["phase_offset_px"]
        print(f"  median |grey aeromap - orthority| = {sanity['median_abs_grey_diff']:.2f} "
              f"(p95 {sanity['p95_abs_grey_diff']:.1f}) over {sanity['overlap_px'] / 1e6:.2f} Mpx")
        print(f"  phaseCorrelate offset on a central {CROP}x{CROP} crop: dx {dx:+.3f} px, dy {dy:+.3f} px "
              f"({np.hypot(dx, dy) * RES * 100:.1f} cm; response {sanity['phase_response']:.2f}, "
              f"crop {sanity['crop']['valid_fraction'] * 100:.0f}% valid)")
    cm = sanity["camera_models"]
    if "error" not in cm:
        print(f"  camera models on {cm['points']} DEM cells: median {cm['median_px']:.3f} px, "
              f"max {cm['max_px']:.3f} px apart (f {cm['aeromap']['f_px']:.1f} vs "
              f"{cm['orthority']['f_px']:.1f} px)")

    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
