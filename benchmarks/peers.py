#!/usr/bin/env python
"""aeromap full mode against the peers of ANCHORS.md on Brighton, in one run: seconds and peak
memory per stage and step, the two headline ratios, and how far each mosaic lies from NodeODM's.

Fairness: the run first waits for a quiet machine (1-minute load average at most ``--max-load``)
and says whether it got one; then aeromap and the classic route (steps 1 and 2) run alternately,
``--rounds`` times each (3 by default, aeromap first in odd rounds, the peers first in even ones),
and the end-to-end ratio is the ratio of the two medians. A peer timed beside other work looks
slower than it is, so a busy run is flagged in the report.

What runs, each tool in a fresh Python process of its own (its peak memory is its own):

1. **aeromap full**: ``run_map(photos, out, MapConfig(mode=Mode.FULL, resolution=RES))``.
   Per-stage seconds and peak MB come from its ``report.json`` (they include its worker
   processes); the wall time and peak of the whole process are measured from outside.
2. **pycolmap + orthority**, the classic route: ``pycolmap.extract_features`` (SIFT, CPU,
   ``max_image_size`` 2000 px: see ``--colmap-max-image-size``), ``match_exhaustive`` and
   ``incremental_mapping`` with their default options; the reconstruction is put on the photos'
   GPS positions in the site's UTM CRS (``pycolmap.align_reconstruction_to_locations``: a
   similarity, RANSAC) and each registered photo's calibrated camera and pose are handed to
   orthority's OpenCV frame camera (Python API, not ``oty exif``). orthority (its defaults but
   the resolution, the CRS and ``aligned_pixels``) then orthorectifies every photo over the DTM
   that aeromap fitted (``dtm.tif``) at RES, in a process of its own.
3. **Blending** (with ``--blending``) on the same per-photo orthos: ``aeromap.ortho.ortho_photos`` with aeromap's
   adjusted cameras (``cameras.json``) over its DTM; the orthos are pasted onto one canvas (the
   grid of aeromap's orthophoto) as full-size RGBA TIFF layers; then (a) enblend on the layers,
   (b) OpenCV's ``cv2.detail_MultiBandBlender`` (5 bands) with distance-transform seams (every
   pixel goes to the layer it lies deepest inside), as ANCHORS's classic pipeline, (c) aeromap's
   own blending: the ``ortho`` stage of step 1 (projection and blending together) and
   ``aeromap.mosaic.blended_mosaic`` run again on its own with the same frames and terrain.
4. **Quality**: ``aeromap.quality.measure_offsets(mosaic, NodeODM orthophoto, res=0.5,
   block=32)`` for aeromap's orthophoto, the OpenCV (and enblend) mosaics of aeromap's orthos,
   and an OpenCV mosaic of orthority's orthos (pycolmap poses): rmse_m and median_shift_m.

Measurement: wall seconds with ``time.perf_counter``; peak memory is the RSS of the process and
all its descendants summed (as aeromap's own report does), sampled every 50 ms, in MB of 10^6
bytes. Stages inside a process are timed and sampled inside it; external programs (enblend)
and whole processes are sampled from outside. A tool that fails is reported with its message,
and the run goes on. Photos are read once beforehand, so every tool finds them in the page cache.

Headline ratios (targets from the issue):

* end-to-end: aeromap's whole process / (pycolmap process + orthority process) ≤ 0.33;
* blending: enblend / aeromap's ``ortho`` stage ≥ 2 (and the same against OpenCV's blender).

    python benchmarks/peers.py [--rounds 3] [--blending] [--photos N] [--data DIR] [--res M] [--json PATH] [--keep]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path

import numpy as np

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
DATASET = "brighton_beach_dji"
REFERENCE = Path("reference_nodeodm") / "odm_orthophoto" / "odm_orthophoto.tif"
RES = 0.05
COLMAP_MAX_IMAGE_SIZE = 2000
MB = 1e6
SAMPLE_S = 0.05
BANDS = 5                       # OpenCV MultiBandBlender's pyramid levels
OFFSET_RES, OFFSET_BLOCK = 0.5, 32
WORKER_STEPS = ("decode", "seams", "projection", "blend")   # the ortho stage's steps run in its workers


# ------------------------------------------------------------------------------ measurement


def tree_rss(process) -> int:
    """RSS in bytes of ``process`` and all its descendants."""
    import psutil

    total = 0
    try:
        family = [process, *process.children(recursive=True)]
    except psutil.Error:
        return 0
    for p in family:
        try:
            total += p.memory_info().rss
        except psutil.Error:            # ended meanwhile
            pass
    return total


class Stages:
    """Stage timer for use inside one process: ``with stages.stage(name):`` records seconds and
    the peak RSS (this process and its children) sampled while the stage runs."""

    def __init__(self):
        import psutil

        self.me = psutil.Process()
        self.result: dict[str, dict] = {}
        self._peak = 0
        self._stop = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while not self._stop.wait(SAMPLE_S):
            self._peak = max(self._peak, tree_rss(self.me))

    @contextmanager
    def stage(self, name: str):
        self._peak = tree_rss(self.me)
        start = time.perf_counter()
        info: dict = {}
        try:
            yield info
        finally:
            seconds = time.perf_counter() - start
            self.result[name] = {"seconds": round(seconds, 3),
                                 "peak_mb": round(max(self._peak, tree_rss(self.me)) / MB, 1), **info}


def run_process(cmd: list[str], log: Path, env: dict | None = None) -> dict:
    """Run ``cmd`` (output to ``log``); wall seconds, peak RSS of its process tree, return code."""
    import psutil

    with open(log, "w") as out:
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env={**os.environ, **(env or {})})
        watched = psutil.Process(proc.pid)
        peak = 0
        while proc.poll() is None:
            peak = max(peak, tree_rss(watched))
            time.sleep(SAMPLE_S)
        seconds = time.perf_counter() - start
    return {"seconds": round(seconds, 3), "peak_mb": round(peak / MB, 1), "returncode": proc.returncode}


def log_tail(log: Path, lines: int = 6) -> str:
    text = log.read_text(errors="replace").strip().splitlines() if log.is_file() else []
    return " | ".join(line.strip() for line in text[-lines:])


def run_child(task: str, params: dict, tmp: Path) -> dict:
    """Run ``child_<task>(**params)`` of this file in a fresh Python process.

    Returns its result (``stages`` etc.) with ``process`` = wall seconds and peak MB of the whole
    process, or ``{"error": message, "process": ...}`` if it failed.
    """
    result_path, log = tmp / f"{task}.result.json", tmp / f"{task}.log"
    result_path.unlink(missing_ok=True)
    proc = run_process([sys.executable, str(Path(__file__).resolve()), "--child", task,
                        json.dumps(params, default=str), str(result_path)], log)
    result = json.loads(result_path.read_text()) if result_path.is_file() else {}
    if proc["returncode"] != 0 and "error" not in result:
        result["error"] = f"exit code {proc['returncode']}: {log_tail(log)}"
    result["process"] = proc
    return result


def child_main(task: str, params: str, result_path: str) -> int:
    """Entry point of a child process: write the task's result (or its error) as JSON."""
    try:
        result = globals()[f"child_{task}"](**json.loads(params))
        code = 0
    except Exception as exc:                                    # reported, not fatal
        traceback.print_exc()
        result, code = {"error": f"{type(exc).__name__}: {exc}"}, 1
    Path(result_path).write_text(json.dumps(result, indent=1, default=str))
    return code


