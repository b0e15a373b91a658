"""Tie points and bundle adjustment: photos with GPS/IMU tags → adjusted poses, cameras, sparse points.

Features are OpenCV SIFT found at a reduced size (their positions are stored in full-resolution
pixels); pairs are the photos' GPS neighbours whose predicted footprints overlap; pycolmap matches
them (ratio test, cross check, RANSAC verification) and runs its incremental mapper with the GPS
positions as priors. A final pose-prior bundle adjustment refines the lens distortion of each
camera model, drops outlying observations and reports reprojection RMS and GPS residuals.

Frames: COLMAP works in a local Cartesian frame, the site CRS minus ``origin`` (metres), so its
doubles keep their precision; COLMAP's pixel centres sit at +0.5 of OpenCV's (docs/coordinates.md).

Focal length: over flat ground seen from nadir, focal length and flying height are not separable
(the photos look the same if both scale together), so GPS cannot fix the focal; it stays at the
tags' value unless ``refine_focal`` is asked for. The orthophoto does not depend on that choice.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from aeromap.camera import Camera, CameraModel, Pose
from aeromap.errors import ReconstructionError
from aeromap.ortho import Frame, footprint

log = logging.getLogger(__name__)

#: COLMAP's pixel-centre convention minus OpenCV's (pixels).
COLMAP_SHIFT = 0.5

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class SfmConfig:
    """Options of the tie-point and adjustment stages."""

    reduction: int = 2              # features are found at 1/reduction of the photo size (1, 2, 4)
    max_features: int = 8000        # per photo, the largest-scale ones (fine texture is noisier)
    contrast: float = 0.01          # SIFT contrast threshold (OpenCV's default 0.04 misses sand, crops)
    neighbours: int = 10            # pair each photo with at most this many GPS neighbours
    gps_sigma_h: float = 2.0        # GPS accuracy, horizontal, metres (1 sigma)
    gps_sigma_v: float = 3.0        # vertical
    max_error_px: float = 1.5       # observations farther than this from their point are outliers
    refine_focal: bool = False      # self-calibrate the focal length too (needs relief or obliques)


@dataclass
class Features:
    """SIFT features of one photo: ``keypoints`` (N, 4) float32 x, y (COLMAP pixels), scale,
    orientation; ``descriptors`` (N, 128) uint8, RootSIFT scaled as COLMAP stores them."""

    keypoints: np.ndarray
    descriptors: np.ndarray


@dataclass
class Reconstruction:
    """The adjusted result: frames (adjusted poses and cameras), sparse points ``xyz`` (3, N) in
    the site CRS, their reprojection errors (N,) in pixels, and the report."""

    frames: list[Frame]
    xyz: np.ndarray
    errors: np.ndarray
    report: dict


# ------------------------------------------------------------------------------------ features


def extract_features(path: Path, reduction: int = 2, max_features: int = 8000,
                     contrast: float = 0.01) -> Features:
    """SIFT features of the photo at ``path``, decoded at 1/``reduction`` (a top-level function,
    so that it runs in worker processes)."""
    flags = {1: cv2.IMREAD_GRAYSCALE, 2: cv2.IMREAD_REDUCED_GRAYSCALE_2, 4: cv2.IMREAD_REDUCED_GRAYSCALE_4}
    gray = cv2.imread(str(path), flags[reduction] | cv2.IMREAD_IGNORE_ORIENTATION)
    if gray is None:
        raise ReconstructionError(f"{path}: cannot decode the image")
    sift = cv2.SIFT_create(contrastThreshold=contrast)
    keypoints = sift.detect(gray, None)
    keypoints = [keypoints[i] for i in np.argsort([-k.size for k in keypoints], kind="stable")[:max_features]]
    keypoints, desc = sift.compute(gray, keypoints)
    if desc is None:
        return Features(np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8))
    xy = (np.array([k.pt for k in keypoints], np.float64) + 0.5) * reduction   # COLMAP pixels
    shape = np.array([[k.size * reduction / 2, np.deg2rad(k.angle)] for k in keypoints])
    root = np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-9))
    return Features(np.hstack([xy, shape]).astype(np.float32),
                    np.clip(np.round(512 * root), 0, 255).astype(np.uint8))


# --------------------------------------------------------------------------------------- pairs


def select_pairs(frames: list[Frame], neighbours: int, ground: float | None) -> list[tuple[int, int]]:
    """Pairs (i < j) of each photo with its nearest GPS neighbours, kept where their footprints on
    the ground at height ``ground`` overlap (all neighbours when the ground height is unknown)."""
    centres = np.array([f.pose.C[:2] for f in frames])
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    boxes = [footprint(f, ground, ground) for f in frames] if ground is not None else None
    pairs = set()
    for i in range(len(frames)):
        for j in np.argsort(dist[i])[1:neighbours + 1]:
            if boxes is None or _overlap(boxes[i], boxes[int(j)]):
                pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def _overlap(a: tuple, b: tuple) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


# ------------------------------------------------------------------------------------ database


def _colmap_camera(camera: Camera) -> pycolmap.Camera:
    if camera.model is not CameraModel.BROWN:
        raise ReconstructionError(f"full mode supports Brown-Conrady cameras only, not {camera.model.value}")
    cam = pycolmap.Camera(model="OPENCV", width=camera.width, height=camera.height,
                          params=[camera.fx, camera.fy, camera.cx + COLMAP_SHIFT, camera.cy + COLMAP_SHIFT,
                                  camera.k1, camera.k2, camera.p1, camera.p2])
    cam.has_prior_focal_length = True
    return cam


class Database:
    """The COLMAP database of a project: cameras (one per distinct camera model), one frame and
    image per photo, its GPS prior, features and matches."""

    def __init__(self, path: Path):
        self.path = path
        self.db = pycolmap.Database.open(str(path))

    def add_photos(self, frames: list[Frame], origin: np.ndarray, sigma_h: float, sigma_v: float) -> dict[str, int]:
        """Write cameras, rigs, frames, images and pose priors; returns ``{photo name: image id}``."""
        sensors: dict[Camera, tuple[pycolmap.sensor_t, int]] = {}
        cov = np.diag([sigma_h ** 2, sigma_h ** 2, sigma_v ** 2])
        ids = {}
        for f in frames:
            if f.camera not in sensors:
                cid = self.db.write_camera(_colmap_camera(f.camera))
                sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid)
                rig = pycolmap.Rig()
                rig.add_ref_sensor(sensor)
                sensors[f.camera] = (sensor, self.db.write_rig(rig))
            sensor, rig_id = sensors[f.camera]
            image_id = self.db.write_image(pycolmap.Image(name=f.name, camera_id=sensor.id))
            data = pycolmap.data_t(sensor, image_id)
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(data)
            self.db.write_frame(frame)
            self.db.write_pose_prior(pycolmap.PosePrior(
                position=f.pose.C - origin, position_covariance=cov,
                coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN, corr_data_id=data))
            ids[f.name] = image_id
        return ids

    def add_features(self, image_id: int, features: Features) -> None:
        self.db.write_keypoints(image_id, features.keypoints)
        self.db.write_descriptors(image_id, pycolmap.FeatureDescriptors(
            pycolmap.FeatureExtractorType.SIFT, features.descriptors))

    def pose_priors(self) -> list:
        return self.db.read_all_pose_priors()

    def verified_pairs(self) -> dict[int, int]:
        """``{image id: number of verified pairs it belongs to}`` (0 for photos that match nothing)."""
        counts = {image.image_id: 0 for image in self.db.read_all_images()}
        for pair_id, inliers in zip(*self.db.read_two_view_geometry_num_inliers()):
            if inliers > 0:
                for image_id in pycolmap.pair_id_to_image_pair(pair_id):
                    counts[image_id] += 1
        return counts

    def close(self) -> None:
        self.db.close()


# -------------------------------------------------------------------------------- reconstruct


def reconstruct(frames: list[Frame], workdir: Path, config: SfmConfig = SfmConfig(), executor=None,
                ground: float | None = None, progress: Callable[[str, int, int], None] | None = None
                ) -> Reconstruction:
    """Tie points, incremental mapping and the final adjustment of ``frames`` (poses from tags).

    Work is kept in ``workdir`` (``database.db``, ``sparse/``): a run that stops resumes from the
    photos whose features are stored and from a finished mapping. Photos that match nothing or
    cannot be registered are reported, not fatal; fewer than two registered photos is.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    origin = np.round(np.mean([f.pose.C for f in frames], axis=0))
    tick = (lambda stage: (lambda i, n: progress(stage, i, n))) if progress else (lambda stage: None)
    db = Database(workdir / "database.db")
    try:
        ids = _prepare(db, frames, origin, config)
        _extract(db, frames, ids, config, executor, tick("features"))
        pairs = select_pairs(frames, config.neighbours, ground)
        matched = _match(db, frames, pairs, workdir, tick("matching"))
        priors = db.pose_priors()
    finally:
        db.close()
    rec = _map(workdir, frames[0].path.parent)
    adjustment = adjust(rec, priors, config)
    by_name = {f.name: f for f in frames}
    adjusted = to_frames(rec, by_name, origin)
    xyz, errors = sparse_points(rec, origin)
    report = {"pairs": len(pairs), "registered": len(adjusted), "points": int(xyz.shape[1]),
              **adjustment, **gps_residuals(adjusted, by_name),
              "rejected": _unregistered(frames, adjusted, {n: matched[i] for n, i in ids.items()})}
    return Reconstruction(adjusted, xyz, errors, report)


