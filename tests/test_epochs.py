"""Later epochs of a simulated site: the same scene with exact changes, another sun, another flight."""

import json

import cv2
import numpy as np
import pytest
import rasterio
from click.testing import CliRunner

from aeromap.cli import main
from aeromap.epochs import apply_edits, read_survey, simulate_epoch
from aeromap.errors import InputError
from aeromap.geodesy import lla_to_world, utm_crs
from aeromap.simulate import SurveySpec, box_footprint, crown_footprint, draw_layout, make_scene, simulate

SPEC = SurveySpec(seed=5, lines=2, photos_per_line=4, image_width=400, image_height=300, texture_res=0.1,
                  buildings=6, trees=25, vehicles=6, sun=(135.0, 40.0))
NON_VEHICLE = {"add_building", "remove_building", "plant_tree", "cut_tree", "plough"}


def read(path):
    with rasterio.open(path) as src:
        return src.read(), src.transform, src.crs, src.dtypes[0]


def rgb(path):
    return np.moveaxis(read(path)[0], 0, -1)


def band(path):
    return read(path)[0][0]


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    out = tmp_path_factory.mktemp("epochs") / "base"
    simulate(out, SPEC)
    return out


@pytest.fixture(scope="module")
def still(base):
    """An epoch with no changes under the base's sun: only the cars moved."""
    out = base.parent / "still"
    simulate_epoch(out, base, 0, seed=1, sun=SPEC.sun)
    return out


@pytest.fixture(scope="module")
def later(base):
    out = base.parent / "later"
    simulate_epoch(out, base, 6, seed=2)
    return out


def test_no_changes_same_sun_same_ortho_apart_from_the_cars(base, still):
    epoch = json.loads((still / "truth" / "epoch.json").read_text())
    assert {e["op"] for e in epoch["changes"]} <= {"remove_vehicle", "park_vehicle"}
    assert epoch["sun"] == list(SPEC.sun)
    left = {e["uid"] for e in epoch["changes"] if e["op"] == "remove_vehicle"}
    parked = [e["vehicle"] for e in epoch["changes"] if e["op"] == "park_vehicle"]
    layout = draw_layout(SPEC, tuple(read_survey(base)[0]["bounds"]), utm_crs(SPEC.lat, SPEC.lon))
    assert left == {v.uid for v in layout.vehicles} and len(left) == SPEC.vehicles and parked
    assert all(np.hypot(v.e - p["e"], v.n - p["n"]) > 4 for v in layout.vehicles for p in parked)   # all moved
    changed = band(still / "truth" / "changes.tif").astype(bool)
    cars = np.zeros_like(changed)
    for car in (*layout.vehicles, *apply_edits(layout, epoch["changes"]).vehicles):
        win, _, _, inside = box_footprint(layout.texture_grid, car)
        cars[win] |= inside
    np.testing.assert_array_equal(changed, cars)             # the truth: the cars' old and new places
    albedo_diff = np.any(rgb(base / "truth" / "albedo.tif") != rgb(still / "truth" / "albedo.tif"), axis=-1)
    assert albedo_diff.any() and not (albedo_diff & ~changed).any()
    # the shaded ortho: the same bit for bit but at the cars and their shadows (≤ 1.5 m / tan 40° beside)
    ortho_diff = np.any(rgb(base / "truth" / "ortho.tif") != rgb(still / "truth" / "ortho.tif"), axis=-1)
    near = cv2.dilate(changed.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (45, 45))) > 0
    assert ortho_diff.any() and not (ortho_diff & ~near).any()
    assert ortho_diff.sum() < 2 * changed.sum() + 50 * 45


def test_changes_lie_inside_the_truth_mask(base, later):
    epoch = json.loads((later / "truth" / "epoch.json").read_text())
    assert sum(n for op, n in epoch["counts"].items() if op in NON_VEHICLE) == 6
    changed = band(later / "truth" / "changes.tif").astype(bool)
    diff = np.any(rgb(base / "truth" / "albedo.tif") != rgb(later / "truth" / "albedo.tif"), axis=-1)
    assert not (diff & ~changed).any()                       # nothing changed outside the truth
    assert (changed & ~diff).sum() < 0.005 * changed.sum()   # and the truth is what changed
    # the DSM too: every cell whose height changed has its centre in the mask, give or take 0.6 m
    # (the texture is drawn at float32 world coordinates: its northings step by 0.5 m)
    dsm_a, transform, _, _ = read(base / "truth" / "dsm.tif")
    dsm_b = read(later / "truth" / "dsm.tif")[0]
    rows, cols = np.nonzero(dsm_a[0] != dsm_b[0])
    e, n = transform @ (cols + 0.5, rows + 0.5)
    _, tex, _, _ = read(later / "truth" / "changes.tif")
    c, r = ~tex @ (e, n)
    near = cv2.dilate(changed.astype(np.uint8), np.ones((13, 13), np.uint8)).astype(bool)
    assert len(rows) > 100 and near[r.astype(int), c.astype(int)].all()
    assert epoch["sun"] != list(SPEC.sun) and 0.8 <= epoch["exposure"] <= 1.2
    assert 60 <= (epoch["sun"][0] - SPEC.sun[0]) % 360 <= 300 and 30 <= epoch["sun"][1] <= 60


