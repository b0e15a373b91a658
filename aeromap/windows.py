"""The final adjustment of a large block: its poses on a skeleton, then its points window by window.

One bundle adjustment of a whole block holds every observation in one Ceres problem: at 2,000
photos (8.8 M observations) it takes more than 8 GB and, on one thread, more than half an hour.
Here it is done in two steps:

1. **The skeleton** (:func:`adjust_skeleton`): every photo's pose, with its GPS prior, and the
   lens, adjusted on a copy of the block that keeps only the ``per_photo`` longest tracks of each
   photo, with a robust loss. This takes out what is wrong across the whole block (partitions
   merged out of shape, a dome from a lens not yet refined, a drift of scale).
2. **The points** (:func:`adjust_block` does both): the block cut into compact windows of at
   most ``most`` photos (:func:`split`), and every point their photos see adjusted onto the
   skeleton's poses, window by window, with every photo that sees it (poses and lens held).

Windows that also adjust their photos' poses (the neighbours held) were tried: at 2,000 photos
they pulled the block 0.8 m out of the shape the skeleton had given it (0.05 m).

Memory is that of the skeleton's few points or of one window's; time grows with the photo count.

Frames: the reconstruction's local Cartesian frame (the site CRS minus the block's origin,
metres), the frame of the pose priors."""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np
import pycolmap
import pycolmap.cost_functions as costs
from pyceres import LinearSolverType

from aeromap.georef import add_cost