def _prepare(db: Database, frames: list[Frame], origin: np.ndarray, config: SfmConfig) -> dict[str, int]:
    """Image ids of the photos, writing them into a new database (an existing one is reused)."""
    existing = {image.name: image.image_id for image in db.db.read_all_images()}
    if existing:
        if set(existing) != {f.name for f in frames}:
            raise ReconstructionError(f"{db.path} holds other photos: remove it to start again")
        return existing
    return db.add_photos(frames, origin, config.gps_sigma_h, config.gps_sigma_v)


def _extract(db: Database, frames: list[Frame], ids: dict[str, int], config: SfmConfig, executor,
             progress: Progress) -> None:
    """Features of every photo not yet in the database, written as each one arrives."""
    todo = [f for f in frames if not db.db.exists_keypoints(ids[f.name])]
    args = [(f.path, config.reduction, config.max_features, config.contrast) for f in todo]
    results = executor.map(_extract_task, args) if executor is not None else map(_extract_task, args)
    done = len(frames) - len(todo)
    for frame, features in zip(todo, results):
        db.add_features(ids[frame.name], features)
        done += 1
        progress(done, len(frames))


def _extract_task(args: tuple) -> Features:
    return extract_features(*args)


def _match(db: Database, frames: list[Frame], pairs: list[tuple[int, int]], workdir: Path,
           progress: Progress) -> dict[int, int]:
    """Match and verify the pairs (once); returns ``{image id: verified pairs}``."""
    done = workdir / "matched"
    if not done.exists():
        pairs_file = workdir / "pairs.txt"
        pairs_file.write_text("".join(f"{frames[i].name} {frames[j].name}\n" for i, j in pairs))
        db.close()
        pycolmap.match_image_pairs(str(db.path), pairing_options=pycolmap.ImportedPairingOptions(
            match_list_path=str(pairs_file)))
        db.db = pycolmap.Database.open(str(db.path))
        done.touch()
    progress(len(pairs), len(pairs))
    return db.verified_pairs()


