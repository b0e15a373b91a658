"""Quick mode end to end: accuracy against the simulator's truth, the output contract, bad input."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import rasterio

from aeromap.camera import load_cameras
from aeromap.errors import InputError
from aeromap.geodesy import site_crs
from aeromap.photos import scan
from aeromap.pipeline import MapConfig, Mode, run_map
from aeromap.poses import poses_from_tags, takeoff_height
from aeromap.quality import ground_displacement, measure_offsets
from tests.conftest import SMALL_SURVEY, map_in_process, shared


@pytest.fixture(scope="module")
def quick_map(small_survey, tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    return out, run_map(small_survey / "images", out, MapConfig(mode=Mode.QUICK))


def tag_noise_displacement(survey) -> float:
    """RMS ground error (m) that the tag noise alone causes: the bound quick mode can reach."""
    photos = scan(survey / "images").photos
    crs = site_crs([p.lat for p in photos], [p.lon for p in photos])
    takeoff = takeoff_height(photos)
    _, truth = load_cameras(survey / "truth" / "poses.json")
    errors = [ground_displacement(truth[p.name][0], pose, truth[p.name][1], takeoff)
              for p, pose in zip(photos, poses_from_tags(photos, crs, takeoff))]
    return float(np.sqrt(np.mean(np.square(errors))))


def test_quick_map_is_within_the_tag_noise(quick_map, small_survey):
    out, _ = quick_map
    offsets = measure_offsets(out / "orthophoto.tif", small_survey / "truth" / "ortho.tif", block=128)
    allowed = tag_noise_displacement(small_survey)
    print(f"quick mode RMSE {offsets.rmse_m:.2f} m, tag noise allows {allowed:.2f} m")
    assert len(offsets.shifts) >= 10
    assert offsets.rmse_m <= 1.25 * allowed
    assert offsets.rmse_m > 0.05     # the tags are noisy: a perfect map would mean we cheated


def test_truth_poses_over_the_dsm_are_exact(small_survey, tmp_path):
    truth = small_survey / "truth"
    config = MapConfig(mode=Mode.QUICK, cameras=truth / "poses.json", dem=truth / "dsm.tif")
    report = run_map(small_survey / "images", tmp_path, config)
    offsets = measure_offsets(tmp_path / "orthophoto.tif", small_survey / "truth" / "ortho.tif", block=128)
    print(f"truth poses: RMSE {offsets.rmse_m * 100:.2f} cm = {offsets.rmse_m / SMALL_SURVEY.gsd:.3f} GSD")
    assert len(offsets.shifts) >= 10
    assert offsets.rmse_m <= 0.5 * SMALL_SURVEY.gsd
    assert report["gsd_m"] == pytest.approx(SMALL_SURVEY.gsd, rel=0.1)


def test_outputs_follow_the_contract(quick_map):
    out, report = quick_map
    with rasterio.open(out / "orthophoto.tif") as src:
        assert src.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        assert src.count == 4 and src.dtypes[0] == "uint8" and src.overviews(1)
        assert src.crs.to_epsg() == 32632
        assert src.colorinterp[3].name == "alpha"
        alpha = src.read(4, out_shape=(src.height // 8, src.width // 8))
        assert 0.5 < (alpha > 0).mean() < 1.0
        assert list(src.bounds) == pytest.approx(report["extent"])
    with rasterio.open(out / "dtm.tif") as dtm:
        assert dtm.dtypes[0] == "float32" and dtm.crs.to_epsg() == 32632
    cameras = json.loads((out / "cameras.json").read_text())
    assert cameras["crs"] == "EPSG:32632" and len(cameras["images"]) == 8
    assert set(cameras["images"][0]["camera"]) >= {"width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"}
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["photos_total"] == 8 and on_disk["photos_used"] == 8 and on_disk["photos_rejected"] == []
    assert set(on_disk["stages"]) == {"photos", "poses", "terrain", "ortho"}
    assert all({"seconds", "peak_mb"} <= set(s) for s in on_disk["stages"].values())
    assert on_disk["gsd_m"] == pytest.approx(SMALL_SURVEY.gsd, rel=0.1)


def test_window_size_does_not_change_the_mosaic(small_survey, tmp_path):
    a = run_map(small_survey / "images", tmp_path / "a", MapConfig(mode=Mode.QUICK, resolution=0.2, block=1024))
    b = run_map(small_survey / "images", tmp_path / "b", MapConfig(mode=Mode.QUICK, resolution=0.2, block=96, cache_mb=1))
    assert a["stages"]["ortho"]["windows"] == 1 and b["stages"]["ortho"]["windows"] > 20
    with rasterio.open(tmp_path / "a" / "orthophoto.tif") as ra, rasterio.open(tmp_path / "b" / "orthophoto.tif") as rb:
        np.testing.assert_array_equal(ra.read(), rb.read())


def test_bad_photos_are_reported_and_the_rest_mapped(small_survey, tmp_path):
    folder = tmp_path / "card"
    shutil.copytree(small_survey / "images", folder)
    (folder / "EMPTY.JPG").write_bytes(b"")
    (folder / "NOTES.JPG").write_text("not a photo")
    good = (folder / "SIM_0001.JPG").read_bytes()
    (folder / "TRUNCATED.JPG").write_bytes(good[: len(good) // 2])
    from PIL import Image
    Image.new("RGB", (800, 600), (90, 120, 60)).save(folder / "NOGPS.JPG")
    report = run_map(folder, tmp_path / "out", MapConfig(mode=Mode.QUICK, resolution=0.25))
    reasons = {r["image"]: r["reason"] for r in report["photos_rejected"]}
    assert set(reasons) == {"EMPTY.JPG", "NOTES.JPG", "TRUNCATED.JPG", "NOGPS.JPG"}
    assert "empty" in reasons["EMPTY.JPG"] and "GPS" in reasons["NOGPS.JPG"]
    assert "truncated" in reasons["TRUNCATED.JPG"]
    assert report["photos_used"] == 8 and report["photos_total"] == 12
    assert (tmp_path / "out" / "orthophoto.tif").exists()


def test_a_photo_that_cannot_be_decoded_is_rejected_not_fatal(small_survey, tmp_path):
    folder = tmp_path / "card"
    shutil.copytree(small_survey / "images", folder)
    data = bytearray((folder / "SIM_0003.JPG").read_bytes())
    sof = data.find(b"\xff\xc0")
    data[sof:sof + 2] = b"\xff\xc3"     # claims lossless coding: the header reads, the pixels do not
    (folder / "SIM_0003.JPG").write_bytes(bytes(data))
    report = run_map(folder, tmp_path / "out", MapConfig(mode=Mode.QUICK, resolution=0.25))
    assert report["photos_rejected"] == [{"image": "SIM_0003.JPG", "reason": "cannot decode the image"}]
    assert report["photos_used"] == 7
    cameras = json.loads((tmp_path / "out" / "cameras.json").read_text())
    assert "SIM_0003.JPG" not in {c["image"] for c in cameras["images"]}


def test_clear_errors_for_unusable_input(small_survey, tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no JPEG or TIFF photos"):
        run_map(tmp_path / "empty", tmp_path / "out")
    with pytest.raises(InputError, match="DEM file not found"):
        run_map(small_survey / "images", tmp_path / "out", MapConfig(mode=Mode.QUICK, dem=tmp_path / "missing.tif"))
    with pytest.raises(InputError, match="--resolution must be positive"):
        run_map(small_survey / "images", tmp_path / "out", MapConfig(mode=Mode.QUICK, resolution=-1.0))


def test_a_failed_run_leaves_a_report(small_survey, tmp_path):
    far = tmp_path / "far.tif"
    from aeromap.rasters import Grid, write_heights
    grid = Grid.covering("EPSG:32632", (100000, 100000, 100100, 100100), 10.0)
    write_heights(far, np.full(grid.shape, 420.0), grid)
    with pytest.raises(InputError, match="does not cover"):
        run_map(small_survey / "images", tmp_path / "out", MapConfig(mode=Mode.QUICK, dem=far))
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert "does not cover" in report["error"]
    assert report["stages"]["photos"]["read"] == 8 and "terrain" in report["stages"]


@pytest.mark.needs_shared_data
@pytest.mark.slow
def test_brighton_quick_map_overlaps_nodeodm(tmp_path):
    images = shared("brighton_beach_dji", "images")
    reference = shared("brighton_beach_dji", "reference_nodeodm", "odm_orthophoto", "odm_orthophoto.tif")
    report = run_map(images, tmp_path, MapConfig(mode=Mode.QUICK, resolution=0.1))
    assert report["photos_used"] == 18 and report["crs"] == "EPSG:32615"
    assert report["gsd_m"] == pytest.approx(0.0178, abs=0.001)   # 39.8 m / 2222 px
    with rasterio.open(tmp_path / "orthophoto.tif") as ours, rasterio.open(reference) as ref:
        assert ours.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG" and ours.crs.to_epsg() == 32615
        a, b = ours.bounds, ref.bounds
        overlap = max(0, min(a.right, b.right) - max(a.left, b.left)) * max(0, min(a.top, b.top) - max(a.bottom, b.bottom))
        assert overlap >= 0.95 * (b.right - b.left) * (b.top - b.bottom)
    offsets = measure_offsets(tmp_path / "orthophoto.tif", reference, res=0.5, block=32)
    print(f"Brighton quick vs NodeODM: {offsets.to_dict()}")
    assert offsets.rmse_m < 5.0      # GPS/IMU tags only: metres, not tens of metres


@pytest.mark.slow
def test_memory_does_not_grow_with_the_mosaic(small_survey, tmp_path):
    """16× the output pixels, the same peak memory (each run in a fresh process)."""
    reports = {}
    for res in (0.04, 0.01):
        reports[res] = map_in_process(small_survey / "images", tmp_path / str(res), res, "--mode", "quick")["ortho"]
    raw_growth_mb = (reports[0.01]["pixels"] - reports[0.04]["pixels"]) * 4 / 1e6
    growth_mb = reports[0.01]["peak_mb"] - reports[0.04]["peak_mb"]
    print(f"mosaic {raw_growth_mb:.0f} MB larger, peak memory {growth_mb:+.0f} MB")
    assert raw_growth_mb > 300
    assert growth_mb < 0.2 * raw_growth_mb


# --------------------------------------------------------------------------- resume


def test_resume_with_nothing_changed_reruns_nothing(small_survey, tmp_path):
    truth = small_survey / "truth"
    config = MapConfig(mode=Mode.QUICK, cameras=truth / "poses.json", dem=truth / "dtm.tif", resolution=0.2)
    run_map(small_survey / "images", tmp_path, config)
    again = run_map(small_survey / "images", tmp_path, replace(config, resume=True))
    assert again["stages"]["terrain"]["resumed"] and again["stages"]["ortho"]["resumed"]


def test_resume_with_another_dem_reruns_the_terrain_and_the_ortho(small_survey, tmp_path, caplog):
    truth = small_survey / "truth"
    config = MapConfig(mode=Mode.QUICK, cameras=truth / "poses.json", dem=truth / "dtm.tif", resolution=0.2)
    first = run_map(small_survey / "images", tmp_path, config)
    config = replace(config, dem=truth / "dsm.tif", resume=True)
    changed = run_map(small_survey / "images", tmp_path, config)
    assert not changed["stages"]["terrain"].get("resumed") and not changed["stages"]["ortho"].get("resumed")
    assert "stage terrain runs again, its inputs changed (dem)" in caplog.text
    assert first["stages"]["terrain"]["source"].endswith("dtm.tif")
    assert changed["stages"]["terrain"]["source"].endswith("dsm.tif")
    # a new resolution: a new ortho; a photo less: everything from the poses on
    finer = run_map(small_survey / "images", tmp_path, replace(config, resolution=0.25))
    assert finer["resolution_m"] == 0.25 and not finer["stages"]["ortho"].get("resumed")
    images = tmp_path / "images"
    shutil.copytree(small_survey / "images", images)
    sorted(images.iterdir())[0].unlink()
    fewer = run_map(images, tmp_path, replace(config, resolution=0.25))
    assert fewer["photos_total"] == 7 and not fewer["stages"]["terrain"].get("resumed")