def split(centres: np.ndarray, most: int) -> list[np.ndarray]:
    """Windows of the photos at ``centres`` (N, 2): index arrays of at most ``most`` photos, each
    a compact patch, the block halved at the median across its longer side until small enough."""
    parts, windows = [np.arange(len(centres))], []
    while parts:
        part = parts.pop()
        if len(part) <= most:
            windows.append(part)
            continue
        xy = centres[part]
        across = int(np.argmax(np.ptp(xy, axis=0)))
        ordered = part[np.argsort(xy[:, across], kind="stable")]
        parts += [ordered[len(ordered) // 2:], ordered[:len(ordered) // 2]]
    return windows


def align_to_priors(rec: pycolmap.Reconstruction, priors: list[pycolmap.PosePrior]) -> None:
    """Move the block by the similarity that best puts its photos' centres on their GPS priors
    (RANSAC at about three sigma of the priors, as COLMAP's pose-prior adjustment does)."""
    pairs = [(rec.image(p.corr_data_id.id).projection_center(), p.position) for p in priors
             if rec.exists_image(p.corr_data_id.id) and rec.image(p.corr_data_id.id).has_pose]
    if len(pairs) < 3:
        return
    sigma = np.sqrt(np.median([np.trace(p.position_covariance) / 3 for p in priors]))
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = float(np.sqrt(7.815) * sigma)           # chi-square, 3 dof, 95 %
    src, tgt = (np.array(column) for column in zip(*pairs))
    found = pycolmap.estimate_sim3d_robust(src, tgt, ransac)
    if found is not None:
        rec.transform(found["tgt_from_src"])


def adjust_skeleton(rec: pycolmap.Reconstruction, priors: list[pycolmap.PosePrior],
                    options: pycolmap.BundleAdjustmentOptions, per_photo: int) -> None:
    """Adjust every photo's pose and the lens of ``rec`` on its ``per_photo`` longest tracks per
    photo (a thinned copy); the points stay as they are, for the windows to refine."""
    lengths = {point3D_id: point.track.length() for point3D_id, point in rec.points3D.items()}
    keep: set[int] = set()
    for image_id in rec.reg_image_ids():
        keep.update(sorted(_points_seen(rec.image(image_id)), key=lambda i: (-lengths[i], i))[:per_photo])
    skeleton = pycolmap.Reconstruction(rec)
    for point3D_id in [i for i in skeleton.point3D_ids() if i not in keep]:
        skeleton.delete_point3D(point3D_id)
    robust = copy.deepcopy(options)
    robust.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY   # the block's tracks are not
    robust.ceres.loss_function_scale = 1.0                                # filtered yet: see adjust_block
    robust.ceres.auto_select_solver_type = False   # COLMAP's choice above 1,000 photos, iterative, is far slower
    robust.ceres.solver_options.linear_solver_type = LinearSolverType.SPARSE_SCHUR
    _adjust_window(skeleton, sorted(skeleton.reg_image_ids()), _by_image(priors), robust,
                   hold_lens=False, fix_gauge=not priors)
    for frame_id, frame in skeleton.frames.items():
        if frame.has_pose:
            rec.frame(frame_id).rig_from_world = frame.rig_from_world
    for camera_id, camera in skeleton.cameras.items():
        rec.camera(camera_id).params = camera.params


def adjust_block(rec: pycolmap.Reconstruction, priors: list[pycolmap.PosePrior],
                 options: pycolmap.BundleAdjustmentOptions, most: int, per_photo: int, max_error_px: float,
                 progress: Callable[[int, int], None] = lambda done, total: None) -> int:
    """The skeleton of ``per_photo`` tracks per photo (with a robust loss), then
    every point adjusted onto its poses in windows of at most ``most`` photos (poses and lens
    held), then the observations farther than ``max_error_px`` from their points dropped (see
    the module's note). ``progress(done, total)`` after the skeleton and after each window.
    Returns the number of windows.

    The skeleton and the points come before the filter: a block merged from partitions can be
    metres out of shape, and a filter then drops good observations (half of them at 2,000
    photos, leaving the block 1.2 m out of shape; this order gives 0.08 m)."""
    ids = np.array(sorted(rec.reg_image_ids()))
    windows = split(np.array([rec.image(i).projection_center()[:2] for i in ids]), most)
    adjust_skeleton(rec, priors, options, per_photo)
    progress(1, 1 + len(windows))
    for n, window in enumerate(windows):
        _adjust_window(rec, [int(i) for i in ids[window]], {}, options, hold_lens=True, hold_poses=True)
        progress(2 + n, 1 + len(windows))
    pycolmap.ObservationManager(rec).filter_all_points3D(max_error_px, 1.0)
    return len(windows)


def _by_image(priors: list[pycolmap.PosePrior]) -> dict[int, pycolmap.PosePrior]:
    return {p.corr_data_id.id: p for p in priors}


def _adjust_window(rec: pycolmap.Reconstruction, image_ids: list[int], priors: dict[int, pycolmap.PosePrior],
                   options: pycolmap.BundleAdjustmentOptions, hold_lens: bool, hold_poses: bool = False,
                   fix_gauge: bool = False) -> None:
    """Adjust the photos ``image_ids`` (their poses unless ``hold_poses``, each with its prior in
    ``priors``), every point they see, and the lens unless ``hold_lens``; ``fix_gauge`` holds
    three points (a block that nothing else places)."""
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in image_ids:
        config.add_image(image_id)
        if hold_poses:
            config.set_constant_rig_from_world_pose(rec.image(image_id).frame_id)
        for point3D_id in _points_seen(rec.image(image_id)):
            config.add_variable_point(point3D_id)   # with its other photos' observations, poses held
    if hold_lens:
        for camera_id in {rec.image(i).camera_id for i in image_ids}:
            config.set_constant_cam_intrinsics(camera_id)
    if fix_gauge:
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, config, rec)
    for image_id in image_ids:
        if image_id in priors:
            prior = priors[image_id]
            pose = rec.frame(rec.image(image_id).frame_id).rig_from_world.params
            add_cost(adjuster.problem, costs.AbsolutePosePositionPriorCost(prior.position_covariance, prior.position),
                     None, [pose])
    adjuster.solve()


def _points_seen(image: pycolmap.Image) -> set[int]:
    return {p.point3D_id for p in image.get_observation_points2D()}
