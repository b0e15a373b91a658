import json

import numpy as np
import pytest
import rasterio
from PIL import Image

from aeromap.camera import load_cameras
from aeromap.errors import InputError
from aeromap.photos import scan
from aeromap.simulate import SurveySpec, covering, flight_stations, simulate
from tests.conftest import SMALL_SURVEY


def test_survey_layout_and_truth(small_survey):
    names = sorted(p.name for p in (small_survey / "images").iterdir())
    assert names == [f"SIM_{i:04d}.JPG" for i in range(1, 9)]
    crs, frames = load_cameras(small_survey / "truth" / "poses.json")
    assert crs == "EPSG:32632" and sorted(frames) == names
    for name in ("dsm.tif", "dtm.tif", "ortho.tif"):
        with rasterio.open(small_survey / "truth" / name) as src:
            assert src.crs.to_epsg() == 32632
    with rasterio.open(small_survey / "truth" / "dsm.tif") as dsm, \
            rasterio.open(small_survey / "truth" / "dtm.tif") as dtm:
        rise = dsm.read(1) - dtm.read(1)
    assert rise.min() >= 0 and rise.max() >= SMALL_SURVEY.building_height[0]   # buildings stand on the terrain


def test_tags_carry_the_stated_noise(small_survey):
    _, truth = load_cameras(small_survey / "truth" / "poses.json")
    photos = scan(small_survey / "images").photos
    assert all(p.gimbal is not None and p.relative_alt is not None for p in photos)
    tags = json.loads((small_survey / "truth" / "tags.json").read_text())
    errors = np.array([np.subtract(t["tag_attitude"], t["attitude"]) for t in tags])
    assert 0.3 < errors.std() < 3.0           # σ = 1.5° on 24 angles
    cam = truth[photos[0].name][0]
    assert photos[0].camera().fx == pytest.approx(cam.fx)
    assert (photos[0].width, photos[0].height) == (800, 600)


@pytest.mark.slow
def test_same_seed_same_survey(tmp_path, small_survey):
    spec = SurveySpec(**{**SMALL_SURVEY.__dict__, "lines": 1, "photos_per_line": 2})
    a, b = simulate(tmp_path / "a", spec), simulate(tmp_path / "b", spec)
    assert a == b
    img_a = np.asarray(Image.open(tmp_path / "a" / "images" / "SIM_0002.JPG"))
    img_b = np.asarray(Image.open(tmp_path / "b" / "images" / "SIM_0002.JPG"))
    np.testing.assert_array_equal(img_a, img_b)
    other = simulate(tmp_path / "c", SurveySpec(**{**spec.__dict__, "seed": 99}))
    assert other["takeoff_height"] != a["takeoff_height"]


@pytest.mark.parametrize("area", [(1300.0, 800.0), (80.0, 60.0), (150.0, 300.0)])
def test_an_area_is_covered_by_the_fewest_lines_and_photos(area):
    spec = covering(SurveySpec(image_width=1200, image_height=900), *area)
    across, along = spec.footprint
    _, stations = flight_stations(spec)
    reach = stations[:, :2].max(axis=0) - stations[:, :2].min(axis=0) + (across, along)
    assert np.all(reach >= np.array(area) - 1e-6)                  # the footprints reach across it
    spacing = np.array([across * (1 - spec.side_overlap), along * (1 - spec.front_overlap)])
    assert np.all(reach - spacing < np.array(area))               # one line or photo fewer would not


def test_an_area_must_be_positive():
    with pytest.raises(InputError, match="area"):
        covering(SurveySpec(), 0.0, 100.0)
