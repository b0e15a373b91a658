"""Ground control in the bundle adjustment, and check points measured against it.

Each ground control point (GCP) is a point of the block: its clicks are reprojection terms tying it
to the photos that see it, and its surveyed position is a prior with the survey's accuracy, in the
same Ceres problem as the tie points and the photos' GPS (pycolmap's cost functions, pyceres).
Check points stay out of the adjustment; each is triangulated afterwards from its clicks with the
final cameras and compared with its surveyed position.

Before the adjustment the clicks are checked: clicks that fit only after a uniform scale (pixels
clicked on downscaled photos) are rescaled and the user told; a click far from where its
point's other clicks put it (a mis-click, a wrong photo name) is dropped and named. The block is
then moved onto the GCPs by a similarity (the only placement photos without GPS have), and the
photos' GPS, if any, enters with a common offset estimated against the GCPs (a consumer drone's
GPS is metres off as a whole, and a national grid's heights are not the GPS's).

Frames: the adjustment's local frame is the site CRS minus ``origin`` (metres); clicks are in
COLMAP pixels (from the photo's top-left corner), as ``gcp_list.txt`` writes them.
"""

from __future__ import annotations

import ctypes
import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
import pyceres
import pycolmap
import pycolmap.cost_functions as costs

from aeromap.errors import InputError

log = logging.getLogger(__name__)

#: The spread of a click about its point, pixels (1 sigma): what a careful user achieves.
CLICK_SIGMA_PX = 1.0

#: A click farther than this from its point (pixels) is a mis-click, however tight the others are.
MISCLICK_PX = 6.0

#: Uniform scales of the clicks tried: photos downscaled by 2 or 4 in a GCP editor, or upscaled.
PIXEL_SCALES = (1.0, 2.0, 4.0, 0.5, 0.25)


@dataclass
class Mark:
    """A control point in the adjustment: surveyed ``xyz`` (3,) in the local frame, its
    ``clicks`` as ``(image id, COLMAP pixel xy (2,))``, and the clicks dropped with the reason."""

    name: str
    role: str                 # "gcp": constrains the block; "check": measured only
    xyz: np.ndarray
    clicks: list[tuple[int, np.ndarray]]
    dropped: list[dict] = field(default_factory=list)


# ------------------------------------------------------------------------------ triangulation


def _cam_from_world(rec: pycolmap.Reconstruction, image_id: int) -> np.ndarray:
    return rec.images[image_id].cam_from_world().matrix()


def triangulate(rec: pycolmap.Reconstruction, clicks: list[tuple[int, np.ndarray]],
                scale: float = 1.0) -> np.ndarray | None:
    """The point (3,) whose rays through ``clicks`` (times ``scale``) meet best, or None."""
    if len(clicks) < 2:
        return None
    poses = [_cam_from_world(rec, i) for i, _ in clicks]
    rays = np.array([[*rec.cameras[rec.images[i].camera_id].cam_from_img(xy[None] * scale)[0], 1.0]
                     for i, xy in clicks])
    point = pycolmap.triangulate_multi_view_point(poses, rays / np.linalg.norm(rays, axis=1, keepdims=True))
    return None if point is None else np.asarray(point, float).ravel()


def click_errors(rec: pycolmap.Reconstruction, xyz: np.ndarray, clicks: list[tuple[int, np.ndarray]],
                 scale: float = 1.0) -> np.ndarray:
    """Pixel distances (M,) of the clicks from the projections of ``xyz`` (3,) (inf behind a camera)."""
    errors = []
    for image_id, xy in clicks:
        local = _cam_from_world(rec, image_id) @ np.append(xyz, 1.0)
        if local[2] <= 0:
            errors.append(np.inf)
            continue
        projected = rec.cameras[rec.images[image_id].camera_id].img_from_cam(local[None])[0]
        errors.append(float(np.hypot(*(projected - xy * scale))))
    return np.array(errors)


# ---------------------------------------------------------------------------------- the clicks