def _map(workdir: Path, image_dir: Path) -> pycolmap.Reconstruction:
    """COLMAP's incremental mapper with GPS priors, intrinsics held (once; kept in ``sparse/``)."""
    model = workdir / "sparse" / "model"
    if not (model / "images.bin").exists():
        shutil.rmtree(workdir / "sparse", ignore_errors=True)
        options = pycolmap.IncrementalPipelineOptions()
        options.use_prior_position = True
        options.use_robust_loss_on_prior_position = True
        options.ba_refine_focal_length = False
        options.ba_refine_extra_params = False
        options.extract_colors = False
        models = pycolmap.incremental_mapping(str(workdir / "database.db"), str(image_dir),
                                              str(workdir / "sparse"), options)
        if not models:
            raise ReconstructionError("the photos could not be tied together: no two photos share "
                                      "enough features (too little overlap or texture)")
        best = max(models.values(), key=lambda r: r.num_reg_images())
        model.mkdir(parents=True)
        best.write(str(model))
    return pycolmap.Reconstruction(str(model))


def adjust(rec: pycolmap.Reconstruction, priors: list, config: SfmConfig) -> dict:
    """Final bundle adjustment with GPS priors and a robust loss: the distortion (and, if asked,
    the focal length) of each camera is refined; observations beyond ``2 × max_error_px`` and then
    ``max_error_px`` are dropped between rounds. Returns the adjustment's figures."""
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = config.refine_focal
    options.refine_extra_params = True
    options.print_summary = False
    observations = rec.compute_num_observations()
    for threshold in (None, 2 * config.max_error_px, config.max_error_px):
        if threshold is not None:
            pycolmap.ObservationManager(rec).filter_all_points3D(threshold, 1.0)
        bundle = pycolmap.BundleAdjustmentConfig()
        for image_id in rec.reg_image_ids():
            bundle.add_image(image_id)
        pycolmap.create_pose_prior_bundle_adjuster(
            options, pycolmap.PosePriorBundleAdjustmentOptions(), bundle, priors, rec).solve()
    return {"observations": rec.compute_num_observations(),
            "observations_dropped": observations - rec.compute_num_observations(),
            "reprojection_rms_px": round(float(np.sqrt(np.mean(np.square(_residuals(rec))))), 4)}


