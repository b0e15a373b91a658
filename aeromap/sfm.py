"""Tie points and bundle adjustment: photos with GPS/IMU tags → adjusted poses, cameras, sparse points.

Features are OpenCV SIFT found at a reduced size (their positions are stored in full-resolution
pixels); pairs are the photos' GPS neighbours whose predicted footprints overlap; pycolmap matches
them (ratio test, cross check, RANSAC verification; in batches on the executor's workers) and
runs its incremental mapper with the GPS positions as priors (on a large block, in overlapping
partitions on the workers, merged: :mod:`aeromap.mapping`). A final pose-prior bundle
adjustment refines the lens distortion of each camera model, drops outlying observations and
reports reprojection RMS and GPS residuals (on a large block, on a skeleton of the longest
tracks and then window by window: :mod:`aeromap.windows`).
Features and pair batches run on the executor; every stage's work is kept in the COLMAP
database as it arrives, so a stopped run goes on from there.

Frames: COLMAP works in a local Cartesian frame, the site CRS minus ``origin`` (metres), so its
doubles keep their precision; COLMAP's pixel centres sit at +0.5 of OpenCV's (docs/coordinates.md).

Focal length: over flat ground seen from nadir, focal length and flying height are not separable
(the photos look the same if both scale together), so GPS cannot fix the focal; it stays at the
tags' value unless ``refine_focal`` is asked for. The orthophoto does not depend on that choice.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from aeromap import windows
from aeromap.camera import Camera, CameraModel, Pose
from aeromap.errors import InputError, ReconstructionError
from aeromap.execute import SerialExecutor, sized
from aeromap.frame import Frame, footprint
from aeromap.georef import Control, adjustment_options, every_photo, georeference, level_block
from aeromap.mapping import RANDOM_SEED, Progress, colmap_quiet, map_block
from aeromap.steps import StepTimes

log = logging.getLogger(__name__)


def _ignore(done: int, total: int) -> None:
    """A progress callback that shows nothing."""

#: COLMAP's pixel-centre convention minus OpenCV's (pixels).
COLMAP_SHIFT = 0.5


@dataclass(frozen=True, kw_only=True)
class SfmConfig:
    """Options of the tie-point and adjustment stages."""

    feature_width: int = 1500       # SIFT's finest octave is at least this wide (see feature_reduction)
    features_per_mpx: float = 5000  # features kept per megapixel decoded, the largest-scale ones
    max_features: int = 8000        # and at most this many per photo (fine texture is noisier)
    contrast: float = 0.01          # SIFT contrast threshold (OpenCV's default 0.04 misses sand, crops)
    neighbours: int = 10            # pair each photo with at most this many GPS neighbours
    gps_sigma_h: float = 2.0        # GPS accuracy, horizontal, metres (1 sigma)
    gps_sigma_v: float = 3.0        # GPS altitude
    baro_sigma: float = 0.5         # take-off height + barometric relative altitude
    attitude_sigma: float = 2.0     # gimbal/IMU angles, degrees
    max_error_px: float = 1.5       # observations farther than this from their point are outliers
    refine_focal: bool = False      # self-calibrate the focal length too (needs relief or obliques)
    flight_height: float | None = None   # photos without GPS or control: their height above the ground, m
    partition_above: int = 150      # more photos than this are mapped in partitions, merged
    partition_photos: int = 50      # at most this many photos per partition (and a ring of neighbours)


@dataclass(frozen=True)
class Prior:
    """What the tags say of one photo's pose, with their accuracy (1 sigma): horizontal and
    vertical position (m), attitude (degrees; None when the photo carries no attitude)."""

    sigma_h: float
    sigma_v: float
    sigma_attitude: float | None

    @property
    def covariance(self) -> np.ndarray:
        """Of the position (3, 3), m²."""
        return np.diag([self.sigma_h ** 2, self.sigma_h ** 2, self.sigma_v ** 2])

    @classmethod
    def of(cls, photo, config: SfmConfig, sigma_h: float | None = None, sigma_v: float | None = None) -> Prior:
        """The prior of a :class:`~aeromap.photos.Photo`: barometric heights where it has them;
        ``sigma_h``, ``sigma_v`` the accuracy its position is given with (``geo.txt``), if any."""
        vertical = config.baro_sigma if photo.relative_alt is not None else config.gps_sigma_v
        return cls(sigma_h or config.gps_sigma_h, sigma_v or vertical,
                   config.attitude_sigma if photo.gimbal is not None else None)


@dataclass
class Features:
    """SIFT features of one photo: ``keypoints`` (N, 4) float32 x, y (COLMAP pixels), scale,
    orientation; ``descriptors`` (N, 128) uint8, RootSIFT scaled as COLMAP stores them."""

    keypoints: np.ndarray
    descriptors: np.ndarray


@dataclass
class Reconstruction:
    """The adjusted result: frames (adjusted poses and cameras), sparse points ``xyz`` (3, N) in
    the site CRS, and the report."""

    frames: list[Frame]
    xyz: np.ndarray
    report: dict


# ------------------------------------------------------------------------------------ features


def feature_reduction(width: int, feature_width: int) -> int:
    """The decode reduction (1, 2, 4 or 8) of a photo ``width`` px wide whose doubled width is
    closest to, but not below, ``feature_width``.

    SIFT's first octave is the decoded image doubled. Decoding at half the width wanted gives the
    same largest-scale features as decoding at that width and dropping the finest octave (the
    photo's detail at that scale is below the first octave's blur), for a quarter of the work.
    """
    reduction = 1
    while reduction < 8 and width / reduction >= feature_width:   # 2 × (width / (2 × reduction))
        reduction *= 2
    return reduction


def feature_count(width: int, height: int, reduction: int, config: SfmConfig) -> int:
    """How many features to keep of a ``width`` × ``height`` photo decoded at 1/``reduction``:
    in proportion to the decoded area (matching is quadratic in the count, and small photos
    gain little from more), up to ``config.max_features``."""
    decoded_mpx = (width // reduction) * (height // reduction) / 1e6
    return min(config.max_features, max(1, round(config.features_per_mpx * decoded_mpx)))


def extract_features(path: Path, reduction: int = 2, max_features: int = 8000,
                     contrast: float = 0.01) -> Features:
    """SIFT features of the photo at ``path``, decoded at 1/``reduction`` (a top-level function,
    so that it runs in worker processes); none if it cannot be decoded."""
    flags = {1: cv2.IMREAD_GRAYSCALE, 2: cv2.IMREAD_REDUCED_GRAYSCALE_2, 4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
             8: cv2.IMREAD_REDUCED_GRAYSCALE_8}
    gray = cv2.imread(str(path), flags[reduction])   # EXIF orientation applied, as Photo.width/height
    if gray is None:                       # reported as matching no other photo, not fatal
        log.warning("%s: cannot decode the image, no features", path)
        return Features(np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8))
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
    k = min(neighbours + 1, len(frames))
    _, nearest = cKDTree(centres).query(centres, k=k)       # linear in the photo count, not quadratic
    boxes = [footprint(f, ground, ground) for f in frames] if ground is not None else None
    pairs = set()
    for i, row in enumerate(np.asarray(nearest).reshape(len(frames), k)):
        for j in (int(j) for j in row if j != i):
            if boxes is None or _overlap(boxes[i], boxes[j]):
                pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


#: Up to this many photos, every pair is tried when pairs come from features (no GPS).
EXHAUSTIVE_PHOTOS = 40

#: Descriptors per photo (the largest-scale ones) that vote for a photo's neighbours.
VOTING_DESCRIPTORS = 400


def feature_pairs(descriptors: list[np.ndarray], neighbours: int) -> set[tuple[int, int]]:
    """Pairs (i < j) found by the photos' features alone: every pair of a small set, else each
    photo with the ``neighbours`` photos owning most of its descriptors' nearest neighbours (a
    FLANN index over every photo's :data:`VOTING_DESCRIPTORS` largest-scale descriptors (N, 128);
    linear in the photo count, unlike trying every pair)."""
    n = len(descriptors)
    if n <= EXHAUSTIVE_PHOTOS:
        return {(i, j) for i in range(n) for j in range(i + 1, n)}
    kept = [d[:VOTING_DESCRIPTORS] for d in descriptors]
    data = np.ascontiguousarray(np.vstack(kept), np.float32)
    owner = np.repeat(np.arange(n), [len(d) for d in kept])
    index = cv2.flann_Index(data, {"algorithm": 1, "trees": 4})          # randomised kd-trees
    nearest, _ = index.knnSearch(data, 6, params={"checks": 64})
    votes = np.zeros((n, n), np.int32)
    np.add.at(votes, (np.repeat(owner, nearest.shape[1]), owner[nearest.ravel()]), 1)
    np.fill_diagonal(votes, 0)
    votes += votes.T
    pairs = set()
    for i in range(n):
        for j in np.argsort(-votes[i], kind="stable")[:neighbours]:
            if votes[i, j] > 0:
                pairs.add((min(i, int(j)), max(i, int(j))))
    return pairs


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
    """The COLMAP database of a project: cameras (one per sensor and camera model, each
    calibrated on its own), one frame and image per photo, its GPS prior, features and matches."""

    def __init__(self, path: Path):
        self.path = path
        self.db = pycolmap.Database.open(str(path))

    def add_photos(self, frames: list[Frame], origin: np.ndarray, priors: dict[str, Prior]) -> dict[str, int]:
        """Write cameras, rigs, frames, images and pose priors; returns ``{photo name: image id}``."""
        sensors: dict[tuple[str, Camera], tuple[pycolmap.sensor_t, int]] = {}
        ids = {}
        for f in frames:
            key = (f.sensor, f.camera)
            if key not in sensors:
                cid = self.db.write_camera(_colmap_camera(f.camera))
                sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid)
                rig = pycolmap.Rig()
                rig.add_ref_sensor(sensor)
                sensors[key] = (sensor, self.db.write_rig(rig))
            sensor, rig_id = sensors[key]
            image_id = self.db.write_image(pycolmap.Image(name=f.name, camera_id=sensor.id))
            data = pycolmap.data_t(sensor, image_id)
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(data)
            self.db.write_frame(frame)
            if f.name in priors:                   # photos without GPS have none
                self.db.write_pose_prior(pycolmap.PosePrior(
                    position=f.pose.C - origin, position_covariance=priors[f.name].covariance,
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


def reconstruct(frames: list[Frame], priors: dict[str, Prior], workdir: Path, config: SfmConfig = SfmConfig(),
                executor=None, ground: float | None = None,
                progress: Callable[[str, int, int], None] | None = None,
                control: Control | None = None) -> Reconstruction:
    """Tie points, incremental mapping and the final adjustment of ``frames`` (poses from tags,
    ``priors`` their accuracy by photo name); the result is put on the datum that the tagged
    positions and attitudes give together (:func:`fuse_datum`), or on the ground ``control``.

    Photos without a prior (no GPS; their frame's pose is a placeholder) are paired by their
    features alone (:func:`feature_pairs`) and placed by the block. Work is kept in ``workdir``
    (``database.db``, ``sparse/``): a run that stops resumes from the photos whose features are
    stored and from a finished mapping. Photos that match nothing or cannot be registered are
    reported, not fatal; fewer than two registered photos is.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    tagged = [f for f in frames if f.name in priors]
    origin = block_origin(tagged, control)
    tick = (lambda stage: (lambda i, n: progress(stage, i, n))) if progress else (lambda stage: _ignore)
    steps = StepTimes()
    db = Database(workdir / "database.db")
    try:
        ids = _prepare(db, frames, origin, priors)
        with steps("features"):
            _extract(db, frames, ids, config, executor, tick("features"))
        with steps("matching"):
            pairs = _pairs(db, frames, tagged, ids, config, ground)
            matched = _match(db, frames, ids, pairs, executor, tick("matching"))
        gps = db.pose_priors()
    finally:
        db.close()
    if executor is not None:
        executor.rest()                               # the matching's workers let go
    with steps("mapping"):
        rec = map_block(workdir, frames[0].path.parent, len(frames), tick("mapping"), use_priors=bool(tagged),
                        partition_above=config.partition_above, partition_photos=config.partition_photos,
                        by_gps=control is None, executor=executor)
    by_name = {f.name: f for f in frames}
    with steps("adjustment"):
        if control is not None:
            positions = {ids[f.name]: (f.pose.C - origin, priors[f.name].covariance) for f in tagged}
            adjustment, control_report = georeference(rec, control, origin, positions, config.max_error_px,
                                                      config.refine_focal)
            adjusted, xyz, turned = to_frames(rec, by_name, origin), sparse_points(rec, origin), 0.0
        else:
            adjustment, control_report = adjust(rec, gps, config, tick("adjustment")), None
            if not tagged:                         # nothing places the block: level it, to scale if told
                adjustment["flight_height"] = level_block(rec, config.flight_height)
            adjusted, xyz = to_frames(rec, by_name, origin), sparse_points(rec, origin)
            if tagged:
                adjusted, xyz, turned = place_on_datum(adjusted, xyz, by_name, priors)
            else:
                turned = 0.0
    report = {"pairs": len(pairs), "registered": len(adjusted), "cameras": len(rec.cameras), "points": int(xyz.shape[1]),
              **adjustment, **gps_residuals([f for f in adjusted if f.name in priors], by_name),
              "datum_rotation_deg": round(turned, 4),
              "rejected": _unregistered(frames, adjusted, {n: matched[i] for n, i in ids.items()}),
              **photo_figures(image_residuals(rec), adjusted, {n: by_name[n] for n in priors if n in by_name}),
              **({"control": control_report} if control_report else {}), "steps_s": steps.report()}
    return Reconstruction(adjusted, xyz, report)


def block_origin(tagged: list[Frame], control: Control | None) -> np.ndarray:
    """The local frame's origin (site CRS, rounded to metres): the tagged photos' mean position,
    else the ground control's, else the CRS's origin."""
    if tagged:
        return np.round(np.mean([f.pose.C for f in tagged], axis=0))
    if control is not None and control.points:
        return np.round(np.mean([xyz for _, xyz, _ in control.points], axis=0))
    return np.zeros(3)


def _pairs(db: Database, frames: list[Frame], tagged: list[Frame], ids: dict[str, int], config: SfmConfig,
           ground: float | None) -> list[tuple[int, int]]:
    """The GPS neighbours of the tagged photos and, when some photos have no GPS, the pairs their
    features suggest (indices into ``frames``)."""
    index = {f.name: k for k, f in enumerate(frames)}
    pairs = {(index[tagged[i].name], index[tagged[j].name])
             for i, j in (select_pairs(tagged, config.neighbours, ground) if tagged else [])}
    if len(tagged) < len(frames):
        pairs |= feature_pairs([db.db.read_descriptors(ids[f.name]).data for f in frames], 2 * config.neighbours)
    return sorted((min(i, j), max(i, j)) for i, j in pairs)


def _prepare(db: Database, frames: list[Frame], origin: np.ndarray, priors: dict[str, Prior]) -> dict[str, int]:
    """Image ids of the photos, writing them into a new database (an existing one is reused)."""
    existing = {image.name: image.image_id for image in db.db.read_all_images()}
    if existing:
        if set(existing) != {f.name for f in frames}:
            raise InputError(f"{db.path} holds other photos: remove it to start again")
        return existing
    return db.add_photos(frames, origin, priors)


def _extract(db: Database, frames: list[Frame], ids: dict[str, int], config: SfmConfig, executor,
             progress: Progress) -> None:
    """Features of every photo not yet in the database, written as each one arrives."""
    todo = [f for f in frames if not db.db.exists_keypoints(ids[f.name])]
    reductions = [feature_reduction(f.camera.width, config.feature_width) for f in todo]
    args = [(f.path, r, feature_count(f.camera.width, f.camera.height, r, config), config.contrast)
            for f, r in zip(todo, reductions)]
    done = len(frames) - len(todo)
    for frame, features in zip(todo, (executor or SerialExecutor()).map(_extract_task, args)):
        db.add_features(ids[frame.name], features)
        done += 1
        progress(done, len(frames))


def _extract_task(args: tuple) -> Features:
    return extract_features(*args)


#: Photo pairs matched per task: each task carries its photos' features to the worker.
PAIRS_PER_TASK = 32


@dataclass(frozen=True)
class MatchTask:
    """A batch of photo pairs to match and verify: ``pairs`` of image ids, and for each image id
    its name, camera, keypoints (N, 4) float32 and descriptors (N, 128) uint8, as in the database."""

    pairs: list[tuple[int, int]]
    images: dict[int, tuple[str, pycolmap.Camera, np.ndarray, np.ndarray]]
    threads: int = 1


def _match(db: Database, frames: list[Frame], ids: dict[str, int], pairs: list[tuple[int, int]], executor,
           progress: Progress) -> dict[int, int]:
    """Match and verify the ``pairs`` (indices into ``frames``; ``ids`` their image ids by name)
    not matched yet, a batch per task through ``executor``, each batch written as it arrives (a
    stopped run goes on from there); returns ``{image id: verified pairs}``."""
    todo = [(ids[frames[i].name], ids[frames[j].name]) for i, j in pairs]
    todo = [(a, b) for a, b in todo if not db.db.exists_two_view_geometry(a, b)]
    executor = executor or SerialExecutor()
    threads = max(1, (os.cpu_count() or 1) // max(executor.workers, 1))
    batches = [todo[k:k + PAIRS_PER_TASK] for k in range(0, len(todo), PAIRS_PER_TASK)]
    tasks = (MatchTask(batch, {i: _image_data(db, i) for i in sorted({i for pair in batch for i in pair})}, threads)
             for batch in batches)
    done = len(pairs) - len(todo)
    progress(done, len(pairs))
    for results in executor.map(match_batch, sized(tasks, len(batches))):
        for a, b, matches, geometry in results:
            db.db.write_matches(a, b, matches)
            db.db.write_two_view_geometry(a, b, geometry)
        done += len(results)
        progress(done, len(pairs))
    return db.verified_pairs()


def _image_data(db: Database, image_id: int) -> tuple[str, pycolmap.Camera, np.ndarray, np.ndarray]:
    image = db.db.read_image(image_id)
    return (image.name, db.db.read_camera(image.camera_id), db.db.read_keypoints(image_id),
            db.db.read_descriptors(image_id).data)


def match_batch(task: MatchTask) -> list[tuple[int, int, np.ndarray, pycolmap.TwoViewGeometry]]:
    """COLMAP's matching (ratio test, cross check) and geometric verification (RANSAC, seeded) of
    the task's pairs, in a database of their own in a temporary folder (a top-level function, so
    that it runs in worker processes): ``(id1, id2, matches (M, 2), two-view geometry)`` per pair."""
    with tempfile.TemporaryDirectory(prefix="aeromap-match-") as tmp, colmap_quiet():
        path = Path(tmp) / "batch.db"
        db = pycolmap.Database.open(str(path))
        for image_id, (name, camera, keypoints, descriptors) in task.images.items():
            if not db.exists_camera(camera.camera_id):
                db.write_camera(camera, use_camera_id=True)
            db.write_image(pycolmap.Image(name=name, camera_id=camera.camera_id, image_id=image_id),
                           use_image_id=True)
            db.write_keypoints(image_id, keypoints)
            db.write_descriptors(image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, descriptors))
        db.close()
        pairs_file = Path(tmp) / "pairs.txt"
        pairs_file.write_text("".join(f"{task.images[a][0]} {task.images[b][0]}\n" for a, b in task.pairs))
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = task.threads
        verification = pycolmap.TwoViewGeometryOptions()
        verification.ransac.random_seed = RANDOM_SEED
        pycolmap.match_image_pairs(str(path), matching_options=matching, pairing_options=pycolmap.ImportedPairingOptions(
            match_list_path=str(pairs_file)), verification_options=verification)
        db = pycolmap.Database.open(str(path))
        try:
            return [(a, b, db.read_matches(a, b) if db.exists_matches(a, b) else np.zeros((0, 2), np.uint32),
                     db.read_two_view_geometry(a, b) if db.exists_two_view_geometry(a, b) else pycolmap.TwoViewGeometry())
                    for a, b in task.pairs]
        finally:
            db.close()


#: Tracks per photo in the skeleton of a large block's adjustment (:mod:`aeromap.windows`).
SKELETON_TRACKS = 200


def adjust(rec: pycolmap.Reconstruction, priors: list, config: SfmConfig, progress: Progress = _ignore) -> dict:
    """Final bundle adjustment with GPS priors and a robust loss: the distortion (and, if asked,
    the focal length) of each camera is refined; observations beyond ``2 × max_error_px`` and then
    ``max_error_px`` are dropped between rounds. A block of more than ``partition_above`` photos
    is put on its priors by a similarity and adjusted once on a skeleton, its points in windows
    of that many photos, then filtered at ``max_error_px`` (:mod:`aeromap.windows`): one
    adjustment of the whole grows faster than the block, and a second round of the skeleton, on
    the filtered block, pulled the 2,000-photo block from 0.08 to 1.1 m out of shape.
    Returns the adjustment's figures; ``progress`` counts the steps."""
    options = adjustment_options(config.refine_focal)
    observations = rec.compute_num_observations()
    figures = {}
    if rec.num_reg_images() > config.partition_above:
        windows.align_to_priors(rec, priors)
        figures["adjustment_windows"] = windows.adjust_block(rec, priors, options, config.partition_above,
                                                             SKELETON_TRACKS, config.max_error_px, progress)
    else:
        thresholds = (2 * config.max_error_px, config.max_error_px)
        for done, threshold in enumerate(thresholds):
            pycolmap.ObservationManager(rec).filter_all_points3D(threshold, 1.0)
            pycolmap.create_pose_prior_bundle_adjuster(
                options, pycolmap.PosePriorBundleAdjustmentOptions(), every_photo(rec), priors, rec).solve()
            progress(done + 1, len(thresholds))
    return {"observations": rec.compute_num_observations(),
            "observations_dropped": observations - rec.compute_num_observations(), **figures}


def _rms(errors: np.ndarray) -> float:
    return round(float(np.sqrt(np.mean(np.square(errors)))), 4) if len(errors) else 0.0


# -------------------------------------------------------------------------------------- datum


@dataclass(frozen=True)
class RigidMove:
    """A small rigid motion of the whole block: ``x → R (x − centre) + centre + t`` (site CRS)."""

    R: np.ndarray
    t: np.ndarray
    centre: np.ndarray

    @property
    def degrees(self) -> float:
        return round(float(np.degrees(np.linalg.norm(cv2.Rodrigues(self.R)[0]))), 4)

    def points(self, xyz: np.ndarray) -> np.ndarray:
        """Moved points, (3, N)."""
        return self.R @ (xyz - self.centre[:, None]) + (self.centre + self.t)[:, None]

    def frame(self, f: Frame) -> Frame:
        C = self.points(f.pose.C[:, None])[:, 0]
        return replace(f, pose=Pose(C, self.R @ f.pose.R_wc))


def place_on_datum(adjusted: list[Frame], xyz: np.ndarray, tagged: dict[str, Frame],
                   priors: dict[str, Prior]) -> tuple[list[Frame], np.ndarray, float]:
    """The block (frames and points (3, N)) moved by :func:`fuse_datum`, applied again while it
    still turns it (it is linearised), and the total turn in degrees."""
    turned = 0.0
    for _ in range(DATUM_ITERATIONS):
        move = fuse_datum(adjusted, tagged, priors)
        adjusted, xyz = [move.frame(f) for f in adjusted], move.points(xyz)
        turned += move.degrees
        if move.degrees < 0.01:
            break
    return adjusted, xyz, turned


def fuse_datum(adjusted: list[Frame], tagged: dict[str, Frame], priors: dict[str, Prior]) -> RigidMove:
    """The rigid motion of the adjusted block that best agrees with the tags' positions and, where
    photos carry them, attitudes, each weighted by its accuracy.

    The bundle adjustment fixes the block's shape; its placement (3 rotations, 3 translations)
    rests on the GPS alone, whose noise turns a block by about σ / (√n × its size). The attitudes
    are a second, independent measure of the rotation. Linearised about the adjusted block:
    minimise Σ |ω × r_i + t − (G_i − C_i)|²_Σi + Σ |ω − ω_i|² / σa² over (ω, t), with
    r_i = C_i − centroid and ω_i the rotation vector of R_tag,i R_i^T.

    Attitudes more than :data:`ATTITUDE_GATE_DEG` from the photos' median are outliers (a yaw tag
    off by 180°); an axis on which the attitudes' mean disagrees with the GPS's rotation by more than
    :data:`ATTITUDE_AGREEMENT_SIGMA` (a compass bias, say) keeps the GPS's alone.
    """
    C = np.array([f.pose.C for f in adjusted])
    centre = C.mean(axis=0)
    normal, rhs = np.zeros((6, 6)), np.zeros(6)
    for f, r in zip(adjusted, C - centre):
        prior = priors[f.name]
        weight = np.diag([prior.sigma_h ** -2, prior.sigma_h ** -2, prior.sigma_v ** -2])
        J = np.hstack([-_skew(r), np.eye(3)])
        normal += J.T @ weight @ J
        rhs += J.T @ weight @ (tagged[f.name].pose.C - f.pose.C)
    omega_gps = np.linalg.lstsq(normal, rhs, rcond=None)[0][:3]
    info, omega = _attitude_rotation(adjusted, tagged, priors)
    if info is not None:
        cov_gps = np.diag(np.linalg.inv(normal + 1e-12 * np.eye(6)))[:3]   # huge where GPS cannot tell
        agree = np.abs(omega - omega_gps) <= ATTITUDE_AGREEMENT_SIGMA * np.sqrt(cov_gps + 1 / info)
        normal[:3, :3] += np.diag(np.where(agree, info, 0.0))
        rhs[:3] += np.where(agree, info * omega, 0.0)
    x = np.linalg.lstsq(normal, rhs, rcond=None)[0]
    return RigidMove(cv2.Rodrigues(x[:3])[0], x[3:], centre)


#: Photos whose attitude tag disagrees with the adjusted attitude by more than this beyond the
#: photos' median disagreement are left out (degrees): a yaw tag 180° off, say.
ATTITUDE_GATE_DEG = 10.0

#: :func:`fuse_datum` is linearised: it is applied again, up to this many times, until it turns
#: the block by less than 0.01° (a single flight line can leave the mapper tens of degrees off).
DATUM_ITERATIONS = 5

#: An axis of the attitudes' rotation is used only if it agrees with the GPS's within this many
#: sigma. Strict on purpose: a biased compass that gets in turns the whole map, while leaving a
#: good one out only costs the precision the GPS alone gives.
ATTITUDE_AGREEMENT_SIGMA = 2.0


def _attitude_rotation(adjusted: list[Frame], tagged: dict[str, Frame], priors: dict[str, Prior]
                       ) -> tuple[np.ndarray | None, np.ndarray]:
    """The block rotation that the attitude tags say (rotation vector (3,), world frame) and its
    information per axis (3,), 1 / variance of the mean of the photos' rotations, taking the
    larger of the tags' stated and observed scatter: ``(None, 0)`` without usable attitudes.
    Photos farther than :data:`ATTITUDE_GATE_DEG` from the photos' median rotation are left out."""
    tagged_attitude = [f for f in adjusted if priors[f.name].sigma_attitude is not None]
    if len(tagged_attitude) < 3:
        return None, np.zeros(3)
    omegas = np.array([cv2.Rodrigues(tagged[f.name].pose.R_wc @ f.pose.R_wc.T)[0].ravel()
                       for f in tagged_attitude])
    sigmas = np.radians([priors[f.name].sigma_attitude for f in tagged_attitude])
    inliers = np.degrees(np.linalg.norm(omegas - np.median(omegas, axis=0), axis=1)) <= ATTITUDE_GATE_DEG
    if inliers.sum() < 3:
        return None, np.zeros(3)
    omegas, sigmas = omegas[inliers], sigmas[inliers]
    variance = np.maximum(np.mean(np.square(sigmas)), omegas.var(axis=0, ddof=1))
    return len(omegas) / variance, omegas.mean(axis=0)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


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


def image_residuals(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """Reprojection errors (M,) of each registered photo's observations, by name (pixels of the
    photos as decoded, EXIF orientation applied), through aeromap's camera model, so the
    conversion from COLMAP is checked too."""
    cameras = {cid: to_camera(cam) for cid, cam in rec.cameras.items()}
    errors = {}
    for image, ji, point_ids in _observations(rec):
        xyz = np.array([rec.points3D[i].xyz for i in point_ids]).T
        predicted = cameras[image.camera_id].project(xyz, _pose(image, np.zeros(3)))
        errors[image.name] = np.hypot(*(predicted - (ji - COLMAP_SHIFT)))
    return errors


#: Bins of the reprojection errors' histogram in the report, pixels.
HISTOGRAM_EDGES = np.round(np.arange(0, 3.01, 0.1), 2)


def photo_figures(errors: dict[str, np.ndarray], adjusted: list[Frame], tagged: dict[str, Frame]) -> dict:
    """From the photos' reprojection ``errors`` (:func:`image_residuals`): their RMS over all and
    per photo, with its observations and its adjusted centre minus its GPS position (m, None
    without GPS); and the histogram of every error (the last bin takes all beyond)."""
    photos = [{"image": f.name, "reprojection_rms_px": _rms(errors.get(f.name, np.zeros(0))),
               "observations": int(len(errors.get(f.name, ()))),
               "gps_residual_m": [round(float(v), 3) for v in f.pose.C - tagged[f.name].pose.C]
               if f.name in tagged else None} for f in adjusted]
    every = np.concatenate(list(errors.values())) if errors else np.zeros(0)
    counts, _ = np.histogram(np.minimum(every, HISTOGRAM_EDGES[-1] - 1e-9), HISTOGRAM_EDGES)
    return {"reprojection_rms_px": _rms(every), "photos": photos,
            "residual_histogram": {"edges": HISTOGRAM_EDGES.tolist(), "counts": counts.tolist()}}


def sparse_points(rec: pycolmap.Reconstruction, origin: np.ndarray) -> np.ndarray:
    """The points ``xyz`` (3, N) in the site CRS."""
    return np.array([p.xyz for p in rec.points3D.values()]).T.reshape(3, -1) + origin[:, None]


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
