"""Shadows cast by a DSM, the sun found from where a map is dark, and two maps of one site lit
by two suns: no change."""

from datetime import datetime, timedelta

import numpy as np
import pytest
from scipy import ndimage

from aeromap.change import ChangeConfig, run_change
from aeromap.dsm import DsmConfig
from aeromap.photos import scan
from aeromap.pipeline import MapConfig, Mode, run_map
from aeromap.rasters import Grid, write_heights, write_rgb
from aeromap.shadows import MAX_REACH_M, cast_shadows, find_sun, shadow_heights, shadow_reach_m
from tests.conftest import shared

RES = 0.25


def test_shadow_heights_of_a_block():
    dsm = np.zeros((90, 90), np.float32)
    dsm[40:50, 40:50] = 4.9                                   # on 0.25 m cells; the sun in the east at 45°
    shadowed = shadow_heights(dsm, RES, (90.0, 45.0)) > dsm
    expected = np.zeros_like(shadowed)
    expected[40:50, 21:40] = True                             # 4.9 m west of the block
    np.testing.assert_array_equal(shadowed, expected)


def test_shadows_are_followed_no_further_than_asked():
    dsm = np.zeros((40, 400), np.float32)
    dsm[18:22, 390:394] = 50.0                                # a mast; the sun in the east at 30°
    full = cast_shadows(dsm, RES, (90.0, 30.0))
    near = cast_shadows(dsm, RES, (90.0, 30.0), reach_m=20.0)
    assert full[20, :390].sum() == 344                        # 86.6 m of shadow less the clearance's 0.5 m
    assert near[20, :390].sum() == 81 and near[20, 309:390].all()   # 20 m, and the march's one more cell
    assert shadow_reach_m(300.0, 15.0) == MAX_REACH_M         # hills do not widen the windows read


def site(seed: int, size: int = 480) -> tuple[np.ndarray, np.ndarray]:
    """A (size, size) DSM on RES m cells, flat ground with boxes of 3–12 m and round crowns,
    and its albedo (size, size, 3) float32: smooth patches of colour with grain."""
    rng = np.random.default_rng(seed)
    dsm = np.zeros((size, size), np.float32)
    for _ in range(10):
        r, c = rng.integers(20, size - 60, 2)
        h, w = rng.integers(16, 48, 2)
        dsm[r:r + h, c:c + w] = rng.uniform(3, 12)
    rows, cols = np.mgrid[:size, :size]
    for _ in range(12):
        r, c, radius = *rng.integers(10, size - 10, 2), rng.uniform(6, 14)
        crown = np.hypot(rows - r, cols - c) < radius
        dsm[crown] = np.maximum(dsm[crown], rng.uniform(4, 9))
    patches = ndimage.zoom(rng.uniform(60, 200, (6, 6, 3)), (size / 6, size / 6, 1), order=1)
    albedo = patches * rng.uniform(0.85, 1.15, (size, size, 1))
    return dsm, albedo.astype(np.float32)