def pixel_scale(rec: pycolmap.Reconstruction, marks: list[Mark]) -> float:
    """The uniform scale of :data:`PIXEL_SCALES` under which the clicks of each point meet best
    (median click error over the points seen twice or more); 1 unless another is 3 × better."""
    def median_error(scale: float) -> float:
        errors = []
        for mark in marks:
            xyz = triangulate(rec, mark.clicks, scale)
            if xyz is not None:
                errors.append(np.median(click_errors(rec, xyz, mark.clicks, scale)))
        return float(np.median(errors)) if errors else np.inf

    fits = {scale: median_error(scale) for scale in PIXEL_SCALES}
    best = min(fits, key=fits.get)
    return best if fits[best] * 3 < fits[1.0] else 1.0


def drop_misclicks(rec: pycolmap.Reconstruction, mark: Mark, names: dict[int, str]) -> None:
    """Drop the worst click of ``mark`` while it lies beyond :data:`MISCLICK_PX` from where the
    others put the point; with two clicks left that disagree, both go (which one is wrong is
    unknown)."""
    while len(mark.clicks) >= 2:
        xyz = triangulate(rec, mark.clicks)
        errors = click_errors(rec, xyz, mark.clicks) if xyz is not None else np.full(len(mark.clicks), np.inf)
        worst = int(np.argmax(errors))
        if errors[worst] <= MISCLICK_PX:
            return
        if len(mark.clicks) == 2:
            for (image_id, _), error in zip(mark.clicks, errors):
                mark.dropped.append({"image": names[image_id], "error_px": round(float(error), 1),
                                     "reason": "its only other click disagrees: which one is wrong is unknown"})
            mark.clicks = []
            return
        image_id, _ = mark.clicks.pop(worst)
        mark.dropped.append({"image": names[image_id], "error_px": round(float(errors[worst]), 1),
                             "reason": "far from where the point's other clicks put it (a mis-click or the "
                                       "wrong photo)"})


# ---------------------------------------------------------------------------------- placement


def align_block(rec: pycolmap.Reconstruction, gcps: list[Mark]) -> None:
    """Move the whole block by the similarity that puts the GCPs' triangulated positions onto
    their surveyed ones (three or more GCPs; the adjustment does the rest)."""
    seen = [(m, xyz) for m in gcps if (xyz := triangulate(rec, m.clicks)) is not None]
    if len(seen) >= 3:
        sim = pycolmap.estimate_sim3d(np.array([xyz for _, xyz in seen]), np.array([m.xyz for m, _ in seen]))
        if sim is not None:
            rec.transform(sim)


#: After the adjustment, a GCP measured farther than this from its surveyed position (m), and
#: five times farther than the others' median, is taken for a wrong coordinate (a typo, another
#: point's) and left out: a block held by tie points cannot bend that far to meet it.
MISPLACED_GCP_M = 1.0


def misplaced(rec: pycolmap.Reconstruction, gcps: list[Mark]) -> tuple[Mark, float] | None:
    """The GCP (and its metres off) that the adjusted block puts farthest from its surveyed
    position, if it is off as :data:`MISPLACED_GCP_M` says; None with three GCPs or fewer."""
    if len(gcps) <= 3:
        return None
    off = [float(np.linalg.norm(row["residual"])) if (row := measure(rec, m))["residual"] is not None else 0.0
           for m in gcps]
    worst = int(np.argmax(off))
    others = np.median([d for k, d in enumerate(off) if k != worst])
    return (gcps[worst], off[worst]) if off[worst] > max(MISPLACED_GCP_M, 5 * others) else None


def _centre(rec: pycolmap.Reconstruction, image_id: int) -> np.ndarray:
    return np.asarray(rec.images[image_id].projection_center(), float)


