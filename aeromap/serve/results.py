"""A task's results as ``all.zip`` in ODM's layout, so that WebODM finds each where it looks::

    odm_orthophoto/odm_orthophoto.tif   the orthophoto (COG, RGBA)
    odm_dem/dtm.tif, odm_dem/dsm.tif    when asked for (dtm, dsm) or made (true-ortho)
    orthophoto_tiles/{z}/{x}/{y}.png    XYZ tiles of the orthophoto (with the ``tiles`` option, as ODM)
    cameras.json                        the camera models, as OpenSfM writes them (normalised units)
    images.json                         the photos' metadata, as ODM lists it
    task_output.txt                     the console output
    odm_report/shots.geojson            the camera positions (WGS 84) and rotations, as ODM writes them
    odm_report/report.json              aeromap's report; odm_report/cameras.json its poses
    odm_report/report.html              the quality report (ground control and check points with --gcp)

Point clouds, meshes and textured models are not made, so they are absent. A change task's
``all.zip`` holds its ``change/`` folder (change.tif, changes.geojson, overlays, report.json)
and ``task_output.txt``.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
from pyproj import Transformer

from aeromap.camera import Camera, Pose, load_cameras
from aeromap.files import atomic_path
from aeromap.photos import Photo, read_photo


def opensfm_cameras(frames: dict[str, tuple[Camera, Pose]], photos: dict[str, Photo]) -> dict:
    """OpenSfM's ``cameras.json``: one entry per camera model, focal and principal point in units
    of the larger image side, the principal point relative to the centre. ``frames`` as
    :func:`~aeromap.camera.load_cameras` reads them, ``photos`` by name."""
    models = {}
    for name, (camera, _) in frames.items():
        make, model = photos[name].make, photos[name].model
        side = max(camera.width, camera.height)
        key = f"v2 {make} {model} {camera.width} {camera.height} {camera.model.value} {camera.fx / side:.4f}".lower()
        d = camera.to_dict()
        models[key] = {
            "projection_type": camera.model.value, "width": camera.width, "height": camera.height,
            "focal_x": camera.fx / side, "focal_y": camera.fy / side,
            "c_x": (camera.cx + 0.5 - camera.width / 2) / side, "c_y": (camera.cy + 0.5 - camera.height / 2) / side,
            **{k: d[k] for k in ("k1", "k2", "p1", "p2", "k3", "k4") if k in d},
        }
    return models


def shots(crs: str, frames: dict[str, tuple[Camera, Pose]]) -> dict:
    """ODM's ``odm_report/shots.geojson``: a point per photo at its camera centre (lon, lat, height)
    with its size, normalised focal length and rotation (axis-angle, world to camera)."""
    to_wgs84 = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    features = []
    for name, (camera, pose) in frames.items():
        lon, lat = to_wgs84.transform(pose.C[0], pose.C[1])
        rotation = cv2.Rodrigues(np.asarray(pose.R_wc, float).T)[0].ravel()
        features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat, float(pose.C[2])]},
                         "properties": {"filename": name, "width": camera.width, "height": camera.height,
                                        "focal": camera.fx / max(camera.width, camera.height),
                                        "rotation": rotation.tolist()}})
    return {"type": "FeatureCollection", "features": features}


def images_list(photos: list[Photo]) -> list[dict]:
    """ODM's ``images.json``: what each photo's headers say."""
    out = []
    for p in photos:
        attitude = p.gimbal or p.flight
        out.append({
            "filename": p.name, "width": p.width, "height": p.height, "camera_make": p.make,
            "camera_model": p.model, "latitude": p.lat, "longitude": p.lon, "altitude": p.alt,
            "band_name": "LWIR" if p.thermal else "RGB", "band_index": 0,
            "utc_time": p.time.timestamp() * 1000 if p.time else None,
            **({"yaw": attitude.yaw, "pitch": attitude.pitch, "roll": attitude.roll} if attitude else {}),
        })
    return out


def write_all_zip(task_folder: Path, dtm: bool, dsm: bool, tiles: bool) -> Path:
    """``task_folder/all.zip`` from ``map/``, ``web/ortho/`` (with ``tiles``) and the output;
    written whole or not at all. The photos listed are those the map used (``map/cameras.json``)."""
    project, entries = task_folder / "map", {}
    entries["odm_orthophoto/odm_orthophoto.tif"] = project / "orthophoto.tif"
    if dtm:
        entries["odm_dem/dtm.tif"] = project / "dtm.tif"
    if dsm and (project / "dsm.tif").is_file():
        entries["odm_dem/dsm.tif"] = project / "dsm.tif"
    tiles_folder = task_folder / "web" / "ortho"
    for path in sorted(tiles_folder.rglob("*.png")) if tiles else []:
        entries[f"orthophoto_tiles/{path.relative_to(tiles_folder).as_posix()}"] = path
    entries["odm_report/report.json"] = project / "report.json"
    entries["odm_report/cameras.json"] = project / "cameras.json"
    if (project / "report.html").is_file():
        entries["odm_report/report.html"] = project / "report.html"
    entries["task_output.txt"] = task_folder / "task_output.txt"
    crs, frames = load_cameras(project / "cameras.json")
    photos = {name: read_photo(task_folder / "images" / name) for name in frames}
    generated = {"cameras.json": json.dumps(opensfm_cameras(frames, photos), indent=1),
                 "images.json": json.dumps(images_list(list(photos.values())), indent=1),
                 "odm_report/shots.geojson": json.dumps(shots(crs, frames))}
    path = task_folder / "all.zip"
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as archive:
        for arcname, source in entries.items():   # GeoTIFFs and PNGs are compressed already
            archive.write(source, arcname)
        for arcname, text in generated.items():
            archive.writestr(arcname, text, compress_type=zipfile.ZIP_DEFLATED)
    return path


def write_change_zip(task_folder: Path) -> Path:
    """``task_folder/all.zip`` of a change task: ``change/`` and the output; written whole or not at all."""
    change, path = task_folder / "change", task_folder / "all.zip"
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, allowZip64=True) as archive:
        for source in sorted(p for p in change.rglob("*") if p.is_file()):
            archive.write(source, f"change/{source.relative_to(change).as_posix()}")
        archive.write(task_folder / "task_output.txt", "task_output.txt")
    return path
