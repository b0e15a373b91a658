"""COLMAP's incremental mapper on a block of photos: whole, or in partitions on the executor's workers.

A small block is mapped at once. A block of more than ``partition_above`` photos, all with GPS
priors, is cut into compact partitions of at most ``partition_photos`` photos by their GPS
positions (:func:`partitions`), each with a ring of its neighbours so that neighbours share
photos. Each partition is mapped on its own in a worker process (:func:`map_partition`),
reading only its photos from the database, and put on its photos' GPS priors; its models are
written to disk. They are merged in one model (:func:`merge`): each photo takes the pose that
its own partition gave it, and the points of different partitions that share an observation
become one point, so that the final adjustment ties the partitions together.

Memory is that of one partition per worker and of the merged model; COLMAP's hierarchical mapper
held the whole block's correspondences and every partition's model in one process until it
merged them. On the 2,000-photo benchmark block the hierarchical mapper peaked at 3.3 GB in
one process, and its merged block was 35.7 m out of shape. Here the peak is 1.3 GB over the
two workers, the merged block takes 1.5 GB in the main process, and it is 0.78 m out of shape
(camera centres after a rigid fit to the truth; 0.047 m after the final adjustment).

Photos without GPS have nothing to cut a block by: such a block still goes to the hierarchical
mapper, and so does a block on ground control (see :func:`map_block`).

Frames: the database's local Cartesian frame (the site CRS minus the block's origin, metres), the
frame of the pose priors."""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from aeromap import windows
from aeromap.errors import ReconstructionError
from aeromap.execute import SerialExecutor

#: Seed of COLMAP's RANSAC and mapper, so that a run and its resumed twin agree.
RANDOM_SEED = 1

#: Partitions of a large block without GPS mapped at the same time by COLMAP's hierarchical mapper.
PARTITIONS_AT_ONCE = 2

#: Each partition holds its photos' nearest neighbours too, this many per photo (a ring of one).
RING = 8

Progress = Callable[[int, int], None]


@contextlib.contextmanager
def colmap_quiet() -> Iterator[None]:
    """COLMAP's warnings and errors only, for a while (its per-task chatter is not the user's)."""
    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(before, pycolmap.logging.Level.WARNING.value)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


def incremental_options(use_priors: bool) -> pycolmap.IncrementalPipelineOptions:
    """The mapper's options: GPS priors with a robust loss (``use_priors``), intrinsics held,
    one thread (threads draw from their own PRNGs: not reproducible), fewer global adjustments."""
    options = pycolmap.IncrementalPipelineOptions()
    options.use_prior_position = use_priors
    options.use_robust_loss_on_prior_position = True
    options.ba_refine_focal_length = False
    options.ba_refine_extra_params = False
    options.extract_colors = False
    options.num_threads = 1
    options.random_seed = options.mapper.random_seed = options.triangulation.random_seed = RANDOM_SEED
    options.ba_global_frames_ratio = options.ba_global_points_ratio = 1.4
    options.ba_global_max_refinements, options.ba_local_max_refinements = 2, 1
    return options


def map_block(workdir: Path, image_dir: Path, photos: int, progress: Progress, *, partition_above: int,
              partition_photos: int, use_priors: bool = True, by_gps: bool = True,
              executor=None) -> pycolmap.Reconstruction:
    """The block of ``workdir/database.db`` mapped (once; kept in ``workdir/sparse/model``);
    ``progress`` counts the photos mapped. See the module's note for which mapper; ``by_gps``
    false keeps a large block off the partitions (a block on ground control: its check points
    were 0.57 m off at 200 photos in partitions, against their 0.15 m bar)."""
    model = workdir / "sparse" / "model"
    if not (model / "images.bin").exists():
        database = workdir / "database.db"
        names, centres = _prior_centres(database)
        if photos > partition_above and use_priors and by_gps and len(centres) == photos:
            best = _map_partitions(database, image_dir, workdir / "sparse" / "parts", names, centres,
                                   partition_photos, executor or SerialExecutor(), progress)
        else:
            shutil.rmtree(workdir / "sparse", ignore_errors=True)
            models = _map_at_once(database, image_dir, workdir / "sparse", photos, progress, use_priors,
                                  partition_above, partition_photos)
            best = max(models, key=lambda r: r.num_reg_images(), default=None)
        if best is None or best.num_reg_images() < 2:
            raise ReconstructionError("the photos could not be tied together: no two photos share "
                                      "enough features (too little overlap or texture)")
        model.mkdir(parents=True)
        best.write(str(model))
        shutil.rmtree(workdir / "sparse" / "parts", ignore_errors=True)   # merged: not needed again
    progress(photos, photos)
    return pycolmap.Reconstruction(str(model))