# -------------------------------------------------------------------------- the tools (children)


def child_aeromap(images: str, out: str, res: float) -> dict:
    """aeromap full mode, end to end."""
    from aeromap.pipeline import MapConfig, Mode, run_map

    report = run_map(images, out, MapConfig(mode=Mode.FULL, resolution=res))
    stages = {name: {"seconds": s["seconds"], "peak_mb": s["peak_mb"]} for name, s in report["stages"].items()}
    sfm = report["stages"].get("sfm", {})
    return {"stages": stages,
            "steps": {name: report["stages"][name].get("steps_s", {}) for name in ("sfm", "ortho")},
            "summary": {k: report.get(k) for k in ("photos_used", "reprojection_rms_px", "gsd_m",
                                                   "resolution_m", "size_px", "crs")}
            | {"registered": sfm.get("registered"), "points": sfm.get("points"),
               "pairs": sfm.get("pairs"), "gps_residual_rms_m": sfm.get("gps_residual_rms_m"),
               "decode_reduction": report["stages"]["ortho"].get("decode_reduction"),
               "focal_px": _first_focal(Path(out) / "cameras.json")}}


def _first_focal(cameras: Path) -> float | None:
    from aeromap.camera import load_cameras

    known = load_cameras(cameras)[1] if cameras.is_file() else {}
    return round(next(iter(known.values()))[0].fx, 1) if known else None


def _gps_centres(images: str) -> tuple[str, dict[str, list[float]]]:
    """The site CRS and each photo's tagged camera centre in it (GPS, barometric heights), as
    aeromap reads them."""
    from aeromap.geodesy import site_crs
    from aeromap.photos import scan
    from aeromap.poses import frames_from_tags, takeoff_height

    photos = scan(images).photos
    crs = site_crs([p.lat for p in photos], [p.lon for p in photos])
    frames = frames_from_tags(photos, crs, takeoff_height(photos), [])
    return f"EPSG:{crs.to_epsg()}", {f.name: [float(v) for v in f.pose.C] for f in frames}


