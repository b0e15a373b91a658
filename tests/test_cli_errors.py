"""Every error is one line: a bad option or input of any command gives one "Error: …" line on
stderr naming what is at fault, and exit code 1 (click's own usage errors included).

Each case fails before any heavy work: no mapping, no rendering beyond a two-photo survey.
"""

import json
import warnings

import numpy as np
import pytest
import rasterio
from click.testing import CliRunner
from rasterio.transform import from_origin

from aeromap.cli import main
from aeromap.simulate import SurveySpec, simulate

#: Two photos of 160 × 120 px over a bare scene: renders in about a second.
TINY_SURVEY = SurveySpec(seed=1, lines=1, photos_per_line=2, image_width=160, image_height=120, buildings=0,
                         trees=0, texture_res=0.25, dsm_res=0.5)


@pytest.fixture(scope="module")
def paths(tmp_path_factory) -> dict:
    """The inputs the cases refer to as {name}: good and bad files and folders."""
    root = tmp_path_factory.mktemp("inputs")
    (root / "empty").mkdir()
    (root / "text.txt").write_text("not an image\n")
    rgb = np.random.default_rng(0).integers(0, 255, (3, 64, 64), dtype=np.uint8)
    profile = {"driver": "GTiff", "width": 64, "height": 64, "count": 3, "dtype": "uint8"}
    with rasterio.open(root / "ortho.tif", "w", **profile, crs="EPSG:32632",
                       transform=from_origin(500000, 5200000, 0.1, 0.1)) as dst:
        dst.write(rgb)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
        with rasterio.open(root / "nocrs.tif", "w", **profile) as dst:
            dst.write(rgb)
    ring = [[9.9, 47.0], [9.902, 47.0], [9.902, 47.002], [9.9, 47.002], [9.9, 47.0]]
    (root / "area.geojson").write_text(json.dumps({"type": "Polygon", "coordinates": [ring]}))
    (root / "bad.geojson").write_text("{not json")
    simulate(root / "survey", TINY_SURVEY)
    return {"nope": root / "nope", "empty": root / "empty", "text": root / "text.txt", "ortho": root / "ortho.tif",
            "nocrs": root / "nocrs.tif", "area": root / "area.geojson", "bad": root / "bad.geojson",
            "photos": root / "survey" / "images", "out": root / "out"}


