import numpy as np
import pytest
from pyproj import Proj

from aeromap.errors import GeoError
from aeromap.geodesy import (
    R_wc_to_opk,
    R_wc_to_ypr,
    grid_convergence,
    lla_to_world,
    opk_to_R_wc,
    site_crs,
    utm_crs,
    world_to_lla,
    ypr_to_R_wc,
)


def test_utm_zone_of_known_sites():
    assert utm_crs(46.8426, -91.9946).to_epsg() == 32615        # Brighton Beach, Duluth MN
    assert utm_crs(24.6799, 120.9514).to_epsg() == 32651        # Tuniu River, Taiwan
    assert utm_crs(-33.5, 24.5).to_epsg() == 32735              # southern hemisphere
    assert site_crs([41.03, 41.04], [-83.30, -83.31]).to_epsg() == 32617
    with pytest.raises(GeoError):
        utm_crs(89.0, 0.0)


def test_lla_world_round_trip():
    crs = utm_crs(46.84, -91.99)
    lat, lon, h = np.array([46.84, 46.85]), np.array([-91.99, -91.98]), np.array([198.3, 150.0])
    xyz = lla_to_world(crs, lat, lon, h)
    assert xyz.shape == (3, 2)
    back = world_to_lla(crs, xyz)
    np.testing.assert_allclose(back[0], lat, atol=1e-10)
    np.testing.assert_allclose(back[1], lon, atol=1e-10)
    np.testing.assert_allclose(back[2], h)


def test_grid_convergence_matches_proj():
    for lat, lon in [(47.0, 9.9), (46.84, -91.99), (-33.5, 24.5)]:
        crs = utm_crs(lat, lon)
        expected = -Proj(crs).get_factors(lon, lat).meridian_convergence
        assert grid_convergence(crs, lat, lon) == pytest.approx(expected, abs=1e-6)


def test_nadir_camera_axes():
    # yaw 0, pitch −90: looking down, image top to the north → x east, y south, z down
    np.testing.assert_allclose(ypr_to_R_wc(0, -90, 0), [[1, 0, 0], [0, -1, 0], [0, 0, -1]], atol=1e-12)
    # yaw 90: image top to the east → x (image right) points south
    np.testing.assert_allclose(ypr_to_R_wc(90, -90, 0)[:, 0], [0, -1, 0], atol=1e-12)
    # horizon, yaw 0: optical axis north, image down = world down
    R = ypr_to_R_wc(0, 0, 0)
    np.testing.assert_allclose(R[:, 2], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)


def test_pitch_up_tilts_the_optical_axis_forward():
    axis = ypr_to_R_wc(0, -60, 0)[:, 2]   # 30° off nadir towards the north
    np.testing.assert_allclose(axis, [0, np.sin(np.radians(30)), -np.cos(np.radians(30))], atol=1e-12)


def test_convergence_turns_the_heading_in_the_grid():
    R = ypr_to_R_wc(0, -90, 0, convergence=-0.66)
    top = -R[:, 1]                           # image-up direction on the ground
    assert np.degrees(np.arctan2(top[0], top[1])) == pytest.approx(-0.66, abs=1e-9)


@pytest.mark.parametrize("angles", [(33.0, -80.0, 5.0), (-170.0, -89.0, -2.0), (90.0, -45.0, 10.0)])
def test_ypr_round_trip(angles):
    assert R_wc_to_ypr(ypr_to_R_wc(*angles, convergence=0.7), 0.7) == pytest.approx(angles, abs=1e-9)


def test_opk():
    # ω = φ = κ = 0: camera looking down with x east, y (image down) south
    np.testing.assert_allclose(opk_to_R_wc(0, 0, 0), np.diag([1.0, -1.0, -1.0]))
    # same camera as DJI yaw 0 pitch −90
    np.testing.assert_allclose(opk_to_R_wc(0, 0, 0), ypr_to_R_wc(0, -90, 0), atol=1e-12)
    # κ = −90° turns the image top east, like yaw 90°
    np.testing.assert_allclose(opk_to_R_wc(0, 0, -90), ypr_to_R_wc(90, -90, 0), atol=1e-12)
    assert R_wc_to_opk(opk_to_R_wc(3.0, -4.0, 120.0)) == pytest.approx((3.0, -4.0, 120.0))