def test_truth_rasters_share_the_texture_grid(later):
    ortho, transform, crs, _ = read(later / "truth" / "ortho.tif")
    for name in ("changes.tif", "shadow.tif"):
        data, t, c, dtype = read(later / "truth" / name)
        assert dtype == "uint8" and t == transform and c == crs and data.shape[1:] == ortho.shape[1:]
        assert set(np.unique(data)) <= {0, 1}


def test_shadows_fall_beside_raised_objects_away_from_the_sun(base, later):
    suns = [tuple(SPEC.sun), tuple(json.loads((later / "truth" / "epoch.json").read_text())["sun"])]
    masks = [band(folder / "truth" / "shadow.tif").astype(bool) for folder in (base, later)]
    overlap = (masks[0] & masks[1]).sum() / (masks[0] | masks[1]).sum()
    assert overlap < 0.5
    for folder, sun, shadow in zip((base, later), suns, masks):
        dsm, dtm = band(folder / "truth" / "dsm.tif"), band(folder / "truth" / "dtm.tif")
        raised = cv2.resize((dsm - dtm > 1).astype(np.uint8), shadow.shape[::-1], interpolation=cv2.INTER_NEAREST)
        raised = raised[: shadow.shape[0], : shadow.shape[1]]
        assert shadow.sum() > 1000
        ahead = []
        for sign in (-1, 1):                                  # the raised cells shifted 1.5 m away from / toward the sun
            de, dn = sign * 15 * np.sin(np.radians(sun[0])), sign * 15 * np.cos(np.radians(sun[0]))
            moved = cv2.warpAffine(raised, np.float32([[1, 0, de], [0, 1, -dn]]), raised.shape[::-1])
            ahead.append((moved.astype(bool) & shadow).sum())
        assert ahead[0] > 5 * ahead[1]


def test_editing_one_tree_leaves_every_other_pixel(tmp_path):
    spec = SurveySpec(seed=3, texture_res=0.1, trees=40, buildings=4)
    crs = utm_crs(spec.lat, spec.lon)
    e, n = lla_to_world(crs, spec.lat, spec.lon, 0.0)[:2, 0]
    layout = draw_layout(spec, (e - 60, n - 60, e + 60, n + 60), crs)
    tree = layout.trees[3]
    cut = apply_edits(layout, [{"op": "cut_tree", "uid": tree.uid}])
    a, b = make_scene(spec, None, None, layout), make_scene(spec, None, None, cut)
    win, _, crown = crown_footprint(layout.texture_grid, tree)
    inside = np.zeros(layout.texture_grid.shape, bool)
    inside[win] = crown
    diff = np.any(a.texture != b.texture, axis=-1)
    assert diff.any() and not (diff & ~inside).any()         # the other trees' leaves are as they were
    de, dn = layout.dsm_grid.centres()
    crown = np.hypot(*np.meshgrid(de - tree.e, dn - tree.n)) < tree.radius
    assert (a.dsm != b.dsm).any() and not ((a.dsm != b.dsm) & ~crown).any()


def test_cli_round_trip_and_an_epoch_of_an_epoch(base, tmp_path):
    runner = CliRunner()
    first = tmp_path / "t1"
    result = runner.invoke(main, ["simulate", str(first), "--epoch-of", str(base), "--changes", "5", "--seed", "4"])
    assert result.exit_code == 0, result.output
    assert "changes.tif" in result.stdout
    for name in ("ortho.tif", "albedo.tif", "shadow.tif", "changes.tif", "dsm.tif", "poses.json", "epoch.json"):
        assert (first / "truth" / name).exists()
    assert len(list((first / "images").glob("SIM_*.JPG"))) == SPEC.lines * SPEC.photos_per_line
    one = json.loads((first / "truth" / "epoch.json").read_text())
    assert sum(n for op, n in one["counts"].items() if op in NON_VEHICLE) == 5
    second = tmp_path / "t2"
    simulate_epoch(second, first, 2, seed=9)
    two = json.loads((second / "truth" / "epoch.json").read_text())
    assert two["edits"][: len(one["edits"])] == one["edits"]           # the first epoch's changes persist
    assert two["date"] > one["date"]
    changed = band(second / "truth" / "changes.tif").astype(bool)      # relative to the first epoch
    diff = np.any(rgb(first / "truth" / "albedo.tif") != rgb(second / "truth" / "albedo.tif"), axis=-1)
    assert diff.any() and not (diff & ~changed).any()


def test_an_epoch_of_a_folder_without_a_survey(tmp_path):
    with pytest.raises(InputError, match=str(tmp_path)):
        simulate_epoch(tmp_path / "out", tmp_path, 3)
    result = CliRunner().invoke(main, ["simulate", str(tmp_path / "out"), "--epoch-of", str(tmp_path)])
    assert result.exit_code == 1 and str(tmp_path) in result.stderr and "survey.json" in result.stderr


def test_no_sun_no_shadow_files(tmp_path):
    spec = SurveySpec(seed=2, lines=1, photos_per_line=1, image_width=200, image_height=150, texture_res=0.2)
    simulate(tmp_path, spec)
    assert (tmp_path / "truth" / "ortho.tif").exists()
    assert not (tmp_path / "truth" / "albedo.tif").exists() and not (tmp_path / "truth" / "shadow.tif").exists()