CASES = [
    # (command line, what the message must name)
    ("--bogus", "--bogus"),
    ("nosuch", "nosuch"),
    ("photos {nope}", "nope"),
    ("photos {text}", "text.txt"),
    ("photos {empty}", "empty"),
    ("photos {photos} --bogus", "--bogus"),
    ("sort {nope} -o {out}/s", "nope"),
    ("sort {photos}", "--out"),
    ("sort {photos} -o {text}", "text.txt"),
    ("sort {photos} -o {out}/s --gap 0", "gap"),
    ("sort {photos} -o {out}/s --gap abc", "--gap"),
    ("sort {photos} -o {out}/s --plots {bad}", "bad.geojson"),
    ("simulate {out}/sim --lines 0", "lines=0"),
    ("simulate {out}/sim --lines abc", "--lines"),
    ("simulate {out}/sim --photos-per-line 0", "photos_per_line=0"),
    ("simulate {out}/sim --altitude 0", "altitude=0"),
    ("simulate {out}/sim --buildings -1", "buildings=-1"),
    ("simulate {out}/sim --building-height 5 3", "building_height=(5.0, 3.0)"),
    ("simulate {out}/sim --seed -1", "seed=-1"),
    ("simulate {out}/sim --lines 3000", "fewer lines"),
    ("simulate-panel {out}/panel --digits 0", "digits=0"),
    ("simulate-panel {out}/panel --periods 0", "periods=0"),
    ("simulate-panel {out}/panel --frames-per-period -1", "frames_per_period=-1"),
    ("simulate-panel {out}/panel --seed -1", "seed=-1"),
    ("simulate-panel {out}/panel --display oled", "--display"),
    ("map {nope} -o {out}/map", "nope"),
    ("map {photos}", "--out"),
    ("map {photos} -o {out}/map --resolution 0", "--resolution"),
    ("map {photos} -o {out}/map --resolution nan", "--resolution"),
    ("map {photos} -o {out}/map --mode quick --quiet --resolution 0.0001", "--resolution"),
    ("map {photos} -o {out}/map --ground-height inf", "--ground-height"),
    ("map {photos} -o {out}/map --takeoff-height nan", "--takeoff-height"),
    ("map {photos} -o {out}/map --mode bogus", "--mode"),
    ("map {photos} -o {out}/map --dem {nope}", "nope"),
    ("map {photos} -o {out}/map --cameras {empty}", "empty"),
    ("map {photos} -o {out}/map --dsm {ortho}", "--dsm"),
    ("map {photos} -o {out}/map --workers 0", "workers"),
    ("map {photos} -o {out}/map --scheduler bogus", "bogus"),
    ("change {ortho} -o {out}/change", "two images"),
    ("change {ortho} {nope} -o {out}/change", "nope"),
    ("change {ortho} {text} -o {out}/change", "text.txt"),
    ("change {ortho} {ortho} -o {out}/change --h 0", "h=0"),
    ("change {ortho} {ortho} -o {out}/change --h 1000", "h=1000"),
    ("change {ortho} {ortho} -o {out}/change --k 1", "k=1"),
    ("change {ortho} {ortho} -o {out}/change --k 100000", "k=100000"),
    ("change {ortho} {ortho} -o {out}/change --min-area -1", "min_area_px=-1"),
    ("change {ortho} {ortho} -o {out}/change --method bogus", "--method"),
    ("plan {area} -o {out}/plan --gsd 2", "--camera"),
    ("plan {area} -o {out}/plan --camera FC300S", "--altitude"),
    ("plan {area} -o {out}/plan --camera BOGUS --gsd 2", "BOGUS"),
    ("plan {area} -o {out}/plan --camera FC300S --gsd 0", "GSD"),
    ("plan {area} -o {out}/plan --camera FC300S --altitude -5", "altitude"),
    ("plan {area} -o {out}/plan --camera FC300S --altitude 1e-6", "altitude"),
    ("plan {area} -o {out}/plan --camera FC300S --gsd 2 --front 1", "front"),
    ("plan {area} -o {out}/plan --camera FC300S --gsd 2 --speed 0", "speed"),
    ("plan {area} -o {out}/plan --camera FC300S --gsd 2 --battery 0", "battery"),
    ("plan {area} -o {out}/plan --camera FC300S --gsd 2 --reserve 1", "reserve"),
    ("plan {area} -o {out}/plan --sensor 0 --focal 4 --image 4000x3000 --gsd 2", "sensor"),
    ("plan {area} -o {out}/plan --sensor 6 --focal 4 --image 4000 --gsd 2", "--image"),
    ("plan {area} -o {out}/plan --sensor 6 --focal 4 --image 0x3000 --gsd 2", "image size"),
    ("plan {nope} -o {out}/plan --camera FC300S --gsd 2", "nope"),
    ("plan {empty} -o {out}/plan --camera FC300S --gsd 2", "empty"),
    ("plan {bad} -o {out}/plan --camera FC300S --gsd 2", "bad.geojson"),
    ("coverage {nope}", "nope"),
    ("coverage {text}", "text.txt"),
    ("coverage {photos} --area {bad}", "bad.geojson"),
    ("coverage {photos} --ground-height 1e9", "--ground-height"),
    ("coverage {photos} --ground-height abc", "--ground-height"),
    ("digits {nope}", "nope"),
    ("digits {empty}", "empty"),
    ("digits", "INPUTS"),
    ("digits {ortho} --color purple", "purple"),
    ("digits {ortho} --mode bogus", "--mode"),
    ("tiles {nope} -o {out}/tiles", "nope"),
    ("tiles {text} -o {out}/tiles", "text.txt"),
    ("tiles {nocrs} -o {out}/tiles", "nocrs.tif"),
    ("tiles {ortho} -o {out}/tiles --dem {nope}", "nope"),
    ("tiles {ortho} -o {out}/tiles --dem {text}", "text.txt"),
    ("tiles {ortho} -o {out}/tiles --change {nope}", "nope"),
    ("tiles {ortho} -o {out}/tiles --format gif", "--format"),
    ("tiles {ortho}", "--out"),
    ("live {nope} -o {out}/live --idle-exit 0", "nope"),
    ("live {empty} -o {out}/live --idle-exit 0 --zoom -1", "--zoom"),
    ("live {empty} -o {out}/live --idle-exit 0 --zoom 99", "--zoom"),
    ("live {empty} -o {out}/live --idle-exit -1", "--idle-exit"),
    ("live {empty} -o {out}/live --idle-exit 0 --dem {nope}", "nope"),
    ("live {empty} -o {out}/live --idle-exit 0 --dem {text}", "text.txt"),
    ("live {empty} -o {out}/live --idle-exit 0 --dem {nocrs}", "nocrs.tif"),
    ("demo {out}/demo --seed -1", "seed=-1"),
    ("demo {out}/demo --seed abc", "--seed"),
]


@pytest.mark.parametrize("line, names", CASES, ids=[line for line, _ in CASES])
def test_a_bad_option_is_one_line_and_exit_code_1(paths, line, names):
    args = [arg.format(**paths) for arg in line.split()]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 1, (result.exception, result.stderr)
    assert isinstance(result.exception, SystemExit), result.exception       # not an uncaught exception
    assert "Traceback" not in result.stdout + result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].strip(), result.stderr
    assert lines[0].startswith("Error: ")
    assert names in lines[0]


def test_help_and_version_are_unchanged():
    runner = CliRunner()
    assert runner.invoke(main, ["--help"]).exit_code == 0
    assert runner.invoke(main, ["map", "--help"]).exit_code == 0
    assert "version" in runner.invoke(main, ["--version"]).stdout