def gps_offset(rec: pycolmap.Reconstruction, gps: dict[int, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Median (3,) of the registered cameras' centres minus their GPS positions (local frame)."""
    diffs = [_centre(rec, i) - position for i, (position, _) in gps.items() if rec.exists_image(i)
             and rec.images[i].has_pose]
    return np.median(diffs, axis=0) if diffs else np.zeros(3)


# -------------------------------------------------------------------------------- adjustment

_IDENTITY_SIM3 = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)   # quaternion xyzw, translation, scale


def adjustment_options(refine_focal: bool) -> pycolmap.BundleAdjustmentOptions:
    """The final adjustments' options: each camera's distortion (and, if asked, its focal length)
    refined, quietly, on one Ceres thread: Ceres sums its threads' residuals in the order they
    finish, so one thread makes the same photos give the same poses to the last bit (and the
    same map, pixel for pixel)."""
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = refine_focal
    options.refine_extra_params = True
    options.print_summary = False
    options.ceres.solver_options.num_threads = 1
    return options


def every_photo(rec: pycolmap.Reconstruction) -> pycolmap.BundleAdjustmentConfig:
    """An adjustment of every registered photo."""
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    return config


def adjust_with_control(rec: pycolmap.Reconstruction, gps: dict[int, tuple[np.ndarray, np.ndarray]],
                        gcps: list[Mark], sigma_h: float, sigma_v: float, max_error_px: float,
                        refine_focal: bool = False) -> dict:
    """Bundle adjustment of the tie points, the GCPs (clicks and surveyed priors) and the GPS
    ``{image id: (position (3,), covariance (3, 3))}`` shifted by their common offset, in rounds
    that drop tie-point observations beyond ``2 × max_error_px`` and then ``max_error_px``.
    Returns the figures: observations kept and dropped, the GPS offset."""
    options = adjustment_options(refine_focal)
    before = rec.compute_num_observations()
    offset = gps_offset(rec, gps)
    for threshold in (2 * max_error_px, max_error_px, max_error_px):
        pycolmap.ObservationManager(rec).filter_all_points3D(threshold, 1.0)
        config = every_photo(rec)
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.UNSPECIFIED)   # the GCPs and GPS fix it
        adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, config, rec)
        keep = _add_control(adjuster.problem, rec, gps, offset, gcps, sigma_h, sigma_v)
        adjuster.solve()
        del keep
        offset = gps_offset(rec, gps)
    return {"observations": rec.compute_num_observations(),
            "observations_dropped": before - rec.compute_num_observations(),
            "gps_offset_m": [round(float(v), 3) for v in offset] if gps else None}


def _add_control(problem: pyceres.Problem, rec: pycolmap.Reconstruction,
                 gps: dict[int, tuple[np.ndarray, np.ndarray]], offset: np.ndarray, gcps: list[Mark],
                 sigma_h: float, sigma_v: float) -> list[np.ndarray]:
    """Add the GPS priors and the GCPs' terms to the adjuster's problem; returns the parameter
    arrays it refers to, which must outlive the solve (Ceres holds bare pointers)."""
    loss = _handed_over(pyceres.CauchyLoss(3.0))              # on whitened residuals: 3 sigma
    identity = np.array(_IDENTITY_SIM3)
    arrays: list = [identity]
    for image_id, (position, covariance) in gps.items():
        if rec.exists_image(image_id) and rec.images[image_id].has_pose:
            pose = rec.frame(rec.images[image_id].frame_id).rig_from_world.params
            add_cost(problem, costs.AbsolutePosePositionPriorCost(covariance, position + offset), loss, [pose])
    survey = np.diag([sigma_h, sigma_h, sigma_v]) ** 2
    for mark in gcps:
        xyz = triangulate(rec, mark.clicks)
        if xyz is None:
            continue
        arrays.append(xyz)
        for image_id, xy in mark.clicks:
            image = rec.images[image_id]
            add_cost(problem, costs.ReprojErrorCost(rec.cameras[image.camera_id].model, np.eye(2) * CLICK_SIGMA_PX ** 2, xy),
                 None, [xyz, rec.frame(image.frame_id).rig_from_world.params, rec.cameras[image.camera_id].params])
        add_cost(problem, costs.Point3DAlignmentCost(survey, mark.xyz, use_log_scale=False), None, [xyz, identity])
    if len(arrays) > 1:
        problem.set_parameter_block_constant(identity)
    return arrays


