"""True orthophotos (``--mode true``) of a simulated town with tall buildings, judged against the
simulator's truth, beside full mode and orthority over the same DSM; and ODM's DJI test frames
over their DSM."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from skimage import measure

from aeromap.errors import InputError
from aeromap.judge import SurveyTruth
from aeromap.pipeline import MapConfig, Mode, run_map
from aeromap.simulate import SurveySpec
from aeromap.terrain import Terrain
from tests.conftest import shared

#: A town of 30 photos mapped in several modes, and real data: all of it takes minutes.
pytestmark = pytest.mark.slow

#: 30 photos from 60 m over 14 buildings 15–30 m tall: a quarter to half the flight height.
TOWN = SurveySpec(building_height=(15.0, 30.0))


@pytest.fixture(scope="module")
def town(rendered) -> Path:
    return rendered(TOWN)


def _map(town: Path, out: Path, mode: Mode, **options) -> dict:
    """``aeromap map`` on the true cameras (the judged part is the orthophoto, not the poses)."""
    return run_map(town / "images", out, MapConfig(mode=mode, cameras=town / "truth" / "poses.json", **options))


@pytest.fixture(scope="module")
def true_map(town, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("true")
    return out / "orthophoto.tif", _map(town, out, Mode.TRUE, dsm=town / "truth" / "dsm.tif")


@pytest.fixture(scope="module")
def truth(town, true_map) -> SurveyTruth:
    return SurveyTruth.on(town, true_map[0])


def test_true_orthophoto_has_no_ghosts_and_true_roofs(true_map, truth, measured):
    got = truth.score(true_map[0])
    measured("true orthophoto of the simulated town (truth DSM): " + _line(got))
    assert got["ghost_share"] <= 0.01
    assert got["roofs_judged"] >= 4 and got["roof_shift_max_gsd"] <= 2.0
    assert got["ground_rmse_gsd"] <= 1.5 and got["roof_rmse_gsd"] <= 1.5 and got["roof_blocks"] >= 30
    assert got["unseen_filled_share"] <= 0.01               # what no photo sees is left no-data


def test_the_report_counts_the_blind_spots(true_map, truth):
    occlusion = true_map[1]["occlusion"]
    pixel = truth.grid.res ** 2
    assert occlusion["occluded_area_m2"] == pytest.approx(truth.occluded.sum() * pixel, rel=0.1)
    assert occlusion["unseen_area_m2"] == pytest.approx(truth.unseen.sum() * pixel, rel=0.25)
    assert occlusion["unseen_regions"] >= measure.label(truth.unseen & ~truth.walls).max() // 4 > 0
    assert 1 < occlusion["photos_hiding_mean"] < 10
    assert sum(occlusion["hidden_m2_by_photo"].values()) >= occlusion["occluded_area_m2"]
    places = json.loads((true_map[0].parent / "unseen.geojson").read_text())["features"]
    assert len(places) == occlusion["unseen_regions"]
    assert sum(f["properties"]["area_m2"] for f in places) == pytest.approx(occlusion["unseen_area_m2"], rel=1e-3)
    lon, lat = np.array(places[0]["geometry"]["coordinates"][0]).T
    assert abs(lat - TOWN.lat).max() < 0.01 and abs(lon - TOWN.lon).max() < 0.01


def test_full_mode_and_orthority_over_the_dsm_leave_ghosts(town, true_map, truth, tmp_path, measured):
    full = tmp_path / "full"
    _map(town, full, Mode.FULL, dem=town / "truth" / "dsm.tif")
    got = truth.score(full / "orthophoto.tif")
    measured("full mode over the same DSM:                      " + _line(got))
    assert got["ghost_share"] > 0.05                          # the roofs' ghosts on the ground they hide
    assert got["unseen_filled_share"] > 0.9
    pytest.importorskip("orthority", reason="orthority not installed (pip install --no-deps orthority)")
    from tests.peer_orthority import nearest_nadir_mosaic
    mosaic = nearest_nadir_mosaic(town / "images", town / "truth" / "poses.json", town / "truth" / "dsm.tif",
                                  truth.grid, tmp_path / "orthority")
    got = truth.score(mosaic)
    measured("orthority over the same DSM, nearest-nadir mosaic: " + _line(got))
    assert got["ghost_share"] > 0.05


def test_odm_dji_frames_over_their_dsm(tmp_path, measured):
    odm = shared("orthority_testdata", "odm")
    report = run_map(odm / "images", tmp_path, MapConfig(mode=Mode.TRUE, dsm=odm / "odm_dem" / "dsm.tif",
                                                         cameras=odm / "opensfm" / "reconstruction.json"))
    occlusion = report["occlusion"]
    measured(f"ODM DJI frames (4, gimbal -60°) over ODM's DSM: {occlusion['occluded_area_m2']:.0f} m² occluded "
             f"in {occlusion['photos_hiding_mean']:.2f} photos on average, {occlusion['unseen_area_m2']:.0f} m² "
             f"in {occlusion['unseen_regions']} places seen by none")
    assert report["photos_used"] == 4 and (tmp_path / "dsm.tif").exists()
    assert 0 < occlusion["unseen_area_m2"] < occlusion["occluded_area_m2"]
    assert all(v > 0 for v in occlusion["hidden_m2_by_photo"].values())   # oblique: each photo is blind somewhere
    stages = json.loads((tmp_path / "report.json").read_text())["stages"]
    assert stages["dsm"]["source"].endswith("dsm.tif")


def _line(score: dict) -> str:
    return (f"ghosts {100 * score['ghost_share']:.2f} % of the occluded area, roof outlines within "
            f"{score['roof_shift_max_gsd']:.2f} GSD ({score['roofs_judged']} roofs), offsets RMSE ground "
            f"{score['ground_rmse_gsd']:.2f} / roofs {score['roof_rmse_gsd']:.2f} GSD, "
            f"{100 * score['unseen_filled_share']:.1f} % of the unseen area filled")


def test_resume_reads_the_dsm_back_and_bad_options_are_refused(small_survey, tmp_path):
    truth = small_survey / "truth"
    config = MapConfig(mode=Mode.TRUE, dsm=truth / "dsm.tif", cameras=truth / "poses.json", resolution=0.2)
    first = run_map(small_survey / "images", tmp_path, config)
    again = run_map(small_survey / "images", tmp_path, replace(config, resume=True))
    assert again["stages"]["dsm"]["resumed"] and again["stages"]["ortho"]["resumed"]
    assert again["occlusion"] == first["occlusion"] and first["occlusion"]["occluded_area_m2"] > 0
    with pytest.raises(InputError, match="--dsm is for --mode true"):
        run_map(small_survey / "images", tmp_path / "quick", MapConfig(mode=Mode.QUICK, dsm=truth / "dsm.tif"))
    with pytest.raises(InputError, match="DSM file not found"):
        run_map(small_survey / "images", tmp_path / "missing", MapConfig(mode=Mode.TRUE, dsm=tmp_path / "no.tif"))


def test_without_a_dsm_one_is_matched_from_the_photos(small_survey, tmp_path):
    truth = small_survey / "truth"
    report = run_map(small_survey / "images", tmp_path, MapConfig(mode=Mode.TRUE, cameras=truth / "poses.json",
                                                                  resolution=0.2))
    stage = report["stages"]["dsm"]
    assert stage["source"] == "matched from the photos" and stage["pairs_matched"] >= 8
    matched = Terrain.from_dem(tmp_path / "dsm.tif", report["crs"])
    true = Terrain.from_dem(truth / "dsm.tif", report["crs"]).sample(matched.grid)
    error = np.abs(matched.heights - true)
    assert np.nanmedian(error) < 0.1
    assert report["occlusion"]["occluded_area_m2"] > 0
