"""Camera poses from the photos' GPS/IMU tags, or from a ``cameras.json``, as ortho frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pyproj import CRS

from aeromap.camera import Pose, load_cameras
from aeromap.errors import InputError
from aeromap.frame import Frame
from aeromap.geodesy import grid_convergence, lla_to_world, ypr_to_R_wc
from aeromap.opensfm import is_reconstruction, read_reconstruction
from aeromap.photos import Photo, Rejected


def takeoff_height(photos: list[Photo]) -> float | None:
    """Median of GPS altitude minus relative altitude: the take-off point's height."""
    values = [p.alt - p.relative_alt for p in photos if p.alt is not None and p.relative_alt is not None]
    return float(np.median(values)) if values else None


def _headings(photos: list[Photo], xyz: np.ndarray) -> np.ndarray:
    """Direction of travel (degrees from grid north) at each photo, in capture order: by time, or
    by file name (the order given) when a photo's time is unknown."""
    timed = all(p.time is not None for p in photos)
    order = np.argsort([p.time.timestamp() for p in photos], kind="stable") if timed else np.arange(len(photos))
    headings = np.zeros(len(photos))
    for rank, i in enumerate(order):
        a, b = order[max(rank - 1, 0)], order[min(rank + 1, len(order) - 1)]
        de, dn = xyz[0, b] - xyz[0, a], xyz[1, b] - xyz[1, a]
        headings[i] = np.degrees(np.arctan2(de, dn)) if a != b else 0.0
    return headings


def poses_from_tags(photos: list[Photo], crs: CRS, takeoff: float | None) -> list[Pose]:
    """Camera poses from GPS and attitude tags (docs/coordinates.md).

    Heights come from take-off height + barometric relative altitude where both are known (they
    are steadier than GPS altitude), else from GPS altitude. Without a gimbal attitude, the
    camera looks straight down with its top in the direction of travel.
    """
    alts = [takeoff + p.relative_alt if takeoff is not None and p.relative_alt is not None else p.alt
            for p in photos]
    xyz = lla_to_world(crs, [p.lat for p in photos], [p.lon for p in photos], alts)
    headings = _headings(photos, xyz)
    poses = []
    for i, p in enumerate(photos):
        if p.gimbal is not None:
            yaw, pitch, roll, gamma = p.gimbal.yaw, p.gimbal.pitch, p.gimbal.roll, grid_convergence(crs, p.lat, p.lon)
        else:
            yaw, pitch, roll, gamma = headings[i], -90.0, 0.0, 0.0
        poses.append(Pose(xyz[:, i], ypr_to_R_wc(yaw, pitch, roll, gamma)))
    return poses


def frames_from_tags(photos: list[Photo], crs: CRS, takeoff: float | None,
                     rejected: list[Rejected]) -> list[Frame]:
    """Frames for the photos whose camera can be built; the others go to ``rejected``."""
    usable, cameras = [], []
    for p in photos:
        try:
            cameras.append(p.camera())
            usable.append(p)
        except InputError as exc:
            rejected.append(Rejected(p.name, str(exc)))
    poses = poses_from_tags(usable, crs, takeoff) if usable else []
    return [Frame(p.name, p.path, cam, pose, f"{p.make} {p.model}".strip())
            for p, cam, pose in zip(usable, cameras, poses)]


def frames_from_file(photos: list[Photo], path: Path, rejected: list[Rejected]) -> tuple[CRS, list[Frame]]:
    """Frames with the cameras and poses of a ``cameras.json`` or of an OpenSfM/ODM
    ``reconstruction.json`` (shots named with or without the extension); photos not in it are
    rejected."""
    crs_text, known = read_reconstruction(path) if is_reconstruction(path) else load_cameras(path)
    frames = []
    for p in photos:
        key = p.name if p.name in known else Path(p.name).stem
        if key not in known:
            rejected.append(Rejected(p.name, f"not in {path.name}"))
            continue
        camera, pose = known[key]
        frames.append(Frame(p.name, p.path, camera, pose))
    return CRS.from_user_input(crs_text), frames
