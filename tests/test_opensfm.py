"""Cameras and poses from an OpenSfM/ODM reconstruction.json."""

from __future__ import annotations

import json

import cv2
import numpy as np
from pyproj import CRS, Transformer

from aeromap.geodesy import lla_to_world
from aeromap.opensfm import is_reconstruction, read_reconstruction
from aeromap.photos import scan
from tests.conftest import shared

REFERENCE = {"latitude": 47.0, "longitude": 9.9, "altitude": 400.0}
CAMERA = {"projection_type": "brown", "width": 1600, "height": 1200, "focal_x": 0.75, "focal_y": 0.751,
          "c_x": 0.004, "c_y": -0.006, "k1": -0.1, "k2": 0.02, "k3": -0.003, "p1": 0.001, "p2": -0.0005}


def test_a_shot_projects_points_where_opensfm_does(tmp_path):
    """OpenSfM's model is OpenCV's in the topocentric frame with normalised intrinsics: the same
    points, moved into UTM, land on the same pixels through the camera read from the file."""
    rotation, translation = np.array([2.9, 0.3, -0.2]), np.array([5.0, -8.0, 70.0])
    shot = {"camera": "cam", "rotation": rotation.tolist(), "translation": translation.tolist()}
    path = tmp_path / "reconstruction.json"
    path.write_text(json.dumps([{"reference_lla": REFERENCE, "cameras": {"cam": CAMERA}, "shots": {"IMG_1": shot}}]))
    assert is_reconstruction(path)
    crs, frames = read_reconstruction(path)
    camera, pose = frames["IMG_1"]

    R_cw, _ = cv2.Rodrigues(rotation)
    centre = -R_cw.T @ translation
    rng = np.random.default_rng(0)
    points = centre[:, None] + np.vstack([rng.uniform(-30, 30, (2, 50)), rng.uniform(-75, -60, (1, 50))])
    size = max(CAMERA["width"], CAMERA["height"])
    K = np.array([[CAMERA["focal_x"] * size, 0, CAMERA["c_x"] * size + 799.5],
                  [0, CAMERA["focal_y"] * size, CAMERA["c_y"] * size + 599.5], [0, 0, 1]])
    dist = np.array([CAMERA[k] for k in ("k1", "k2", "p1", "p2", "k3")])
    expected, _ = cv2.projectPoints(points.T, rotation, translation, K, dist)
    seen = (R_cw @ points + translation[:, None])[2] > 0
    lat, lon, alt = REFERENCE.values()
    to_utm = Transformer.from_pipeline(
        f"+proj=pipeline +step +inv +proj=topocentric +ellps=WGS84 +lat_0={lat} +lon_0={lon} +h_0={alt} "
        "+step +inv +proj=cart +ellps=WGS84 +step +proj=utm +zone=32 +ellps=WGS84")
    utm = np.array(to_utm.transform(*points))
    got = camera.project(utm, pose)
    assert crs == "EPSG:32632" and seen.all()
    assert np.abs(got - expected[:, 0].T).max() < 0.35     # pixels: UTM's scale (0.99958 here) is not heights'
    assert np.allclose(pose.R_wc.T @ pose.R_wc, np.eye(3))


def test_odm_reconstruction_of_the_dji_frames():
    """ODM's solve of the four DJI frames: centres within 3 m of their GPS tags, and exactly as
    far from them as ODM's own gps_position says; the gimbal's 60° pitch and heading."""
    odm = shared("orthority_testdata", "odm")
    crs, frames = read_reconstruction(odm / "opensfm" / "reconstruction.json")
    shots = json.loads((odm / "opensfm" / "reconstruction.json").read_text())[0]["shots"]
    assert crs == "EPSG:32651"
    for photo in scan(odm / "images").photos:
        camera, pose = frames[photo.name.rsplit(".", 1)[0]]
        shot = shots[photo.name.rsplit(".", 1)[0]]
        R_cw, _ = cv2.Rodrigues(np.array(shot["rotation"]))
        topocentric = -R_cw.T @ np.array(shot["translation"]) - np.array(shot["gps_position"])
        tag = lla_to_world(CRS(crs), photo.lat, photo.lon, photo.alt)[:, 0]
        assert np.linalg.norm(pose.C - tag) < 3.0
        assert np.abs((pose.C - tag) - topocentric).max() < 0.05
        axis = pose.R_wc @ [0.0, 0.0, 1.0]
        assert abs(np.degrees(np.arccos(-axis[2])) - 30.0) < 2.0        # 60° below the horizon
        heading = np.degrees(np.arctan2(axis[0], axis[1])) - 0.85          # grid → true north
        assert abs((heading - photo.gimbal.yaw + 180) % 360 - 180) < 4.0
        assert (camera.width, camera.height) == (1368, 912)
