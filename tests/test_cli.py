"""The command line: exit codes and messages, run through click's runner."""

import json

import pytest
from click.testing import CliRunner

from aeromap.cli import main
from tests.conftest import SMALL_SURVEY


@pytest.fixture()
def runner():
    return CliRunner()


def test_photos_json(runner, small_survey):
    result = runner.invoke(main, ["photos", str(small_survey / "images"), "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert len(data["photos"]) == 8 and data["rejected"] == []
    first = data["photos"][0]
    assert first["gimbal"]["pitch"] == pytest.approx(-90, abs=6) and first["thermal"] is False


def test_photos_table_names_skipped_files(runner, small_survey, tmp_path):
    (tmp_path / "BROKEN.JPG").write_bytes(b"")
    (tmp_path / "A.JPG").write_bytes((small_survey / "images" / "SIM_0001.JPG").read_bytes())
    result = runner.invoke(main, ["photos", str(tmp_path)])
    assert result.exit_code == 0
    assert "A.JPG" in result.stdout and "BROKEN.JPG" in result.stderr and "empty" in result.stderr


def test_map_writes_outputs_and_summary(runner, small_survey, tmp_path):
    result = runner.invoke(main, ["map", str(small_survey / "images"), "-o", str(tmp_path), "--quiet",
                                  "--resolution", "0.25", "--mode", "quick"])
    assert result.exit_code == 0, result.output
    assert "orthophoto.tif" in result.stdout and "8 used of 8" in result.stdout
    assert {"orthophoto.tif", "dtm.tif", "cameras.json", "report.json"} <= {p.name for p in tmp_path.iterdir()}


@pytest.mark.parametrize("args, message", [
    (["map", "{missing}", "-o", "{out}"], "not a folder"),
    (["map", "{empty}", "-o", "{out}"], "no JPEG or TIFF photos"),
    (["map", "{images}", "-o", "{out}", "--dem", "{missing}"], "DEM file not found"),
    (["photos", "{missing}"], "not a folder"),
])
def test_errors_are_one_clear_line(runner, small_survey, tmp_path, args, message):
    (tmp_path / "empty").mkdir()
    paths = {"missing": tmp_path / "nope", "empty": tmp_path / "empty", "out": tmp_path / "out",
             "images": small_survey / "images"}
    result = runner.invoke(main, [a.format(**paths) for a in args])
    assert result.exit_code == 1
    assert message in result.stderr
    assert "Traceback" not in result.output
    assert len(result.stderr.strip().splitlines()) == 1


def test_ground_height_needed_without_relative_altitude(runner, small_survey, tmp_path):
    from PIL import Image
    for name in ("SIM_0001.JPG", "SIM_0002.JPG"):
        with Image.open(small_survey / "images" / name) as im:   # keep EXIF GPS, drop the XMP
            im.save(tmp_path / name, exif=im.getexif())
    result = runner.invoke(main, ["map", str(tmp_path), "-o", str(tmp_path / "out"), "--mode", "quick"])
    assert result.exit_code == 1 and "--ground-height" in result.stderr
    result = runner.invoke(main, ["map", str(tmp_path), "-o", str(tmp_path / "out"), "--quiet",
                                  "--ground-height", "420", "--resolution", "0.3", "--mode", "quick"])
    assert result.exit_code == 0, result.output


@pytest.mark.slow
def test_demo_runs_and_reports_its_distance_from_the_truth(runner, tmp_path, monkeypatch):
    """The demo's wiring (render, map, judge, publish), on the tests' small survey."""
    import aeromap.simulate

    monkeypatch.setattr(aeromap.simulate, "SurveySpec", lambda seed: SMALL_SURVEY)
    result = runner.invoke(main, ["demo", str(tmp_path / "demo")])
    assert result.exit_code == 0, result.output
    assert "distance from the truth: RMSE" in result.stdout
    assert (tmp_path / "demo" / "map" / "orthophoto.tif").exists()
    assert "web map: open" in result.stdout and (tmp_path / "demo" / "web" / "index.html").exists()
    assert any((tmp_path / "demo" / "web" / "hillshade").glob("*/*/*.png"))


def test_a_dem_that_misses_the_photos_or_lacks_a_crs(runner, small_survey, tmp_path):
    import numpy as np
    import rasterio
    from rasterio.transform import from_origin

    profile = dict(driver="GTiff", width=10, height=10, count=1, dtype="float32")
    with rasterio.open(tmp_path / "far.tif", "w", crs="EPSG:32632", transform=from_origin(100000, 100000, 1, 1),
                       **profile) as dst:
        dst.write(np.full((1, 10, 10), 420, np.float32))
    with rasterio.open(tmp_path / "nocrs.tif", "w", transform=from_origin(0, 10, 1, 1), **profile) as dst:
        dst.write(np.zeros((1, 10, 10), np.float32))
    images = str(small_survey / "images")
    result = runner.invoke(main, ["map", images, "-o", str(tmp_path / "a"), "--dem", str(tmp_path / "far.tif"),
                                  "--mode", "quick"])
    assert result.exit_code == 1 and "does not cover the photos" in result.stderr
    result = runner.invoke(main, ["map", images, "-o", str(tmp_path / "b"), "--dem", str(tmp_path / "nocrs.tif"),
                                  "--mode", "quick"])
    assert result.exit_code == 1 and "nocrs.tif: the DEM has no CRS" in result.stderr


def test_sort_copies_then_keeps(runner, small_survey, tmp_path):
    dest = tmp_path / "sorted"
    result = runner.invoke(main, ["sort", str(small_survey / "images"), "-o", str(dest), "--quiet"])
    assert result.exit_code == 0, result.output
    assert "2026-06-01_flight1_plot1: 8 photos" in result.stdout and "8 copied" in result.stdout
    assert len(list(dest.glob("*/rgb/SIM_*.JPG"))) == 8 and (dest / "manifest.csv").exists()
    again = runner.invoke(main, ["sort", str(small_survey / "images"), "-o", str(dest), "--quiet"])
    assert again.exit_code == 0 and "8 kept" in again.stdout
    missing = runner.invoke(main, ["sort", str(tmp_path / "nope"), "-o", str(dest)])
    assert missing.exit_code == 1 and "nope" in missing.stderr
