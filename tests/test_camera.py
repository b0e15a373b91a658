import numpy as np
import pytest

from aeromap.camera import Camera, Pose, load_cameras, save_cameras
from aeromap.errors import InputError
from aeromap.geodesy import ypr_to_R_wc

BROWN = Camera(1600, 1200, 1210.0, 1205.0, 801.3, 597.9, k1=-0.12, k2=0.06, p1=0.001, p2=-0.0015, k3=-0.01)
FISHEYE = Camera(1600, 1200, 600.0, 600.0, 799.5, 599.5, k1=0.05, k2=0.01, k3=-0.01, k4=0.002, model="fisheye")


def pixel_grid(camera: Camera, n: int = 2000) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.uniform([[0], [0]], [[camera.width - 1], [camera.height - 1]], (2, n))


@pytest.mark.parametrize("camera", [BROWN, FISHEYE], ids=["brown", "fisheye"])
def test_pixels_rays_pixels(camera):
    ji = pixel_grid(camera)
    rays = camera.rays(ji)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=0), 1.0, atol=1e-12)
    np.testing.assert_allclose(camera.project(rays * 7.5), ji, atol=1e-6)


@pytest.mark.parametrize("camera", [BROWN, FISHEYE], ids=["brown", "fisheye"])
def test_world_pixels_world(camera):
    pose = Pose(np.array([500000.0, 5200000.0, 480.0]), ypr_to_R_wc(30.0, -80.0, 2.0))
    ji = pixel_grid(camera, 300)
    depth = np.random.default_rng(1).uniform(20, 200, ji.shape[1])
    xyz = pose.to_world(camera.rays(ji) * depth)
    np.testing.assert_allclose(camera.project(xyz, pose), ji, atol=1e-6)
    np.testing.assert_allclose(pose.to_camera(xyz), camera.rays(ji) * depth, atol=1e-9)


def test_distortion_moves_corners_the_expected_way():
    # barrel distortion (k1 < 0) pulls a corner ray's pixel towards the centre
    ideal = Camera(1600, 1200, 1200.0, 1200.0, 799.5, 599.5)
    barrel = Camera(1600, 1200, 1200.0, 1200.0, 799.5, 599.5, k1=-0.1)
    xyz_c = np.array([[0.6], [0.45], [1.0]])
    r_ideal = np.hypot(*(ideal.project(xyz_c)[:, 0] - [799.5, 599.5]))
    r_barrel = np.hypot(*(barrel.project(xyz_c)[:, 0] - [799.5, 599.5]))
    assert r_barrel == pytest.approx(r_ideal * (1 - 0.1 * (0.6**2 + 0.45**2)), rel=1e-9)


def test_points_behind_the_camera_are_nan():
    assert np.isnan(BROWN.project(np.array([[0.0], [0.0], [-1.0]]))).all()


def test_shapes_are_checked():
    with pytest.raises(ValueError, match="'xyz' should be a 3xN array"):
        BROWN.project(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="'ji' should be a 2xN array"):
        BROWN.rays(np.zeros((3, 5)))


def test_from_exif_focal_sources():
    # DJI FC300S: 35 mm equivalent 20 mm → 20/36 × 4000 px
    assert Camera.from_exif(4000, 2250, 3.61, 20, "FC300S").fx == pytest.approx(2222.222, abs=1e-3)
    # no 35 mm tag: the sensor table (6.17 mm) → 3.61/6.17 × 4000
    assert Camera.from_exif(4000, 2250, 3.61, None, "FC300S").fx == pytest.approx(2340.357, abs=1e-3)
    # unknown sensor: the focal-plane resolution (px/mm)
    assert Camera.from_exif(3000, 2000, 5.0, None, "X", 500.0).fx == pytest.approx(2500.0)
    cam = Camera.from_exif(4000, 2250, 3.61, 20, "FC300S")
    assert (cam.cx, cam.cy) == (1999.5, 1124.5)
    with pytest.raises(InputError, match="focal length"):
        Camera.from_exif(4000, 2250, 3.61, None, "UNKNOWN")


def test_scaled_camera_sees_the_same_rays():
    half = BROWN.scaled(0.5)
    xyz_c = BROWN.rays(pixel_grid(BROWN, 50))
    full_ji = BROWN.project(xyz_c)
    np.testing.assert_allclose(half.project(xyz_c), (full_ji + 0.5) * 0.5 - 0.5, atol=1e-9)


def test_cameras_json_round_trip(tmp_path):
    pose = Pose(np.array([1.0, 2.0, 3.0]), ypr_to_R_wc(10, -90, 1))
    save_cameras(tmp_path / "cameras.json", "EPSG:32615", [("A.JPG", BROWN, pose), ("B.JPG", FISHEYE, pose)])
    crs, frames = load_cameras(tmp_path / "cameras.json")
    assert crs == "EPSG:32615"
    assert frames["A.JPG"][0] == BROWN and frames["B.JPG"][0] == FISHEYE
    np.testing.assert_array_equal(frames["A.JPG"][1].R_wc, pose.R_wc)


def test_bad_cameras_json_names_the_file(tmp_path):
    path = tmp_path / "cameras.json"
    path.write_text("{not json")
    with pytest.raises(InputError, match="cameras.json"):
        load_cameras(path)
