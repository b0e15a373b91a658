"""aeromap's conventions against an independent route, on a committed fixture.

The simulator uses the mapper's own camera and geodesy code, so a convention error would cancel
out in every synthetic test. ``tests/data/conventions.json`` holds photo tags, a distorted camera
and world points with the UTM coordinates and pixels that docs/coordinates.md says they must
have, computed by ``tests/data/make_conventions.py`` with pyproj and ``cv2.projectPoints`` and
no aeromap code. Here the same tags go through aeromap (``site_crs``, ``lla_to_world``,
``frames_from_tags``, ``Camera.project`` / ``rays``) and must give the same numbers.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from pyproj import CRS

from aeromap.camera import Camera, Pose
from aeromap.frame import Frame, ground_points
from aeromap.geodesy import grid_convergence, lla_to_world, site_crs, ypr_to_R_wc
from aeromap.photos import Attitude, Photo
from aeromap.poses import frames_from_tags

DATA = Path(__file__).parent / "data"
PIXEL_TOL = 1e-3   # px
METRE_TOL = 1e-3   # m
DEGREE_TOL = 1e-6  # convergence, degrees
#: A mistake must move some pixel by this many times the pixel tolerance.
MARGIN = 50.0


@cache
def fixture() -> dict:
    """The committed fixture (conventions.json)."""
    return json.loads((DATA / "conventions.json").read_text())


def sites() -> list[dict]:
    return fixture()["sites"]


def camera() -> Camera:
    """The fixture's Brown–Conrady camera."""
    return Camera(**fixture()["camera"])


def photo(tags: dict) -> Photo:
    """A :class:`Photo` carrying the fixture's tags (what ``read_photo`` would make of them)."""
    cam = fixture()["camera"]
    g = tags["gimbal"]
    return Photo(path=Path(tags["name"]), width=cam["width"], height=cam["height"], bands=3,
                 time=None, make="DJI", model="FC6310", lat=tags["lat"], lon=tags["lon"],
                 alt=tags["alt"], relative_alt=None, gimbal=Attitude(g["yaw"], g["pitch"], g["roll"]),
                 flight=None, focal_mm=None, focal_35mm=fixture()["focal_35mm"],
                 focal_plane_x_res_per_mm=None, dewarp=None, thermal=False)


def site_frames(site: dict) -> tuple[CRS, list[Frame]]:
    """aeromap's site CRS and frames for a site's photos, with the fixture's camera."""
    photos = [photo(t) for t in site["photos"]]
    crs = site_crs([p.lat for p in photos], [p.lon for p in photos])
    rejected: list = []
    frames = frames_from_tags(photos, crs, None, rejected)
    assert not rejected and len(frames) == len(photos)
    return crs, [dataclasses.replace(f, camera=camera()) for f in frames]