def _opencv_intrinsics(cam) -> dict:
    """A COLMAP camera as OpenCV parameters (pixel centres at integers, as OpenCV's)."""
    p = list(cam.params)
    name = cam.model_name
    if name == "SIMPLE_PINHOLE":
        fx = fy = p[0]; cx, cy = p[1:3]; dist = {}
    elif name == "PINHOLE":
        fx, fy, cx, cy = p; dist = {}
    elif name == "SIMPLE_RADIAL":
        fx = fy = p[0]; cx, cy = p[1:3]; dist = {"k1": p[3]}
    elif name == "RADIAL":
        fx = fy = p[0]; cx, cy = p[1:3]; dist = {"k1": p[3], "k2": p[4]}
    elif name == "OPENCV":
        fx, fy, cx, cy = p[:4]; dist = dict(zip(("k1", "k2", "p1", "p2"), p[4:]))
    elif name == "FULL_OPENCV":
        fx, fy, cx, cy = p[:4]; dist = dict(zip(("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), p[4:]))
    else:
        raise ValueError(f"camera model {name} has no OpenCV equivalent here")
    return {"model": name, "width": cam.width, "height": cam.height, "fx": fx, "fy": fy,
            "cx": cx - 0.5, "cy": cy - 0.5, **dist}


def child_colmap(images: str, work: str, max_image_size: int) -> dict:
    """pycolmap's defaults: features, exhaustive matching, incremental mapping; then the block
    is put on the GPS positions and each photo's camera and pose exported for orthority."""
    import pycolmap

    from aeromap.geodesy import R_wc_to_opk

    work = Path(work)
    db = work / "database.db"
    stages = Stages()
    with stages.stage("extract"):
        options = pycolmap.FeatureExtractionOptions()
        options.max_image_size = max_image_size
        pycolmap.extract_features(db, images, extraction_options=options)
    with stages.stage("match"):
        pycolmap.match_exhaustive(db)
    with stages.stage("map") as info:
        models = pycolmap.incremental_mapping(db, images, work / "sparse")
        if not models:
            raise RuntimeError("incremental_mapping registered no model")
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        info.update(models=len(models), registered=rec.num_reg_images(), points=rec.num_points3D(),
                    mean_reprojection_error_px=round(rec.compute_mean_reprojection_error(), 3))
    with stages.stage("align") as info:
        crs, gps = _gps_centres(images)
        names = [im.name for im in rec.images.values() if im.has_pose and im.name in gps]
        origin = np.round(np.mean([gps[n] for n in names], axis=0))
        target = np.array([gps[n] for n in names]) - origin
        ransac = pycolmap.RANSACOptions()
        ransac.max_error = 4.0          # metres (GPS)
        sim = pycolmap.align_reconstruction_to_locations(rec, names, target, 3, ransac)
        if sim is None:
            raise RuntimeError("could not align the reconstruction to the GPS positions")
        rec.transform(sim)
        cameras = {}
        residuals = []
        for im in rec.images.values():
            if not im.has_pose:
                continue
            m = im.cam_from_world().matrix()
            R_wc = m[:, :3].T
            C = -R_wc @ m[:, 3]
            if im.name in names:
                residuals.append(C - target[names.index(im.name)])
            cameras[im.name] = {"camera": _opencv_intrinsics(rec.cameras[im.camera_id]),
                                "center": [float(v) for v in C + origin], "R_wc": R_wc.tolist(),
                                "opk_deg": list(R_wc_to_opk(R_wc))}
        residuals = np.array(residuals)
        z = np.array([p.xyz[2] for p in rec.points3D.values()]) + origin[2]
        info.update(scale=round(float(sim.scale), 5), focal_px=[round(float(c.params[0]), 1) for c in
                                                                rec.cameras.values()],
                    points_median_z_m=round(float(np.median(z)), 2),
                    gps_residual_rms_m=[round(float(v), 3) for v in np.sqrt(np.mean(residuals**2, axis=0))])
    (work / "cameras_opencv.json").write_text(json.dumps({"crs": crs, "images": cameras}, indent=1))
    return {"stages": stages.result, "cameras": str(work / "cameras_opencv.json")}


def orthority_camera(c: dict):
    """orthority's OpenCV frame camera for one exported photo (focal and principal point in
    pixels: ``sensor_size`` = image size)."""
    import orthority as oty

    k = c["camera"]
    w, h = k["width"], k["height"]
    dist = {key: k[key] for key in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6") if key in k}
    return oty.camera.create_camera(
        "opencv", (w, h), (k["fx"], k["fy"]), sensor_size=(w, h),
        cx=(k["cx"] - (w - 1) / 2) / max(w, h), cy=(k["cy"] - (h - 1) / 2) / max(w, h),
        xyz=tuple(c["center"]), opk=tuple(np.radians(c["opk_deg"])), **dist)


def child_orthority(images: str, cameras: str, dem: str, res: float, out: str) -> dict:
    """orthority over ``dem`` for every photo with a pose, with its defaults (cubic
    interpolation, JPEG with an internal mask, overviews) but the resolution and CRS."""
    import warnings

    import orthority as oty

    data = json.loads(Path(cameras).read_text())
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages()
    failed = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with stages.stage("orthority") as info:
            for name, c in data["images"].items():
                try:
                    ortho = oty.Ortho(str(Path(images) / name), dem, orthority_camera(c), crs=data["crs"])
                    ortho.process(str(out / f"{Path(name).stem}.tif"), resolution=(res, res),
                                  overwrite=True, aligned_pixels=True)
                except Exception as exc:        # one photo that fails is reported
                    failed[name] = f"{type(exc).__name__}: {exc}"
            info.update(photos=len(data["images"]) - len(failed))
    if not len(data["images"]) - len(failed):
        raise RuntimeError(f"orthority failed on every photo: {sorted(set(failed.values()))}")
    return {"stages": stages.result, "failed": failed}


def _frames(images: str, cameras: str):
    from pyproj import CRS

    from aeromap.photos import scan
    from aeromap.poses import frames_from_file

    crs, frames = frames_from_file(scan(images).photos, Path(cameras), [])
    return CRS.from_user_input(crs), frames


def child_aeromap_orthos(images: str, cameras: str, dtm: str, res: float, out: str) -> dict:
    """aeromap's per-photo orthos (adjusted cameras, its DTM) for the other blenders."""
    from aeromap.ortho import ortho_photos
    from aeromap.terrain import Terrain

    crs, frames = _frames(images, cameras)
    stages = Stages()
    with stages.stage("orthos") as info:
        results = ortho_photos(frames, Terrain.from_dem(dtm, crs), res, out)
        info.update(photos=sum("error" not in r for r in results.values()))
    return {"stages": stages.result, "failed": {k: r["error"] for k, r in results.items() if "error" in r}}


def child_aeromap_blend(images: str, cameras: str, dtm: str, res: float, out: str) -> dict:
    """``aeromap.mosaic.blended_mosaic`` on its own, as the ortho stage of ``run_map`` calls it."""
    from aeromap.execute import make_executor
    from aeromap.mosaic import BlendConfig, blended_mosaic
    from aeromap.pipeline import output_grid
    from aeromap.terrain import Terrain

    crs, frames = _frames(images, cameras)
    terrain = Terrain.from_dem(dtm, crs)
    grid, gsd = output_grid(frames, terrain, res)
    stages = Stages()
    with stages.stage("blended_mosaic"), make_executor() as executor:
        blended_mosaic(frames, grid, terrain, out, gsd=gsd, config=BlendConfig(), executor=executor)
    return {"stages": stages.result}


def child_canvas(orthos: str, canvas: str, out: str) -> dict:
    """Every ortho of the folder ``orthos`` onto the canvas (the grid of the GeoTIFF ``canvas``):
    one full-size, striped, DEFLATE RGBA TIFF per photo, as enblend takes them. Orthos on the
    canvas's pixel lattice are pasted; others are resampled bilinearly (rasterio)."""
    import rasterio
    from rasterio.warp import Resampling, reproject
    from rasterio.windows import Window, from_bounds

    with rasterio.open(canvas) as c:
        profile = dict(driver="GTiff", width=c.width, height=c.height, count=4, dtype="uint8",
                       crs=c.crs, transform=c.transform)
    profile.update(tiled=False, compress="deflate", photometric="RGB", alpha="YES", interleave="pixel")
    t = profile["transform"]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages()
    layers = []
    with stages.stage("canvas") as info:
        for path in sorted(Path(orthos).glob("*.tif")):
            with rasterio.open(path) as src:
                col = (src.transform.c - t.c) / t.a
                row = (src.transform.f - t.f) / t.e
                aligned = (abs(src.transform.a - t.a) < 1e-9 * t.a and abs(col - round(col)) < 1e-3
                           and abs(row - round(row)) < 1e-3)
                layer = out / path.name
                with rasterio.open(layer, "w", **profile) as dst:
                    if aligned:
                        whole = Window(0, 0, profile["width"], profile["height"])
                        dst_win = Window(round(col), round(row), src.width, src.height).intersection(whole)
                        src_win = Window(dst_win.col_off - round(col), dst_win.row_off - round(row),
                                         dst_win.width, dst_win.height)
                        rgb = src.read([1, 2, 3], window=src_win)
                        alpha = src.read(4, window=src_win) if src.count == 4 else \
                            src.read_masks(1, window=src_win)
                        dst.write(np.concatenate([rgb, (alpha > 0)[None].astype(np.uint8) * 255]),
                                  window=dst_win)
                    else:                           # not on the lattice: resample that window
                        win = from_bounds(*src.bounds, transform=t).round_offsets().round_lengths()
                        win = win.intersection(Window(0, 0, profile["width"], profile["height"]))
                        wt = rasterio.windows.transform(win, t)
                        rgba = np.zeros((4, int(win.height), int(win.width)), np.uint8)
                        reproject(rasterio.band(src, [1, 2, 3]), rgba[:3], dst_transform=wt,
                                  dst_crs=profile["crs"], resampling=Resampling.bilinear)
                        mask = np.zeros(rgba.shape[1:], np.uint8)
                        reproject(src.dataset_mask(), mask, src_transform=src.transform, src_crs=src.crs,
                                  dst_transform=wt, dst_crs=profile["crs"], resampling=Resampling.nearest)
                        rgba[3] = (mask > 0) * np.uint8(255)
                        dst.write(rgba, window=win)
                layers.append(str(layer))
        info.update(layers=len(layers), canvas_mpx=round(profile["width"] * profile["height"] / 1e6, 1))
    return {"stages": stages.result, "layers": layers}


def child_opencv_blend(layers: list[str], out: str, bands: int = BANDS) -> dict:
    """``cv2.detail_MultiBandBlender`` over canvas layers, seams by distance transform: every
    pixel goes to the layer whose mask it lies deepest inside (no gain compensation)."""
    import cv2
    import rasterio
    from rasterio.windows import Window

    stages = Stages()
    with stages.stage("opencv_blend") as info:
        with rasterio.open(layers[0]) as first:
            profile = first.profile
            shape = (first.height, first.width)
        best = np.zeros(shape, np.float32)
        label = np.full(shape, -1, np.int16)
        boxes = []
        for k, path in enumerate(layers):           # seams: the deepest layer wins
            with rasterio.open(path) as src:
                alpha = src.read(4)
            rows, cols = np.nonzero(alpha.any(axis=1))[0], np.nonzero(alpha.any(axis=0))[0]
            if not len(rows):
                boxes.append(None)
                continue
            box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
            boxes.append(box)
            d = cv2.distanceTransform((alpha[box] > 0).view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5)
            better = d > best[box]
            best[box][better] = d[better]
            label[box][better] = k
        del best
        blender = cv2.detail_MultiBandBlender(0, bands)
        blender.prepare((0, 0, shape[1], shape[0]))
        for k, (path, box) in enumerate(zip(layers, boxes)):
            if box is None:
                continue
            seam = (label[box] == k).view(np.uint8) * np.uint8(255)
            if not seam.any():
                continue
            with rasterio.open(path) as src:
                win = Window(box[1].start, box[0].start, box[1].stop - box[1].start, box[0].stop - box[0].start)
                rgb = np.ascontiguousarray(np.moveaxis(src.read([1, 2, 3], window=win), 0, 2)).astype(np.int16)
            blender.feed(rgb, seam, (box[1].start, box[0].start))
        result, mask = blender.blend(None, None)
        rgba = np.empty((4,) + shape, np.uint8)
        rgba[:3] = np.moveaxis(np.clip(result, 0, 255).astype(np.uint8), 2, 0)
        rgba[3] = np.where(mask > 0, 255, 0)
        rgba[:3, mask == 0] = 0
        profile.update(tiled=True, blockxsize=512, blockysize=512, interleave="band", compress="deflate")
        with rasterio.open(out, "w", **profile) as dst:
            dst.write(rgba)
        info.update(layers=sum(b is not None for b in boxes))
    return {"stages": stages.result}


# ---------------------------------------------------------------------------- steps (parent)


def run_enblend(layers: list[str], out: Path, tmp: Path) -> dict:
    """enblend 4.2 with its defaults on the canvas layers; its failure is reported."""
    exe = shutil.which("enblend")
    if exe is None:
        return {"error": "enblend is not installed (apt-get install -y enblend)"}
    log = tmp / "enblend.log"
    proc = run_process([exe, "-o", str(out), *layers], log)
    stage = {"seconds": proc["seconds"], "peak_mb": proc["peak_mb"]}
    if proc["returncode"] != 0 or not out.is_file():
        return {"error": f"exit code {proc['returncode']}: {log_tail(log, 4)}", "stages": {"enblend": stage}}
    return {"stages": {"enblend": stage}}


def georeference_like(path: Path, like: Path) -> None:
    """Give enblend's output (a plain TIFF on the canvas) the canvas's georeference."""
    import warnings

    import rasterio

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
        with rasterio.open(like) as ref, rasterio.open(path, "r+") as dst:
            dst.crs, dst.transform = ref.crs, ref.transform


def offsets(mosaic: Path, reference: Path) -> dict:
    from aeromap.quality import measure_offsets

    try:
        o = measure_offsets(mosaic, reference, res=OFFSET_RES, block=OFFSET_BLOCK)
        d = o.to_dict()
        return {"rmse_m": round(d["rmse_m"], 3), "median_shift_m": [round(v, 3) for v in d["median_shift_m"]],
                "median_abs_m": round(float(np.median(np.hypot(*o.shifts.T))), 3) if len(o.shifts) else None,
                "blocks": d["blocks"], "blocks_tried": d["blocks_tried"]}
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


def camera_agreement(colmap_cameras: Path, aeromap_cameras: Path) -> dict:
    """How far pycolmap's GPS-aligned camera centres lie from aeromap's adjusted ones."""
    from aeromap.camera import load_cameras

    a = load_cameras(aeromap_cameras)[1]
    c = json.loads(colmap_cameras.read_text())["images"]
    common = sorted(set(a) & set(c))
    if not common:
        return {}
    d = np.array([np.asarray(c[n]["center"]) - a[n][1].C for n in common])
    return {"photos": len(common), "centre_rms_m": [round(float(v), 3) for v in np.sqrt(np.mean(d**2, axis=0))],
            "centre_mean_m": [round(float(v), 3) for v in d.mean(axis=0)]}


def dataset_paths(data: Path) -> tuple[Path, Path, list[Path]]:
    root = data / DATASET if not (data / "images").is_dir() else data
    images, reference = root / "images", root / REFERENCE
    photos = sorted(images.glob("*.JPG")) if images.is_dir() else []
    if not photos:
        sys.exit(f"benchmarks/peers.py: no photos in {images}: give --data DIR holding {DATASET}/")
    return root, reference, photos


def photo_folder(photos: list[Path], n: int, tmp: Path) -> Path:
    """The folder of the photos to use: the dataset's own, or links to its first ``n``."""
    if n == len(photos):
        return photos[0].parent
    folder = tmp / "images"
    folder.mkdir()
    for p in photos[:n]:
        (folder / p.name).symlink_to(p)
    return folder


def versions() -> dict:
    out = {"python": platform.python_version(), "cpus": os.cpu_count(), "machine": platform.machine()}
    for name in ("aeromap", "pycolmap", "orthority", "opencv-python", "numba", "rasterio"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    if shutil.which("enblend"):
        first = subprocess.run(["enblend", "--version"], capture_output=True, text=True).stdout.splitlines()
        out["enblend"] = first[0] if first else "?"
    return out


# ---------------------------------------------------------------------------------- report


def fmt(v, spec=".1f") -> str:
    return "-" if v is None else format(v, spec)


def print_table(title: str, rows: list[tuple[str, dict | None, str]]) -> None:
    print(f"\n{title}")
    print(f"  {'stage':<44} {'seconds':>8} {'peak MB':>8}")
    for name, s, note in rows:
        if s is None:
            print(f"  {name:<44} {'-':>8} {'-':>8}  {note}")
        else:
            print(f"  {name:<44} {fmt(s.get('seconds')):>8} {fmt(s.get('peak_mb'), '.0f'):>8}  {note}")


def stage_rows(result: dict, labels: dict[str, str]) -> list[tuple[str, dict | None, str]]:
    stages = result.get("stages", {})
    return [(label, stages.get(key), "" if key in stages else "did not run") for key, label in labels.items()]


def ratio(num: float | None, den: float | None) -> float | None:
    return round(num / den, 3) if num and den else None


# ------------------------------------------------------------------------------------ main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA,
                        help=f"folder holding {DATASET}/ (default: {DEFAULT_DATA})")
    parser.add_argument("--photos", type=int, default=None, help="use the first N photos (default: all)")
    parser.add_argument("--res", type=float, default=RES, help=f"mosaic and ortho resolution, m (default {RES})")
    parser.add_argument("--colmap-max-image-size", type=int, default=COLMAP_MAX_IMAGE_SIZE,
                        help="pycolmap SIFT extraction size, px (default 2000, as ANCHORS.md; "
                             "-1 = pycolmap 4.2.1's own default, 3200)")
    parser.add_argument("--rounds", type=int, default=3, help="aeromap and the peers, alternately (default 3)")
    parser.add_argument("--max-load", type=float, default=0.5,
                        help="1-minute load average that counts as a quiet machine (default 0.5)")
    parser.add_argument("--wait", type=float, default=300, help="seconds to wait for a quiet machine (default 300)")
    parser.add_argument("--blending", action="store_true",
                        help="also blend aeromap's per-photo orthos with enblend and OpenCV (≈ 4 min more)")
    parser.add_argument("--json", type=Path, default=None, help="also write everything to this JSON file")
    parser.add_argument("--keep", action="store_true", help="keep the temporary outputs (the path is printed)")
    args = parser.parse_args(argv)

    root, reference, all_photos = dataset_paths(args.data)
    n = len(all_photos) if args.photos is None else args.photos
    if not 1 < n <= len(all_photos):
        sys.exit(f"benchmarks/peers.py: --photos must be between 2 and {len(all_photos)}")
    tmp = Path(tempfile.mkdtemp(prefix="aeromap-peers-"))
    try:
        result = measure(args, reference, all_photos, n, tmp)
        result["ratios"] = headline_ratios(result)
        print_report(result)
    finally:
        if args.keep:
            print(f"\nkept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1, default=str))
        print(f"wrote {args.json}")
    return 0


def measure(args, reference: Path, all_photos: list[Path], n: int, tmp: Path) -> dict:
    """Run every tool once, in order (aeromap first: the others use its DTM and cameras)."""
    images = photo_folder(all_photos, n, tmp)
    for p in all_photos[:n]:                    # every tool then reads the JPEGs from the page cache
        p.read_bytes()
    res = args.res
    print(f"{DATASET}: {n} of {len(all_photos)} photos, {res} m, {os.cpu_count()} CPUs, {args.rounds} rounds "
          f"(aeromap and the peers alternately); outputs in {tmp}", flush=True)
    quiet = wait_for_quiet(args.max_load, args.wait)
    load_before = os.getloadavg()

    def step(label: str, task: str, **params) -> dict:
        print(f"  {label} ...", end=" ", flush=True)
        r = run_child(task, params, tmp)
        print(f"{r['process']['seconds']:.1f} s" + (f"  FAILED: {r['error']}" if "error" in r else ""), flush=True)
        return r

    rounds, dtm = [], None
    for i in range(args.rounds):
        one: dict = {}
        for tool in ("aeromap", "peer") if i % 2 == 0 else ("peer", "aeromap"):
            if tool == "aeromap":
                out = tmp / f"aeromap{i}"
                one["aeromap"] = step(f"round {i + 1}: aeromap full", "aeromap", images=images, out=out, res=res)
                if dtm is None and "error" not in one["aeromap"] and (out / "dtm.tif").is_file():
                    dtm = out / "dtm.tif"
                continue
            (tmp / f"colmap{i}").mkdir()
            one["pycolmap"] = step(f"round {i + 1}: pycolmap extract + match + map + align", "colmap", images=images,
                                   work=tmp / f"colmap{i}", max_image_size=args.colmap_max_image_size)
            one["orthority"] = step(f"round {i + 1}: orthority", "orthority", images=images,
                                    cameras=one["pycolmap"]["cameras"], dem=dtm, res=res, out=tmp / f"orthority{i}") \
                if "error" not in one["pycolmap"] and dtm is not None else \
                {"error": "skipped: needs pycolmap's cameras and aeromap's DTM"}
        one["load_after"] = os.getloadavg()[0]
        rounds.append(one)

    aero, colmap, oty = (median_round(rounds, key) for key in ("aeromap", "pycolmap", "orthority"))
    aero_dir = tmp / "aeromap0"
    dtm, cams, mosaic = aero_dir / "dtm.tif", aero_dir / "cameras.json", aero_dir / "orthophoto.tif"
    have_aero = "error" not in rounds[0]["aeromap"] and dtm.is_file() and cams.is_file() and mosaic.is_file()
    skipped = {"error": "skipped: aeromap did not finish" if not have_aero else "skipped: --blending not given"}
    oty_dir = next((tmp / f"orthority{i}" for i, r in enumerate(rounds) if "error" not in r["orthority"]), None)

    blend = {key: skipped for key in ("orthos", "canvas", "enblend", "opencv", "aeromap")}
    if have_aero and args.blending:
        blend["orthos"] = step("aeromap per-photo orthos", "aeromap_orthos", images=images, cameras=cams,
                               dtm=dtm, res=res, out=tmp / "orthos")
        blend["canvas"] = step("orthos onto one canvas", "canvas", orthos=tmp / "orthos", canvas=mosaic,
                               out=tmp / "layers")
        layers = blend["canvas"].get("layers", [])
        if layers:
            print("  enblend ...", end=" ", flush=True)
            blend["enblend"] = e = run_enblend(layers, tmp / "enblend.tif", tmp)
            print(f"{e['stages']['enblend']['seconds']:.1f} s" if "stages" in e else "",
                  f"FAILED: {e['error']}" if "error" in e else "", flush=True)
            if "error" not in e:
                georeference_like(tmp / "enblend.tif", mosaic)
            blend["opencv"] = step("OpenCV MultiBandBlender", "opencv_blend", layers=layers,
                                   out=tmp / "opencv_aeromap_orthos.tif")
        blend["aeromap"] = step("aeromap blended_mosaic", "aeromap_blend", images=images, cameras=cams,
                                dtm=dtm, res=res, out=tmp / "aeromap_blend.tif")

    oty_mosaic = {"canvas": {"error": "skipped: no orthority orthos"}, "opencv": {"error": "skipped"}}
    if oty_dir is not None and have_aero:
        oty_mosaic["canvas"] = step("orthority orthos onto the canvas", "canvas", orthos=oty_dir,
                                    canvas=mosaic, out=tmp / "layers_orthority")
        if oty_mosaic["canvas"].get("layers"):
            oty_mosaic["opencv"] = step("OpenCV MultiBandBlender (orthority orthos)", "opencv_blend",
                                        layers=oty_mosaic["canvas"]["layers"], out=tmp / "opencv_orthority.tif")

    print("  offsets from NodeODM ...", flush=True)
    quality = {}
    for label, path in (("aeromap orthophoto", mosaic),
                        ("OpenCV mosaic of aeromap orthos", tmp / "opencv_aeromap_orthos.tif"),
                        ("enblend mosaic of aeromap orthos", tmp / "enblend.tif"),
                        ("pycolmap + orthority, OpenCV mosaic", tmp / "opencv_orthority.tif")):
        if path.is_file() and reference.is_file():
            quality[label] = offsets(path, reference)
    if "cameras" in colmap and cams.is_file():
        quality["camera centres, pycolmap (GPS-aligned) - aeromap"] = camera_agreement(Path(colmap["cameras"]), cams)
    align = colmap.get("stages", {}).get("align", {})
    if have_aero and "points_median_z_m" in align:
        import rasterio

        with rasterio.open(dtm) as src:
            ground = float(np.ma.median(src.read(1, masked=True)))
        quality["ground_median_z_m"] = {"aeromap_dtm": round(ground, 2), "pycolmap_points": align["points_median_z_m"],
                                        "pycolmap_focal_px": align.get("focal_px"),
                                        "aeromap_focal_px": aero.get("summary", {}).get("focal_px")}

    return {"dataset": DATASET, "date": time.strftime("%Y-%m-%d %H:%M"), "photos": n, "resolution_m": res,
            "colmap_max_image_size": args.colmap_max_image_size, "rounds": rounds, "quiet": quiet,
            "aeromap": aero, "pycolmap": colmap, "orthority": oty, "blending": blend,
            "orthority_mosaic": oty_mosaic, "quality": quality,
            "load_average": [load_before, os.getloadavg()], "environment": versions()}


def wait_for_quiet(max_load: float, wait_s: float) -> bool:
    """Wait up to ``wait_s`` for the 1-minute load average to fall to ``max_load``; say what it is."""
    deadline = time.time() + wait_s
    while (load := os.getloadavg()[0]) > max_load and time.time() < deadline:
        print(f"  load average {load:.2f} > {max_load}: waiting for a quiet machine ...", flush=True)
        time.sleep(15)
    quiet = load <= max_load
    print(f"  load average {load:.2f}: " + ("quiet" if quiet else
          "BUSY: something else is running, the peers' times will be inflated and the ratio unfair"), flush=True)
    return quiet


def median_round(rounds: list[dict], key: str) -> dict:
    """The result of ``key`` in the round where its whole process took the median time (a failed
    tool's first error if it failed in every round)."""
    done = sorted((r[key] for r in rounds if "error" not in r[key]), key=lambda x: x["process"]["seconds"])
    return done[(len(done) - 1) // 2] if done else rounds[0][key]


def seconds(r: dict, stage: str | None = None) -> float | None:
    """A tool's stage seconds, or its whole process's (``stage`` None); None if it failed."""
    if "error" in r:
        return None
    return r.get("process", {}).get("seconds") if stage is None else r.get("stages", {}).get(stage, {}).get("seconds")


def headline_ratios(r: dict) -> dict:
    """The issue's two ratios and the variants worth having beside them."""
    b, om = r["blending"], r["orthority_mosaic"]
    ortho_stage = seconds(r["aeromap"], "ortho")
    aero_walls = [seconds(one["aeromap"]) for one in r["rounds"] if seconds(one["aeromap"])]
    peer_walls = [seconds(one["pycolmap"]) + seconds(one["orthority"]) for one in r["rounds"]
                  if seconds(one["pycolmap"]) and seconds(one["orthority"])]
    aero_wall = float(np.median(aero_walls)) if aero_walls else None
    peers_wall = float(np.median(peer_walls)) if peer_walls else None
    to_mosaic = (peers_wall + seconds(om["canvas"]) + seconds(om["opencv"])
                 if peers_wall and seconds(om["opencv"]) else None)
    opencv = seconds(b["opencv"], "opencv_blend")
    route = (opencv + seconds(b["orthos"], "orthos") + seconds(b["canvas"], "canvas")) if opencv else None
    return {
        "aeromap_walls_s": aero_walls, "peers_walls_s": peer_walls,
        "aeromap_wall_s": aero_wall, "peers_wall_s": peers_wall, "peers_to_a_mosaic_wall_s": to_mosaic,
        "end_to_end_aeromap_over_peers": ratio(aero_wall, peers_wall), "end_to_end_target_max": 0.33,
        "end_to_end_aeromap_over_peers_to_a_mosaic": ratio(aero_wall, to_mosaic),
        "aeromap_ortho_stage_s": ortho_stage, "enblend_s": seconds(b["enblend"], "enblend"),
        "opencv_blend_s": opencv, "opencv_route_s": route,
        "blending_enblend_over_aeromap": ratio(seconds(b["enblend"], "enblend"), ortho_stage),
        "blending_target_min": 2.0,
        "blending_opencv_over_aeromap": ratio(opencv, ortho_stage),
        "blending_opencv_route_over_aeromap": ratio(route, ortho_stage),
    }


def print_report(r: dict) -> None:
    aero, colmap, oty, b, om = r["aeromap"], r["pycolmap"], r["orthority"], r["blending"], r["orthority_mosaic"]
    env, ratios = r["environment"], r["ratios"]

    def one(result: dict, key: str, label: str, note: str = "") -> tuple[str, dict | None, str]:
        return (label, result.get("stages", {}).get(key), result.get("error", note))

    s = aero.get("summary", {})
    rows = stage_rows(aero, {"photos": "photos (EXIF/XMP)", "poses": "poses from tags",
                             "sfm": "sfm (features, matching, mapping, adjustment)",
                             "terrain": "terrain (DTM fit)", "ortho": "ortho (projection + seams + blending + COG)"})
    rows.append(("whole process (wall, incl. start-up)", aero["process"], aero.get("error", "")))
    for stage, steps in aero.get("steps", {}).items():
        rows += [(f"  {stage} · {name}" + (" (summed over workers)" if stage == "ortho" and name in WORKER_STEPS
                                             else ""), {"seconds": value}, "") for name, value in steps.items()]
    print_table(f"aeromap {env.get('aeromap', '')} full mode, {r['resolution_m']} m (registered "
                f"{s.get('registered')}, {s.get('points')} points, RMS {s.get('reprojection_rms_px')} px, "
                f"GSD {fmt(s.get('gsd_m'), '.3f')} m, photos decoded at 1/{s.get('decode_reduction')})", rows)

    cs = colmap.get("stages", {})
    m, align = cs.get("map", {}), cs.get("align", {})
    rows = stage_rows(colmap, {"extract": f"extract_features (SIFT, {r['colmap_max_image_size']} px)",
                               "match": "match_exhaustive", "map": "incremental_mapping",
                               "align": "align to GPS + export"})
    rows.append(("pycolmap process (wall)", colmap["process"], colmap.get("error", "")))
    failed = oty.get("failed")
    rows.append(one(oty, "orthority", "orthority (all photos, aeromap's DTM)",
                    f"{len(failed)} photos failed: {sorted(set(failed.values()))}" if failed else ""))
    rows.append(("orthority process (wall)", oty.get("process"), ""))
    if ratios["peers_wall_s"]:
        rows.append(("pycolmap + orthority (walls added)", {"seconds": ratios["peers_wall_s"], "peak_mb": max(
            colmap["process"]["peak_mb"], oty["process"]["peak_mb"])}, ""))
    print_table(f"pycolmap {env.get('pycolmap', '')} defaults + orthority {env.get('orthority', '')} (registered "
                f"{m.get('registered')}, {m.get('points')} points, mean reprojection "
                f"{m.get('mean_reprojection_error_px')} px, GPS residual RMS {align.get('gps_residual_rms_m')} m)", rows)

    if all("error" in b[key] for key in ("orthos", "canvas", "enblend", "opencv", "aeromap")):
        print(f"\nblending the same per-photo orthos: {b['orthos']['error']}")
    else:
        canvas = b["canvas"].get("stages", {}).get("canvas", {})
        print_table(f"blending the same {canvas.get('layers', '?')} per-photo orthos "
                    f"({canvas.get('canvas_mpx', '?')} Mpx canvas)", [
                        one(b["orthos"], "orthos", "per-photo orthos (aeromap.ortho.ortho_photos)"),
                        one(b["canvas"], "canvas", "onto one canvas (full-size RGBA TIFF layers)"),
                        one(b["enblend"], "enblend", "enblend (defaults)"),
                        one(b["opencv"], "opencv_blend", f"OpenCV MultiBandBlender ({BANDS} bands, DT seams)"),
                        ("aeromap ortho stage (run_map)", aero.get("stages", {}).get("ortho"), ""),
                        one(b["aeromap"], "blended_mosaic", "aeromap blended_mosaic (standalone)")])
    print_table("pycolmap + orthority to a mosaic (for the offsets)", [
        one(om["canvas"], "canvas", "orthority orthos onto the canvas"),
        one(om["opencv"], "opencv_blend", "OpenCV MultiBandBlender")])

    print("\nrounds (whole processes, wall seconds)")
    print(f"  {'round':<6} {'first':<8} {'aeromap':>8} {'pycolmap':>9} {'orthority':>10} {'peers':>8} {'load':>6}")
    for i, one in enumerate(r["rounds"]):
        colmap_s, oty_s = seconds(one["pycolmap"]), seconds(one["orthority"])
        print(f"  {i + 1:<6} {'aeromap' if i % 2 == 0 else 'peers':<8} {fmt(seconds(one['aeromap'])):>8} "
              f"{fmt(colmap_s):>9} {fmt(oty_s):>10} {fmt(colmap_s + oty_s if colmap_s and oty_s else None):>8} "
              f"{one['load_after']:>6.2f}")
    if not r["quiet"]:
        print("  the machine was BUSY when the run began: the ratio is not a fair one")

    print("\nheadline ratios")
    print(f"  end-to-end  aeromap {fmt(ratios['aeromap_wall_s'])} s / pycolmap + orthority "
          f"{fmt(ratios['peers_wall_s'])} s = {fmt(ratios['end_to_end_aeromap_over_peers'], '.3f')}   "
          f"(medians of {len(ratios['aeromap_walls_s'])} and {len(ratios['peers_walls_s'])}; target <= 0.33)")
    print(f"              against pycolmap + orthority + canvas + OpenCV blend "
          f"({fmt(ratios['peers_to_a_mosaic_wall_s'])} s): "
          f"{fmt(ratios['end_to_end_aeromap_over_peers_to_a_mosaic'], '.3f')}")
    if ratios["enblend_s"]:
        print(f"  blending    enblend {ratios['enblend_s']:.1f} s / aeromap ortho stage "
              f"{fmt(ratios['aeromap_ortho_stage_s'])} s = {fmt(ratios['blending_enblend_over_aeromap'], '.2f')}"
              f"   (target >= 2)")
    else:
        print(f"  blending    enblend: {b['enblend'].get('error', 'did not run')}")
    if ratios["opencv_blend_s"]:
        print(f"              OpenCV blend {fmt(ratios['opencv_blend_s'])} s / aeromap ortho stage "
              f"{fmt(ratios['aeromap_ortho_stage_s'])} s = {fmt(ratios['blending_opencv_over_aeromap'], '.2f')}"
              f"   (blend only; with the per-photo orthos and the canvas, {fmt(ratios['opencv_route_s'])} s: "
              f"{fmt(ratios['blending_opencv_route_over_aeromap'], '.2f')})")

    print(f"\noffsets from NodeODM's orthophoto ({OFFSET_RES} m, {OFFSET_BLOCK} px blocks)")
    for label, q in r["quality"].items():
        if "rmse_m" in q:
            print(f"  {label:<38} rmse {q['rmse_m']:.2f} m, median shift ({q['median_shift_m'][0]:+.2f}, "
                  f"{q['median_shift_m'][1]:+.2f}) m, median |shift| {fmt(q['median_abs_m'], '.2f')} m, "
                  f"{q['blocks']} of {q['blocks_tried']} blocks")
        elif "centre_rms_m" in q:
            print(f"  {label}: RMS (E, N, up) {q['centre_rms_m']} m over {q['photos']} photos")
        elif "aeromap_dtm" in q:
            print(f"  ground, median height: aeromap's DTM {q['aeromap_dtm']:.2f} m, pycolmap's aligned points "
                  f"{q['pycolmap_points']:.2f} m (focal: pycolmap {q['pycolmap_focal_px']} px, aeromap "
                  f"{q['aeromap_focal_px']} px)")
        else:
            print(f"  {label:<38} {q.get('error', q)}")
    before, after = r["load_average"]
    print(f"\nload average (1 min) before {before[0]:.2f}, after {after[0]:.2f}")


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--child":
        sys.exit(child_main(*sys.argv[2:]))
    sys.exit(main())