# ------------------------------------------------------------------------------------ results


def to_camera(cam: pycolmap.Camera) -> Camera:
    """A COLMAP OPENCV camera as an aeromap :class:`Camera` (OpenCV pixel centres)."""
    fx, fy, cx, cy, k1, k2, p1, p2 = cam.params
    return Camera(cam.width, cam.height, fx, fy, cx - COLMAP_SHIFT, cy - COLMAP_SHIFT, k1, k2, p1, p2)


def _pose(image: pycolmap.Image, origin: np.ndarray) -> Pose:
    m = image.cam_from_world().matrix()
    R_cw, t = m[:, :3], m[:, 3]
    return Pose(origin - R_cw.T @ t, R_cw.T.copy())


def to_frames(rec: pycolmap.Reconstruction, by_name: dict[str, Frame], origin: np.ndarray) -> list[Frame]:
    """The registered photos with their adjusted poses and cameras, in the input order."""
    cameras = {cid: to_camera(cam) for cid, cam in rec.cameras.items()}
    found = {im.name: replace(by_name[im.name], camera=cameras[im.camera_id], pose=_pose(im, origin))
             for im in rec.images.values() if im.has_pose}
    return [found[name] for name in by_name if name in found]


def _observations(rec: pycolmap.Reconstruction) -> Iterable[tuple[pycolmap.Image, np.ndarray, np.ndarray]]:
    """Per registered image: the image, its observed ``ji`` (2, M) and their points' ids (M,)."""
    for image in rec.images.values():
        if not image.has_pose:
            continue
        obs = [(p.xy, p.point3D_id) for p in image.points2D if p.has_point3D()]
        if obs:
            yield image, np.array([o[0] for o in obs]).T, np.array([o[1] for o in obs])


def _residuals(rec: pycolmap.Reconstruction) -> np.ndarray:
    """Reprojection errors of every observation (pixels of the photos as stored), through
    aeromap's camera model, so the conversion from COLMAP is checked too."""
    cameras = {cid: to_camera(cam) for cid, cam in rec.cameras.items()}
    errors = []
    for image, ji, point_ids in _observations(rec):
        xyz = np.array([rec.points3D[i].xyz for i in point_ids]).T
        predicted = cameras[image.camera_id].project(xyz, _pose(image, np.zeros(3)))
        errors.append(np.hypot(*(predicted - (ji - COLMAP_SHIFT))))
    return np.concatenate(errors) if errors else np.zeros(0)


def sparse_points(rec: pycolmap.Reconstruction, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The points: ``xyz`` (3, N) in the site CRS and their mean reprojection errors (N,)."""
    points = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in points]).T.reshape(3, -1) + origin[:, None]
    return xyz, np.array([p.error for p in points])


def gps_residuals(adjusted: list[Frame], tagged: dict[str, Frame]) -> dict:
    """RMS (E, N, up) of adjusted camera centres minus their GPS positions, metres."""
    if not adjusted:
        return {}
    diff = np.array([f.pose.C - tagged[f.name].pose.C for f in adjusted])
    rms = np.sqrt(np.mean(diff ** 2, axis=0))
    return {"gps_residual_rms_m": [round(float(v), 3) for v in rms]}


def _unregistered(frames: list[Frame], adjusted: list[Frame], matched: dict[str, int]) -> list[dict]:
    """``{image, reason}`` for the photos left out, given ``{name: verified pairs}``."""
    registered = {f.name for f in adjusted}
    return [{"image": f.name, "reason": "matches no other photo" if not matched[f.name] else
             f"could not be registered ({matched[f.name]} matching photos)"}
            for f in frames if f.name not in registered]