def points_lla(site: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The site's world points as (lat, lon, h) arrays (N,)."""
    pts = site["points"]
    return tuple(np.array([p[k] for p in pts], float) for k in ("lat", "lon", "h"))


def expected_xyz(site: dict) -> np.ndarray:
    """The points' expected UTM ``xyz`` (3, N)."""
    return np.array([p["expected_utm"] for p in site["points"]]).T


def expected_ji(tags: dict) -> np.ndarray:
    """A photo's expected pixels ``ji`` (2, N), OpenCV convention."""
    return np.array(tags["expected"]["ji"]).T


def photo_cases() -> list:
    """(site, photo tags) of every photo, with ids."""
    return [pytest.param(s, t, id=t["name"]) for s in sites() for t in s["photos"]]


def tagged_pose(crs: CRS, tags: dict, *, convergence_sign: float = 1.0, yaw_sign: float = 1.0,
                roll_sign: float = 1.0) -> Pose:
    """The pose ``poses.py`` builds from the tags, optionally with a deliberate mistake."""
    g = tags["gimbal"]
    C = lla_to_world(crs, tags["lat"], tags["lon"], tags["alt"])[:, 0]
    gamma = grid_convergence(crs, tags["lat"], tags["lon"])
    R_wc = ypr_to_R_wc(yaw_sign * g["yaw"], g["pitch"], roll_sign * g["roll"], convergence_sign * gamma)
    return Pose(C, R_wc)


def max_pixel_error(ji: np.ndarray, tags: dict) -> float:
    """Largest distance (px) between pixels ``ji`` (2, N) and the fixture's."""
    return float(np.max(np.hypot(*(ji - expected_ji(tags)))))


# --- the conventions -------------------------------------------------------------------------


@pytest.mark.parametrize("site", sites(), ids=lambda s: str(s["expected_epsg"]))
def test_site_crs_is_the_utm_zone_proj_names(site):
    crs, _ = site_frames(site)
    assert crs.to_epsg() == site["expected_epsg"]


@pytest.mark.parametrize("site", sites(), ids=lambda s: str(s["expected_epsg"]))
def test_world_points_match_pyproj(site):
    xyz = lla_to_world(CRS.from_epsg(site["expected_epsg"]), *points_lla(site))
    np.testing.assert_allclose(xyz, expected_xyz(site), rtol=0, atol=METRE_TOL)


@pytest.mark.parametrize(("site", "tags"), photo_cases())
def test_grid_convergence_is_minus_proj_meridian_convergence(site, tags):
    crs = CRS.from_epsg(site["expected_epsg"])
    gamma = grid_convergence(crs, tags["lat"], tags["lon"])
    assert abs(gamma) > 1.0   # the fixture's sites are far from their central meridians
    assert gamma == pytest.approx(-tags["expected"]["proj_meridian_convergence_deg"], abs=DEGREE_TOL)


@pytest.mark.parametrize(("site", "tags"), photo_cases())
def test_pose_from_tags_matches(site, tags):
    _, frames = site_frames(site)
    pose = next(f.pose for f in frames if f.name == tags["name"])
    np.testing.assert_allclose(pose.C, tags["expected"]["center"], rtol=0, atol=METRE_TOL)
    np.testing.assert_allclose(pose.R_wc, tags["expected"]["R_wc"], rtol=0, atol=1e-9)


@pytest.mark.parametrize(("site", "tags"), photo_cases())
def test_pixels_match_cv2_project_points(site, tags):
    crs, frames = site_frames(site)
    frame = next(f for f in frames if f.name == tags["name"])
    ji = frame.camera.project(lla_to_world(crs, *points_lla(site)), frame.pose)
    assert max_pixel_error(ji, tags) < PIXEL_TOL


# --- the test catches mistakes ---------------------------------------------------------------


def mistaken_pixels(mistake: str, crs: CRS, tags: dict, xyz: np.ndarray) -> np.ndarray:
    """Pixels (2, N) of world points ``xyz`` (3, N) as aeromap would make them with ``mistake``."""
    cam = camera()
    if mistake == "convergence sign flipped":
        return cam.project(xyz, tagged_pose(crs, tags, convergence_sign=-1.0))
    if mistake == "convergence ignored":
        return cam.project(xyz, tagged_pose(crs, tags, convergence_sign=0.0))
    if mistake == "yaw counter-clockwise":
        return cam.project(xyz, tagged_pose(crs, tags, yaw_sign=-1.0))
    if mistake == "roll sign flipped":
        return cam.project(xyz, tagged_pose(crs, tags, roll_sign=-1.0))
    if mistake == "p1, p2 swapped":
        return dataclasses.replace(cam, p1=cam.p2, p2=cam.p1).project(xyz, tagged_pose(crs, tags))
    ji = cam.project(xyz, tagged_pose(crs, tags))
    if mistake == "pixel centre at (0.5, 0.5)":
        return ji + 0.5
    assert mistake == "none"
    return ji


MISTAKES = ["convergence sign flipped", "convergence ignored", "yaw counter-clockwise",
            "roll sign flipped", "p1, p2 swapped", "pixel centre at (0.5, 0.5)"]


def mistake_cases() -> list:
    """(mistake, site, photo tags): every mistake on every photo it can show in (a roll's sign
    only where there is a roll)."""
    return [pytest.param(m, *case.values, id=f"{m}-{case.id}") for m in ["none", *MISTAKES]
            for case in photo_cases() if m != "roll sign flipped" or case.values[1]["gimbal"]["roll"] != 0.0]


@pytest.mark.parametrize(("mistake", "site", "tags"), mistake_cases())
def test_a_mistake_fails_by_a_clear_margin(mistake, site, tags):
    crs = CRS.from_epsg(site["expected_epsg"])
    error = max_pixel_error(mistaken_pixels(mistake, crs, tags, expected_xyz(site)), tags)
    if mistake == "none":
        assert error < PIXEL_TOL
    else:
        assert error > MARGIN * PIXEL_TOL, f"{mistake}: {error:.4f} px"


# --- back from pixels ------------------------------------------------------------------------


@pytest.mark.parametrize(("site", "tags"), photo_cases())
def test_rays_at_the_points_depth_give_the_points_back(site, tags):
    _, frames = site_frames(site)
    frame = next(f for f in frames if f.name == tags["name"])
    rays = frame.camera.rays(expected_ji(tags))                    # (3, N) camera frame, unit
    xyz_c = rays / rays[2] * np.array(tags["expected"]["depth"])   # (3, N) camera frame, z = depth
    np.testing.assert_allclose(frame.pose.to_world(xyz_c), expected_xyz(site), rtol=0, atol=METRE_TOL)


@pytest.mark.parametrize(("site", "tags"), photo_cases())
def test_ground_points_at_the_points_height_give_the_points_back(site, tags):
    _, frames = site_frames(site)
    frame = next(f for f in frames if f.name == tags["name"])
    xyz = expected_xyz(site)
    back = np.hstack([ground_points(frame.camera, frame.pose, expected_ji(tags)[:, [i]], xyz[2, i])
                      for i in range(xyz.shape[1])])
    np.testing.assert_allclose(back, xyz, rtol=0, atol=METRE_TOL)


# --- the fixture is its script's ------------------------------------------------------------


def test_fixture_is_what_its_script_computes():
    """Regenerate in memory: nobody edited the JSON by hand (numbers to the fixture's rounding)."""
    spec = importlib.util.spec_from_file_location("make_conventions", DATA / "make_conventions.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    script.check_documented_cases()
    assert fixture()["camera"] == script.CAMERA
    for made, stored in zip((script.build_site(s) for s in script.SITES), sites(), strict=True):
        assert made["expected_epsg"] == stored["expected_epsg"]
        for a, b in zip(made["points"], stored["points"], strict=True):
            np.testing.assert_allclose(a["expected_utm"], b["expected_utm"], atol=1e-4)
        for a, b in zip(made["photos"], stored["photos"], strict=True):
            keys = ("lat", "lon", "alt", "gimbal")
            assert [a[k] for k in keys] == [b[k] for k in keys]
            np.testing.assert_allclose(a["expected"]["ji"], b["expected"]["ji"], atol=1e-5)