def _map_at_once(database: Path, image_dir: Path, sparse: Path, photos: int, progress: Progress, use_priors: bool,
                 partition_above: int, partition_photos: int) -> list[pycolmap.Reconstruction]:
    """The incremental mapper on the whole block, or COLMAP's hierarchical one above
    ``partition_above`` photos (a block without GPS)."""
    options = incremental_options(use_priors)
    pycolmap.set_random_seed(RANDOM_SEED)             # COLMAP's PRNG lives on from an earlier run
    if photos > partition_above:
        hierarchical = pycolmap.HierarchicalPipelineOptions()
        hierarchical.incremental_options = options
        hierarchical.num_workers = PARTITIONS_AT_ONCE
        hierarchical.clustering_options.leaf_max_num_images = partition_photos
        hierarchical.clustering_options.image_overlap = max(1, partition_photos // 5)
        progress(0, photos)
        models = pycolmap.hierarchical_mapping(str(database), str(image_dir), str(sparse), hierarchical)
    else:
        registered = iter(range(3, photos + 1))       # the first callback follows the initial pair
        models = pycolmap.incremental_mapping(
            str(database), str(image_dir), str(sparse), options,
            next_image_callback=lambda: progress(min(next(registered, photos), photos), photos))
    return list(models.values())


def _prior_centres(database: Path) -> tuple[list[str], np.ndarray]:
    """Names of the photos with a GPS prior and their prior positions (N, 2), local frame."""
    db = pycolmap.Database.open(str(database))
    try:
        names = {image.image_id: image.name for image in db.read_all_images()}
        priors = [(names[p.corr_data_id.id], p.position[:2]) for p in db.read_all_pose_priors()
                  if p.corr_data_id.id in names and np.all(np.isfinite(p.position))]
    finally:
        db.close()
    return [n for n, _ in priors], np.array([c for _, c in priors]).reshape(-1, 2)


# ---------------------------------------------------------------------------------- partitions


def partitions(centres: np.ndarray, most: int, ring: int = RING) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(core, members)`` index arrays into ``centres`` (N, 2): the cores are compact patches of
    at most ``most`` photos that cover the block once (:func:`aeromap.windows.split`); the
    members are the core and each core photo's ``ring`` nearest neighbours."""
    _, near = cKDTree(centres).query(centres, k=min(ring + 1, len(centres)))
    near = near.reshape(len(centres), -1)
    return [(core, np.unique(near[core])) for core in windows.split(centres, most)]


@dataclass(frozen=True)
class Partition:
    """One partition's mapping: the photos ``names`` of ``database``; models go to ``out``."""

    database: Path
    image_dir: Path
    names: tuple[str, ...]
    out: Path


def map_partition(part: Partition) -> list[Path]:
    """Map one partition with its photos' GPS priors (in a worker; once: a finished partition's
    models are kept). Each model of three photos or more is moved onto the GPS priors
    (:func:`aeromap.windows.align_to_priors`) and written to ``out/<k>``; returns their folders."""
    done = part.out / "done"
    if not done.exists():
        shutil.rmtree(part.out, ignore_errors=True)
        (part.out / "colmap").mkdir(parents=True)
        options = incremental_options(use_priors=True)
        options.image_names = list(part.names)
        pycolmap.set_random_seed(RANDOM_SEED)
        with colmap_quiet():
            models = pycolmap.incremental_mapping(str(part.database), str(part.image_dir), str(part.out / "colmap"),
                                                  options)
        db = pycolmap.Database.open(str(part.database))
        priors = db.read_all_pose_priors()
        db.close()
        kept = sorted((m for m in models.values() if m.num_reg_images() >= 3), key=lambda m: -m.num_reg_images())
        for k, model in enumerate(kept):
            windows.align_to_priors(model, priors)
            (part.out / str(k)).mkdir(parents=True)
            model.write(str(part.out / str(k)))
        shutil.rmtree(part.out / "colmap", ignore_errors=True)
        done.write_text(str(len(kept)))
    return [part.out / str(k) for k in range(int(done.read_text()))]


def _map_partitions(database: Path, image_dir: Path, folder: Path, names: list[str], centres: np.ndarray,
                    most: int, executor, progress: Progress) -> pycolmap.Reconstruction:
    """Map the partitions of the block on ``executor`` and merge their models."""
    cuts = partitions(centres, most)
    tasks = [Partition(database, image_dir, tuple(names[i] for i in members), folder / f"{k:04d}")
             for k, (_, members) in enumerate(cuts)]
    owner = {names[i]: k for k, (core, _) in enumerate(cuts) for i in core}
    mapped, done = [], 0
    progress(0, len(names))
    for k, folders in enumerate(executor.map(map_partition, tasks)):
        mapped.append(folders)
        done += len(cuts[k][0])
        progress(done, len(names))
    executor.rest()                                  # the merge and the adjustment run here
    return merge(database, (pycolmap.Reconstruction(str(f)) for folders in mapped for f in folders),
                 lambda image: owner[image.name])


def merge(database: Path, models: Iterable[pycolmap.Reconstruction],
          owner: Callable[[pycolmap.Image], int]) -> pycolmap.Reconstruction:
    """One model of the block of ``database`` from partition ``models`` in one frame, read one
    at a time (``owner(image)`` is the partition an image belongs to; a model's partition is the
    one most of its photos belong to).

    A photo takes its pose from a model of its own partition, else from the first model that
    registered it. Every model's points are added with their observations; a point that shares
    an observation with points already added is merged with them (COLMAP's mean weighted by
    track length), its other observations added to theirs."""
    merged = _empty_block(database)
    own_pose: dict[int, bool] = {}                   # image id: posed by its own partition
    for model in models:
        ids = model.reg_image_ids()
        part = int(np.argmax(np.bincount([owner(model.image(i)) for i in ids])))
        for image_id in ids:
            own = owner(model.image(image_id)) == part
            if image_id not in own_pose or (own and not own_pose[image_id]):
                frame_id = merged.image(image_id).frame_id
                merged.frame(frame_id).rig_from_world = model.frame(model.image(image_id).frame_id).rig_from_world
                if image_id not in own_pose:
                    merged.register_frame(frame_id)
                own_pose[image_id] = own
        _add_points(merged, model)
    return merged


def _add_points(merged: pycolmap.Reconstruction, model: pycolmap.Reconstruction) -> None:
    """Add ``model``'s points to ``merged`` (see :func:`merge`)."""
    images = {i: merged.image(i) for i in model.reg_image_ids()}
    for point in model.points3D.values():
        free, bound = [], set()
        for element in point.track.elements:
            point2D = images[element.image_id].points2D[element.point2D_idx]
            if point2D.has_point3D():
                bound.add(point2D.point3D_id)
            else:
                free.append(pycolmap.TrackElement(element.image_id, element.point2D_idx))
        if not bound:
            merged.add_point3D(point.xyz, pycolmap.Track(free))
            continue
        target = bound.pop()
        for other in bound:
            target = merged.merge_points3D(target, other)
        for element in free:
            merged.add_observation(target, element)


def _empty_block(database: Path) -> pycolmap.Reconstruction:
    """The database's cameras, rigs, frames and images (with their keypoints), none registered."""
    rec = pycolmap.Reconstruction()
    db = pycolmap.Database.open(str(database))
    try:
        for camera in db.read_all_cameras():
            rec.add_camera(camera)
        for rig in db.read_all_rigs():
            rec.add_rig(rig)
        for frame in db.read_all_frames():
            rec.add_frame(frame)
        for image in db.read_all_images():
            keypoints = db.read_keypoints(image.image_id)[:, :2].astype(np.float64)
            block_image = pycolmap.Image(name=image.name, keypoints=keypoints, camera_id=image.camera_id,
                                         image_id=image.image_id)
            block_image.frame_id = image.frame_id
            rec.add_image(block_image)
    finally:
        db.close()
    return rec
