import numpy as np
import pytest

from aeromap.camera import Camera, Pose
from aeromap.frame import Frame, PhotoCache, footprint, project_grid, seen_bounds
from aeromap.geodesy import ypr_to_R_wc
from aeromap.rasters import Grid
from aeromap.terrain import Terrain

CRS = "EPSG:32632"
CAMERA = Camera(1600, 1200, 1200.0, 1200.0, 799.5, 599.5, k1=-0.05, k2=0.01, p1=0.001, p2=-0.0005)


def frame(yaw=30.0, pitch=-85.0, height=60.0) -> Frame:
    return Frame("X.JPG", None, CAMERA, Pose(np.array([500100.0, 5200100.0, 400.0 + height]),
                                                ypr_to_R_wc(yaw, pitch, 2.0)))


def hilly_terrain() -> Terrain:
    grid = Grid.covering(CRS, (500000, 5200000, 500200, 5200200), 0.5)
    e, n = grid.centres()
    ee, nn = np.meshgrid(e - 500100, n - 5200100)
    heights = 400 + 3 * np.sin(ee / 17) * np.cos(nn / 23) + 0.02 * ee
    return Terrain(heights.astype(np.float32), grid)


def test_lattice_interpolation_matches_exact_projection():
    terrain, f = hilly_terrain(), frame()
    sub = Grid.covering(CRS, (500060, 5200060, 500140, 5200140), 0.05)
    exact = project_grid(f, sub, terrain, step=1)
    fast = project_grid(f, sub, terrain, step=8)
    seen = np.isfinite(exact[2]) & np.isfinite(fast[2])
    assert 0.5 < seen.mean() < 1.0
    differ = np.isfinite(exact[2]) != np.isfinite(fast[2])       # only on the photo's very edge
    assert differ.sum() < 1e-5 * differ.size
    finite = np.isfinite(exact[2])
    u = np.where(finite, exact[0], fast[0])[differ]
    v = np.where(finite, exact[1], fast[1])[differ]
    assert (np.minimum.reduce([u, v, CAMERA.width - 1 - u, CAMERA.height - 1 - v]) < 0.01).all()
    assert np.abs(fast[0][seen] - exact[0][seen]).max() < 0.01
    assert np.abs(fast[1][seen] - exact[1][seen]).max() < 0.01


def test_projection_agrees_with_the_camera_model():
    terrain, f = hilly_terrain(), frame()
    sub = Grid.covering(CRS, (500090, 5200090, 500110, 5200110), 0.5)
    map_x, map_y, score = project_grid(f, sub, terrain, step=1)
    e, n = sub.centres()
    ee, nn = np.meshgrid(e, n)
    xyz = np.vstack([ee.ravel(), nn.ravel(), terrain.sample(sub).ravel()])
    ji = CAMERA.project(xyz, f.pose)
    np.testing.assert_allclose(map_x.ravel(), ji[0], atol=1e-3)
    np.testing.assert_allclose(map_y.ravel(), ji[1], atol=1e-3)
    horizontal = np.hypot(xyz[0] - f.pose.C[0], xyz[1] - f.pose.C[1])
    np.testing.assert_allclose(score.ravel(), horizontal / (f.pose.C[2] - xyz[2]), rtol=1e-5)


def test_points_far_outside_the_view_do_not_fold_back_into_the_photo():
    # strong barrel distortion: r_d = r (1 + k1 r²) turns back towards the centre beyond r ≈ 1.3
    folding = Camera(1600, 1200, 1200.0, 1200.0, 799.5, 599.5, k1=-0.2)
    f = Frame("X.JPG", None, folding, Pose(np.array([0.0, 0.0, 100.0]), ypr_to_R_wc(0, -90, 0)))
    plane = Terrain.level(CRS, 0.0, (0.0, 0.0))
    sub = Grid.covering(CRS, (-400, -400, 400, 400), 4.0)
    map_x, map_y, score = project_grid(f, sub, plane, step=1)
    x, y = np.meshgrid(*sub.centres())
    x, y = x / 100.0, -y / 100.0                            # normalised ray coordinates on the ground
    assert np.isfinite(score[(np.abs(x) < 0.5) & (np.abs(y) < 0.35)]).all()
    assert not np.isfinite(score[np.hypot(x, y) > 1.2]).any()


def test_footprint_of_a_nadir_photo():
    f = Frame("X.JPG", None, Camera(1600, 1200, 1200.0, 1200.0, 799.5, 599.5),
              Pose(np.array([0.0, 0.0, 60.0]), ypr_to_R_wc(0, -90, 0)))
    w, s, e, n = footprint(f, 0.0, 0.0)
    assert (e - w, n - s) == pytest.approx((60 * 1599 / 1200, 60 * 1199 / 1200))
    assert seen_bounds(f, Terrain.level(CRS, 0.0, (0, 0))) == pytest.approx((w, s, e, n))


def test_seen_bounds_crop_to_the_terrain():
    terrain, f = hilly_terrain(), frame(yaw=0, pitch=-90)
    half = Terrain(np.where(terrain.grid.centres()[0][None, :] < 500100, terrain.heights, np.nan), terrain.grid)
    w, s, e, n = seen_bounds(f, half)
    assert e == pytest.approx(500100.5, abs=0.6)
    assert footprint(f, *terrain.z_range)[2] > 500130


def test_photo_cache_stays_within_budget(tmp_path):
    import cv2
    frames = []
    for i in range(4):
        path = tmp_path / f"P{i}.JPG"
        cv2.imwrite(str(path), np.full((600, 800, 3), 40 * i, np.uint8))
        frames.append(Frame(path.name, path, Camera(800, 600, 600.0, 600.0, 399.5, 299.5), None))
    cache = PhotoCache(budget_mb=3.0)                       # room for two 1.44 MB photos
    for f in frames:
        assert cache.get(f).shape == (600, 800, 3)
    assert len(cache._items) == 2
    assert cache.get(frames[0])[0, 0, 0] == 0 and cache.get(frames[3])[0, 0, 0] == 120