def _handed_over(thing):
    """``thing`` (a cost or loss function made in Python) handed over to a Ceres problem that
    pycolmap built: that problem deletes what it is given (Ceres's default ownership), so the
    Python reference is never released and Ceres alone frees it."""
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(thing))
    return thing


def add_cost(problem: pyceres.Problem, cost, loss, parameters: list[np.ndarray]) -> None:
    problem.add_residual_block(_handed_over(cost), loss, parameters)


# -------------------------------------------------------------------------------- measuring


def measure(rec: pycolmap.Reconstruction, mark: Mark) -> dict:
    """The point triangulated from its clicks with the adjusted cameras against its surveyed
    position: ``{name, role, measured, residual, observations, dropped}`` (local frame)."""
    xyz = triangulate(rec, mark.clicks)
    row = {"name": mark.name, "role": mark.role, "observations": len(mark.clicks), "dropped": mark.dropped}
    if xyz is None:
        return {**row, "measured": None, "residual": None}
    return {**row, "measured": xyz, "residual": xyz - mark.xyz,
            "click_rms_px": round(float(np.sqrt(np.mean(click_errors(rec, xyz, mark.clicks) ** 2))), 3)}


def rmse(rows: list[dict]) -> dict:
    """RMSE (m) of the residuals of ``rows`` per axis and horizontally, and their count."""
    residuals = np.array([r["residual"] for r in rows if r["residual"] is not None]).reshape(-1, 3)
    if not len(residuals):
        return {"count": 0}
    x, y, z = np.sqrt(np.mean(residuals ** 2, axis=0))
    return {"x": round(float(x), 4), "y": round(float(y), 4), "z": round(float(z), 4),
            "horizontal": round(float(np.hypot(x, y)), 4), "count": len(residuals)}


# ------------------------------------------------------------------------------- the whole job


@dataclass(frozen=True)
class Control:
    """Ground control for :func:`georeference`: ``points`` as ``(name, xyz (3,) in the site CRS,
    [(photo name, xy (2,) as clicked)])``; ``checkpoints`` the names measured only, or ``"all"``
    for every point left out in turn; the survey's accuracy (m, 1 sigma)."""

    points: list[tuple[str, np.ndarray, list[tuple[str, np.ndarray]]]]
    checkpoints: frozenset[str] | str = frozenset()
    sigma_h: float = 0.02
    sigma_v: float = 0.05
    messages: tuple[str, ...] = ()


