"""Terrain and reconstructions judged against the photos' own tags.

A DEM or DSM must lie under the photos, its heights agreeing with theirs (:func:`check_dem`).
A reconstruction with too few tie points, or whose scale or positions the GPS/IMU tags
contradict, is not used: every photo is placed by its tags, as in quick mode (:func:`distrust`).
A block that broke into pieces keeps its largest piece; the photos of the lost pieces (whose
ground no registered photo sees) are placed by their tags, the others stay out
(:func:`lost_pieces`).
"""

from __future__ import annotations

import logging

import numpy as np

from aeromap.errors import InputError
from aeromap.frame import Frame, footprint
from aeromap.geodesy import crs_name
from aeromap.terrain import Terrain

log = logging.getLogger(__name__)

#: Fewer tie points than this per registered photo: the adjustment rests on too little.
MIN_POINTS_PER_PHOTO = 50
#: Metres per foot: DEMs of the US and UK are often in (international) feet.
FOOT = 0.3048


def heights_agree(camera_z: float, ground_z: float, takeoff: float) -> bool:
    """Whether the cameras' height above a ground (m) matches their height above the take-off
    point (the relative altitude) within 15 m or 60 %: the terrain's own rise and fall, not a
    DEM in feet, on another vertical datum (tens of metres), or a block at the wrong scale."""
    flying = camera_z - takeoff
    return abs((camera_z - ground_z) - flying) <= max(15.0, 0.6 * flying)


def distrust(adjusted: list[Frame], tagged: dict[str, Frame], xyz: np.ndarray, sigma: tuple[float, float],
             takeoff: float | None) -> str | None:
    """Why the adjusted block cannot be trusted, or None.

    ``tagged``: each photo's frame from its tags, by name; ``xyz``: the sparse points (3, N);
    ``sigma``: the tags' accuracy (m, 1σ) horizontally and vertically; ``takeoff``: the take-off
    height, if known. A block turned against the GPS positions shows as cameras far from them;
    attitude tags that disagree with a block the positions hold are the tags' fault (a compass
    error), not the block's."""
    sigma_h, sigma_v = sigma
    n, points = len(adjusted), xyz.shape[1]
    if n < 3:
        return f"only {n} photos could be registered"
    if points < MIN_POINTS_PER_PHOTO * n:
        return f"too few tie points ({points} for {n} photos)"
    adj = np.array([f.pose.C for f in adjusted])
    tag = np.array([tagged[f.name].pose.C for f in adjusted])
    camera_z, ground_z = float(np.median(adj[:, 2])), float(np.median(xyz[2]))
    if takeoff is not None and not heights_agree(camera_z, ground_z, takeoff):
        return (f"its scale is {(camera_z - ground_z) / (camera_z - takeoff):.2f} × what the tags give: "
                f"its ground lies {camera_z - ground_z:.0f} m below the cameras, the relative altitude says "
                f"{camera_z - takeoff:.0f} m")
    off = float(np.sqrt(np.mean(np.sum((adj - tag)[:, :2] ** 2, axis=1))))
    if off > max(3 * np.sqrt(2) * sigma_h, 5.0):
        return f"its cameras lie {off:.1f} m (RMS) from their GPS positions"
    up = float(np.sqrt(np.mean((adj - tag)[:, 2] ** 2)))
    if up > max(3 * sigma_v, 5.0):
        return f"its cameras lie {up:.1f} m (RMS) above or below their tagged heights"
    return None


def check_dem(dem: Terrain, frames: list[Frame], takeoff: float | None, path) -> None:
    """Refuse a DEM that does not lie under the photos, or whose heights disagree with theirs
    (:func:`heights_agree`; without a take-off height, only a DEM above the cameras), telling a
    DEM in feet from one on another vertical datum."""
    cams = np.array([f.pose.C for f in frames])
    ground = dem.heights_at(cams[:, 0], cams[:, 1])
    under = np.isfinite(ground)
    if not under.any():
        left, bottom, right, top = dem.grid.bounds
        e, n = np.median(cams[:, :2], axis=0)
        away = np.hypot(max(left - e, 0, e - right), max(bottom - n, 0, n - top))
        raise InputError(f"{path}: does not cover the photos: its extent in {crs_name(dem.grid.crs)} lies "
                         f"{away / 1000:.1f} km from them (is its CRS right?)")
    if under.sum() < len(frames):
        log.warning("%s: %d of %d photos are not over the DEM; only the ground it covers is mapped", path,
                    len(frames) - under.sum(), len(frames))
    camera_z, dem_z = float(np.median(cams[under, 2])), float(np.median(ground[under]))
    if takeoff is None:
        if camera_z > dem_z:
            return
        hint = f"the DEM (median {dem_z:.1f} m) lies above the cameras (median {camera_z:.1f} m)"
    else:
        if heights_agree(camera_z, dem_z, takeoff):
            return
        hint = (f"its heights under the photos (median {dem_z:.1f} m) are {dem_z - takeoff:+.1f} m from the photos' "
                f"take-off height ({takeoff:.1f} m, GPS altitude − relative altitude)")
    if camera_z > FOOT * dem_z and (takeoff is None or heights_agree(camera_z, FOOT * dem_z, takeoff)):
        raise InputError(f"{path}: {hint}: its heights look like feet (× {FOOT} they agree): convert them to metres")
    raise InputError(f"{path}: {hint}: on another vertical datum (ellipsoid against geoid) or wrong? "
                     "Shift it to the photos' datum, or, if the DEM is right and the photos' GPS altitudes are not, "
                     "give the take-off point's height on it with --takeoff-height")


def lost_pieces(unregistered: list[Frame], registered: list[Frame], ground: float) -> list[Frame]:
    """The unregistered photos whose footprint centre (on a level ground at ``ground``) no
    registered photo's footprint holds: a piece of the block that was lost, not a photo whose
    ground its neighbours already show."""
    boxes = np.array([footprint(f, ground, ground) for f in registered]).reshape(-1, 4)
    lost = []
    for frame in unregistered:
        w, s, e, n = footprint(frame, ground, ground)
        x, y = (w + e) / 2, (s + n) / 2
        inside = (boxes[:, 0] <= x) & (x <= boxes[:, 2]) & (boxes[:, 1] <= y) & (y <= boxes[:, 3])
        if not inside.any():
            lost.append(frame)
    return lost
