"""Cameras and poses from an OpenSfM ``reconstruction.json`` (what OpenDroneMap leaves in
``opensfm/``), in the site's UTM CRS, so that ``aeromap map --cameras`` can reuse ODM's solve.

OpenSfM keeps shots in a topocentric frame (x east, y north, z up) about ``reference_lla``:
a world point X is ``R(rotation) X + translation`` in the camera frame (x right, y down, z
forward, as OpenCV). Normalised image coordinates have the image centre at 0 and are scaled by
the image's longer side.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from pyproj import Transformer

from aeromap.camera import Camera, Pose
from aeromap.errors import InputError
from aeromap.geodesy import crs_name, utm_crs


def is_reconstruction(path: Path) -> bool:
    """Whether ``path`` holds an OpenSfM reconstruction (a JSON list of reconstructions)."""
    try:
        with open(path) as fh:
            return fh.read(64).lstrip().startswith("[")
    except OSError:
        return False


def _camera(data: dict) -> Camera:
    """A Brown (or distortion-free perspective) OpenSfM camera in pixels."""
    if data.get("projection_type") not in ("brown", "perspective"):
        raise InputError(f"OpenSfM camera model {data.get('projection_type')!r} is not supported "
                         "(brown and perspective are)")
    w, h = int(data["width"]), int(data["height"])
    size = max(w, h)
    fx = data.get("focal_x", data.get("focal"))
    fy = data.get("focal_y", fx)
    return Camera(w, h, fx * size, fy * size, data.get("c_x", 0.0) * size + (w - 1) / 2,
                  data.get("c_y", 0.0) * size + (h - 1) / 2, data.get("k1", 0.0), data.get("k2", 0.0),
                  data.get("p1", 0.0), data.get("p2", 0.0), data.get("k3", 0.0))


def _enu_to_site(to_site: Transformer, at: np.ndarray, site: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) from the topocentric axes at ``at`` to the site CRS's axes there
    (``site``: ``at`` in the site CRS): the grid convergence, the map's scale factor removed."""
    axes = np.array(to_site.transform(*(at[:, None] + np.eye(3)))) - site[:, None]
    u, _, vt = np.linalg.svd(axes)
    return u @ vt


def read_reconstruction(path: str | Path) -> tuple[str, dict[str, tuple[Camera, Pose]]]:
    """The first (largest) reconstruction of an OpenSfM ``reconstruction.json``: the UTM CRS
    (as ``EPSG:…``) and ``{shot name: (camera, pose)}`` with poses in that CRS (heights as
    OpenSfM's, above its reference altitude).

    UTM shrinks or stretches horizontal distances by its scale factor (1 ± 0.0004 within a
    zone) and not heights, so a shot re-projects a point a few metres away within
    ``f · |1 − k| · offset / depth`` pixels of where OpenSfM does: ≈ 0.3 px at most for a
    point 30 m aside at 70 m."""
    try:
        rec = json.loads(Path(path).read_text())[0]
        ref = rec["reference_lla"]
        lat, lon, alt = float(ref["latitude"]), float(ref["longitude"]), float(ref.get("altitude", 0.0))
        cameras = {key: _camera(value) for key, value in rec["cameras"].items()}
        shots = rec["shots"]
    except (OSError, ValueError, KeyError, IndexError, TypeError) as exc:
        raise InputError(f"{path}: not a readable OpenSfM reconstruction.json ({exc})") from exc
    crs = utm_crs(lat, lon)
    to_site = Transformer.from_pipeline(
        f"+proj=pipeline +step +inv +proj=topocentric +ellps=WGS84 +lat_0={lat} +lon_0={lon} +h_0={alt} "
        f"+step +inv +proj=cart +ellps=WGS84 +step +proj=utm +zone={crs.utm_zone[:-1]} "
        f"{'+south ' if crs.utm_zone.endswith('S') else ''}+ellps=WGS84")
    frames = {}
    for name, shot in shots.items():
        R_cw, _ = cv2.Rodrigues(np.asarray(shot["rotation"], float))
        C_topo = -R_cw.T @ np.asarray(shot["translation"], float)
        C = np.array(to_site.transform(*C_topo))
        frames[name] = (cameras[shot["camera"]], Pose(C, _enu_to_site(to_site, C_topo, C) @ R_cw.T))
    return crs_name(crs), frames