def lit(dsm: np.ndarray, albedo: np.ndarray, sun: tuple[float, float], dim: float, seed: int = 0) -> np.ndarray:
    """``albedo`` with the DSM's shadows under ``sun`` darkened to ``dim`` of the light, and a
    camera's noise (3 DN): uint8."""
    shade = cast_shadows(dsm, RES, sun)
    noise = np.random.default_rng(seed).normal(0, 3, albedo.shape)
    return np.clip(albedo * np.where(shade, dim, 1.0)[..., None] + noise, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("seed, sun", [(1, (135.0, 40.0)), (2, (250.0, 30.0)), (3, (20.0, 55.0))])
def test_the_sun_is_found_from_the_map(seed, sun):
    dsm, albedo = site(seed)
    grey = lit(dsm, albedo, sun, 0.5).mean(axis=2)
    coarse = dsm.reshape(120, 4, 120, 4).max(axis=(1, 3))                # 1 m cells, the casters' tops
    found = find_sun(coarse, grey.reshape(120, 4, 120, 4).mean(axis=(1, 3)), np.ones((120, 120), bool), 4 * RES)
    assert abs((found[0] - sun[0] + 180) % 360 - 180) <= 10
    assert abs(found[1] - sun[1]) <= 10


def test_a_flat_site_has_no_sun():
    assert find_sun(np.zeros((50, 50), np.float32), np.full((50, 50), 100.0), np.ones((50, 50), bool), 1.0) is None


def _map(folder, dsm: np.ndarray, rgb: np.ndarray, with_dsm: bool):
    grid = Grid("EPSG:32632", 500000.0, 5200000.0, RES, dsm.shape)
    folder.mkdir()
    write_rgb(folder / "orthophoto.tif", rgb, grid)
    if with_dsm:
        write_heights(folder / "dsm.tif", dsm + 400.0, grid)
    return folder


@pytest.mark.parametrize("with_dsm", [True, False])
def test_two_suns_are_no_change_where_the_maps_have_dsms(tmp_path, with_dsm):
    """The same site on two dates, nothing changed but the sun (and so where the shadows lie).
    The shadows are faint (× 0.8), so their colour alone does not tell them from change: the
    DSMs do. Without the DSMs the moved shadows are flagged (the test can fail)."""
    dsm, albedo = site(4)
    maps = [_map(tmp_path / f"t{k}", dsm, lit(dsm, albedo, sun, 0.8, seed=k), with_dsm)
            for k, sun in enumerate([(135.0, 40.0), (240.0, 35.0)])]
    report = run_change(maps, tmp_path / "out", ChangeConfig(coregister=False))
    moved = cast_shadows(dsm, RES, (135.0, 40.0)) ^ cast_shadows(dsm, RES, (240.0, 35.0))
    flagged = report["pixels_changed"] / max(int(moved.sum()), 1)
    if with_dsm:
        assert flagged < 0.05
    else:
        assert flagged > 0.3


def test_an_unreadable_dsm_is_named_and_the_colours_decide(tmp_path, caplog):
    dsm, albedo = site(5)
    maps = [_map(tmp_path / f"t{k}", dsm, lit(dsm, albedo, sun, 0.5, seed=k), True)
            for k, sun in enumerate([(135.0, 40.0), (240.0, 35.0)])]
    (maps[1] / "dsm.tif").write_bytes(b"not a GeoTIFF")
    report = run_change(maps, tmp_path / "out", ChangeConfig(coregister=False))
    assert report["suns"] is None
    assert "t1/dsm.tif: cannot read the DSM" in caplog.text


def sun_at(utc: datetime, lat: float, lon: float) -> tuple[float, float]:
    """The sun's (azimuth from north clockwise, elevation), degrees, at ``utc`` seen from
    ``lat``, ``lon``: NOAA's low-precision formulas (a few tenths of a degree), the reference."""
    day = utc.timetuple().tm_yday
    gamma = 2 * np.pi / 365 * (day - 1 + (utc.hour - 12) / 24)
    eqtime = 229.18 * (0.000075 + 0.001868 * np.cos(gamma) - 0.032077 * np.sin(gamma)
                       - 0.014615 * np.cos(2 * gamma) - 0.040849 * np.sin(2 * gamma))
    decl = (0.006918 - 0.399912 * np.cos(gamma) + 0.070257 * np.sin(gamma) - 0.006758 * np.cos(2 * gamma)
            + 0.000907 * np.sin(2 * gamma) - 0.002697 * np.cos(3 * gamma) + 0.00148 * np.sin(3 * gamma))
    minutes = utc.hour * 60 + utc.minute + utc.second / 60 + eqtime + 4 * lon
    hour_angle, phi = np.radians(minutes / 4 - 180), np.radians(lat)
    elevation = np.arcsin(np.sin(phi) * np.sin(decl) + np.cos(phi) * np.cos(decl) * np.cos(hour_angle))
    azimuth = np.arctan2(np.sin(hour_angle), np.cos(hour_angle) * np.sin(phi) - np.tan(decl) * np.cos(phi))
    return float((np.degrees(azimuth) + 180) % 360), float(np.degrees(elevation))


def test_the_reference_sun():
    azimuth, elevation = sun_at(datetime(2024, 6, 20, 12, 0), 0.0, 0.0)   # the June solstice at noon on the equator
    assert elevation == pytest.approx(66.6, abs=0.5) and azimuth == pytest.approx(0.0, abs=3.0)


@pytest.mark.needs_shared_data
@pytest.mark.slow
def test_the_sun_of_a_real_map(tmp_path):
    """Brighton Beach (Duluth, MN) mapped in true mode: the sun found from the map agrees with
    the sun at the photos' time (EXIF local time, CDT = UTC − 5) within 15° of azimuth and 10°
    of elevation."""
    images = shared("brighton_beach_dji", "images")
    run_map(images, tmp_path / "map", MapConfig(mode=Mode.TRUE, resolution=0.1, matching=DsmConfig(res=0.25)))
    report = run_change([tmp_path / "map", tmp_path / "map"], tmp_path / "self")
    photo = scan(images).photos[0]
    azimuth, elevation = sun_at(photo.time + timedelta(hours=5), photo.lat, photo.lon)
    found = report["suns"][0]
    print(f"sun found {found}, at the photos' time {azimuth:.1f}°/{elevation:.1f}°")
    assert abs((found[0] - azimuth + 180) % 360 - 180) <= 15
    assert abs(found[1] - elevation) <= 10
    assert report["pixels_changed"] == 0
