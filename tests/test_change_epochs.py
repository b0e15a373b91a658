"""Change between aeromap's own maps of one simulated site on two and three dates: shadows fall
elsewhere, cars move, the light and the flight lines differ, and the maps are GPS-placed."""

import json

import pytest
from click.testing import CliRunner

from aeromap.cli import main
from aeromap.epochs import simulate_epoch
from aeromap.judge import change_scores, lasting_changes
from aeromap.pipeline import MapConfig, Mode, run_map
from aeromap.simulate import SurveySpec, simulate

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """t0 (sun from the south-east, 8 cars), t1 (6 changes, another sun), t2 (t1 again, no new
    change: only the cars, the sun and the flight differ), each mapped as a true orthophoto
    (what a user comparing buildings on two dates maps: each roof on its footprint)."""
    root = tmp_path_factory.mktemp("epochs")
    simulate(root / "t0", SurveySpec(seed=10, lines=3, photos_per_line=8, image_width=800, image_height=600,
                                     sun=(135.0, 40.0), vehicles=8))
    simulate_epoch(root / "t1", root / "t0", changes=6, seed=11)
    simulate_epoch(root / "t2", root / "t1", changes=0, seed=12)
    for epoch in ("t0", "t1", "t2"):
        run_map(root / epoch / "images", root / epoch / "map", MapConfig(mode=Mode.TRUE))
    return root


def _change(*args) -> None:
    result = CliRunner().invoke(main, ["change", *map(str, args), "--quiet"])
    assert result.exit_code == 0, result.output


def test_two_maps_of_one_site(site, tmp_path):
    _change(site / "t0" / "map", site / "t1" / "map", "-o", tmp_path)
    s = change_scores(tmp_path / "change.tif", site / "t1" / "truth" / "changes.tif",
                      (site / "t0" / "truth" / "shadow.tif", site / "t1" / "truth" / "shadow.tif"))
    print(f"two epochs: {json.dumps({k: round(v, 3) for k, v in s.items()})}")
    assert s["shadow_share"] < 0.05          # the DSMs' cast shadows under the suns found
    assert s["f1"] >= 0.4                    # today 0.44 (the aim: 0.8)
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["georeferenced"] and report["inputs"][0].endswith("orthophoto.tif")
    for (azimuth, _), epoch in zip(report["suns"], ("t0", "t1")):
        truth = json.loads((site / epoch / "truth" / "survey.json").read_text())["spec"]["sun"][0]
        assert abs((azimuth - truth + 180) % 360 - 180) < 15         # found from each map alone


def test_three_epochs_halve_the_false_changes(site, tmp_path):
    _change(site / "t0" / "map", site / "t1" / "map", "-o", tmp_path / "pair")
    _change(site / "t0" / "map", site / "t1" / "map", site / "t2" / "map", "-o", tmp_path / "three")
    pair = change_scores(tmp_path / "pair" / "change.tif", site / "t1" / "truth" / "changes.tif")
    lasting = lasting_changes([site / e for e in ("t0", "t1", "t2")], tmp_path / "lasting.tif")
    three = change_scores(tmp_path / "three" / "change.tif", lasting)   # t1's cars left again: not lasting
    print(f"false changes: pair {pair['fp']} cells, three epochs {three['fp']}; F1 {pair['f1']:.3f}, {three['f1']:.3f}")
    assert three["fp"] <= 0.5 * pair["fp"]               # today 0.43 ×
    assert three["recall"] >= 0.95 * pair["recall"]       # what lasted is still found (today 0.77 against 0.75)