def georeference(rec: pycolmap.Reconstruction, control: Control, origin: np.ndarray,
                 gps: dict[int, tuple[np.ndarray, np.ndarray]], max_error_px: float,
                 refine_focal: bool = False) -> tuple[dict, dict]:
    """Check the clicks, place the block on the GCPs and adjust it with them (module docstring);
    returns the adjustment's figures and the ``control`` report (site CRS)."""
    names = {image.image_id: image.name for image in rec.images.values() if image.has_pose}
    ids = {name: image_id for image_id, name in names.items()}
    leave_each_out = control.checkpoints == "all"
    marks = [Mark(name, "check" if name in control.checkpoints else "gcp", xyz - origin,
                  [(ids[image], np.asarray(xy, float)) for image, xy in clicks if image in ids])
             for name, xyz, clicks in control.points]
    messages = list(control.messages)
    scale = pixel_scale(rec, marks)
    if scale != 1.0:
        messages.append(f"the clicks fit the photos only once multiplied by {scale:g}: they were made on photos "
                        f"{'reduced' if scale > 1 else 'enlarged'} {max(scale, 1 / scale):g} times; multiplied")
        for mark in marks:
            mark.clicks = [(image_id, xy * scale) for image_id, xy in mark.clicks]
    for mark in marks:
        drop_misclicks(rec, mark, names)
        messages += [f"{mark.name}: click on {d['image']} dropped, {d['error_px']:g} px off: {d['reason']}"
                     for d in mark.dropped]
        if len(mark.clicks) < 2:
            messages.append(f"{mark.name}: seen in {len(mark.clicks)} registered photo(s), needs 2: not used")
    gcps = [m for m in marks if m.role == "gcp" and len(m.clicks) >= 2]
    if len(gcps) < 3 and not gps:
        raise InputError(f"photos without GPS need at least 3 ground control points each clicked in 2 photos; "
                         f"{len(gcps)} are")
    align_block(rec, gcps)
    start = pycolmap.Reconstruction(rec) if leave_each_out else None
    figures = adjust_with_control(rec, gps, gcps, control.sigma_h, control.sigma_v, max_error_px, refine_focal)
    while (wrong := misplaced(rec, gcps)) is not None:
        mark, metres = wrong
        messages.append(f"{mark.name}: its surveyed position is {metres:.2f} m from where the block puts it (a wrong "
                        "coordinate?): not used, measured only")
        mark.role = "rejected"
        gcps = [m for m in gcps if m is not mark]
        figures = adjust_with_control(rec, gps, gcps, control.sigma_h, control.sigma_v, max_error_px, refine_focal)
    rows = [measure(rec, m) for m in marks]
    if leave_each_out:
        rows = [_left_out(start, gps, gcps, m, control, max_error_px, refine_focal) for m in marks]
    points = [_in_site_crs(row, mark, origin) for row, mark in zip(rows, marks)]
    report = {"pixel_scale": scale, "messages": messages, "points": points,
              "rmse_m": {role: rmse([p for p in points if p["role"] == role]) for role in ("gcp", "check")
                         if any(p["role"] == role for p in points)}}
    for message in messages:
        log.warning("ground control: %s", message)
    return figures, report


def _left_out(start: pycolmap.Reconstruction, gps, gcps: list[Mark], mark: Mark, control: Control,
              max_error_px: float, refine_focal: bool) -> dict:
    """``mark`` measured as a check point in a block adjusted on the other GCPs (a GCP left out
    for its coordinates stays ``rejected``)."""
    rec = pycolmap.Reconstruction(start)
    adjust_with_control(rec, gps, [m for m in gcps if m is not mark], control.sigma_h, control.sigma_v,
                        max_error_px, refine_focal)
    return {**measure(rec, mark), "role": "rejected" if mark.role == "rejected" else "check"}


def _in_site_crs(row: dict, mark: Mark, origin: np.ndarray) -> dict:
    def listed(v):
        return None if v is None else [round(float(x), 4) for x in v]
    measured = None if row["measured"] is None else row["measured"] + origin
    return {**row, "surveyed": listed(mark.xyz + origin), "measured": listed(measured),
            "residual": listed(row["residual"])}


# ------------------------------------------------------------------------- nothing to place it on


def level_block(rec: pycolmap.Reconstruction, flight_height: float | None) -> float | None:
    """Level a block that nothing places (no GPS, no control): the plane of its sparse points
    becomes z = 0 with the cameras above it, centred on the origin; scaled so that the cameras'
    median height above it is ``flight_height`` when given. Returns the height used."""
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    centre = np.median(xyz, axis=0)
    normal = np.linalg.svd(xyz - centre, full_matrices=False)[2][2]
    centres = np.array([_centre(rec, i) for i in rec.reg_image_ids()])
    if np.median((centres - centre) @ normal) < 0:
        normal = -normal
    axis = np.cross(normal, [0.0, 0.0, 1.0])                  # turns the normal up
    norm = np.linalg.norm(axis)
    R = cv2.Rodrigues(axis / norm * np.arctan2(norm, normal[2]))[0] if norm > 1e-12 else np.eye(3)
    height = float(np.median((centres - centre) @ normal))
    scale = flight_height / height if flight_height else 1.0
    rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), -scale * R @ centre))
    return flight_height

