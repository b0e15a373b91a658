"""DSM from photo pairs (aeromap.dsm) against the truth of a simulated survey with its true poses."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy import ndimage

from aeromap.camera import load_cameras
from aeromap.dsm import (
    DsmConfig,
    PairResult,
    PairTask,
    SpilledCells,
    dsm_from_photos,
    fill_holes,
    fuse,
    match,
    match_pair,
    search_heights,
    select_pairs,
)
from aeromap.errors import ReconstructionError
from aeromap.execute import ProcessExecutor, SerialExecutor
from aeromap.frame import Frame
from aeromap.simulate import SurveySpec
from aeromap.terrain import Terrain

#: 2 lines of 5 photos, 800 × 600 px at 60 m (GSD 10 cm); seed 5 puts four buildings (5–10 m)
#: wholly where two photos or more see them.
SPEC = SurveySpec(seed=5, lines=2, photos_per_line=5, image_width=800, image_height=600, buildings=16, trees=30)
#: Full-resolution matching onto the truth's 0.25 m cells; objects are at most 10 m high here.
CONFIG = DsmConfig(res=0.25, reduction=1, max_object_height=20.0)
#: As SPEC with six buildings 15–30 m high, up to half-way to the camera: their roofs are seen by
#: two or three photos, mostly near their edges. Seed 4 puts two of them wholly, three partly where
#: two photos or more see their roofs.
TALL_SPEC = SurveySpec(seed=4, lines=2, photos_per_line=5, image_width=800, image_height=600,
                       building_height=(15.0, 30.0), buildings=6)
#: As CONFIG, searching up to the default 40 m above the terrain.
TALL_CONFIG = DsmConfig(res=0.25, reduction=1)


@pytest.fixture(scope="module")
def survey(rendered):
    """Frames with the true poses, the true DTM as terrain, the true DSM, and the bounds to map."""
    return load_survey(rendered(SPEC))


@pytest.fixture(scope="module")
def tall_survey(rendered):
    """:func:`survey` of :data:`TALL_SPEC`."""
    return load_survey(rendered(TALL_SPEC))


def load_survey(out):
    """Frames with the true poses, the true DTM as terrain, the true DSM, and the bounds to map
    (10 m in from the scene's) of the survey simulated in ``out``."""
    crs, poses = load_cameras(out / "truth" / "poses.json")
    frames = [Frame(name, out / "images" / name, camera, pose) for name, (camera, pose) in sorted(poses.items())]
    dtm = Terrain.from_dem(out / "truth" / "dtm.tif", crs)
    truth = Terrain.from_dem(out / "truth" / "dsm.tif", crs)
    w, s, e, n = truth.grid.bounds
    return frames, dtm, truth, (w + 10, s + 10, e - 10, n - 10)


@pytest.fixture(scope="module")
def result(survey):
    frames, dtm, _, bounds = survey
    return dsm_from_photos(frames, dtm, bounds, CONFIG, SerialExecutor())


def seen_by(frames: list[Frame], terrain: Terrain, grid, margin: float = 20.0) -> np.ndarray:
    """How many photos see each cell's surface point inside ``margin`` pixels of their edges."""
    e, n = grid.centres()
    ee, nn = np.meshgrid(e, n)
    xyz = np.vstack([ee.ravel(), nn.ravel(), terrain.sample(grid).ravel()])
    count = np.zeros(ee.size, int)
    for f in frames:
        ji = f.camera.project(xyz, f.pose)
        count += ((ji[0] > margin) & (ji[0] < f.camera.width - margin)
                  & (ji[1] > margin) & (ji[1] < f.camera.height - margin))
    return count.reshape(grid.shape)


def measure(dsm: Terrain, frames, dtm: Terrain, truth: Terrain) -> dict:
    """Median |DSM − truth| on open ground (2 m or more from objects) and roofs (0.5 m or more in
    from their edges), and the footprint IoU of the buildings, where two photos or more see the
    surface."""
    grid = dsm.grid
    true, ground, got = truth.sample(grid), dtm.sample(grid), dsm.heights
    seen = seen_by(frames, truth, grid) >= 2
    above = true - ground
    objects = cv2.dilate((above > 0.3).astype(np.uint8), np.ones((17, 17), np.uint8)) > 0   # 2 m around
    labels, count = ndimage.label(above > 2.0)
    ids = np.arange(1, count + 1)
    area = ndimage.sum(np.ones_like(above), labels, ids) * grid.res ** 2
    inside = ndimage.minimum(seen.astype(float), labels, ids) > 0
    buildings = ids[(area >= 60.0) & inside]            # trees are under 40 m², buildings over 80
    truth_mask = np.isin(labels, buildings)
    found = np.zeros(grid.shape, bool)
    for i in buildings:
        around = cv2.dilate((labels == i).astype(np.uint8), np.ones((25, 25), np.uint8)) > 0
        found |= around & (got - ground > np.median(above[labels == i]) / 2)
    roofs = cv2.erode(truth_mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0   # 0.5 m in
    error = np.abs(got - true)
    return {"ground": float(np.median(error[seen & ~objects])), "roofs": float(np.median(error[roofs])),
            "roofs_p90": float(np.percentile(error[roofs], 90)), "buildings": len(buildings),
            "iou": float((truth_mask & found).sum() / (truth_mask | found).sum())}


@pytest.mark.slow
def test_dsm_matches_the_true_surface(survey, result):
    frames, dtm, truth, bounds = survey
    dsm, _ = result
    assert dsm.heights.dtype == np.float32 and np.isfinite(dsm.heights).all()
    assert dsm.grid.res == 0.25 and dsm.grid.crs == dtm.grid.crs
    w, s, e, n = dsm.grid.bounds
    assert w <= bounds[0] and s <= bounds[1] and e >= bounds[2] and n >= bounds[3]
    m = measure(dsm, frames, dtm, truth)
    print("DSM accuracy:", m)
    assert m["buildings"] >= 3
    assert m["ground"] < 0.08            # measured 0.028 m
    assert m["roofs"] < 0.12             # measured 0.021 m; the DTM alone is 5–10 m off there
    assert m["roofs_p90"] < 0.4          # measured 0.07 m
    assert m["iou"] > 0.85               # measured 0.92


def measure_tall(dsm: Terrain, frames, dtm: Terrain, truth: Terrain) -> dict:
    """Where two photos or more see the surface, away (1 m or more) from walls: the median |DSM −
    truth| of roofs (12 m or more above the terrain) and the share of them within 1 m, the median
    |DSM − truth| of open ground (2 m or more from objects), and the IoU of the cells more than
    7.5 m above the terrain in the DSM and in the truth; with the numbers of roof and ground cells."""
    grid = dsm.grid
    true, ground, got = truth.sample(grid), dtm.sample(grid), dsm.heights
    above = true - ground
    walls = cv2.morphologyEx((above > 7.5).astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    kept = (seen_by(frames, truth, grid) >= 2) & (cv2.dilate(walls, np.ones((9, 9), np.uint8)) == 0)
    roofs = kept & (above > 12.0)
    open_ground = kept & (cv2.dilate((above > 0.3).astype(np.uint8), np.ones((17, 17), np.uint8)) == 0)
    error = np.abs(got - true)
    high, high_true = kept & (got - ground > 7.5), kept & (above > 7.5)
    return {"roofs": float(np.median(error[roofs])), "roofs_within_1m": float(np.mean(error[roofs] < 1.0)),
            "ground": float(np.median(error[open_ground])),
            "iou": float((high & high_true).sum() / (high | high_true).sum()),
            "roof_cells": int(roofs.sum()), "ground_cells": int(open_ground.sum())}


@pytest.mark.slow
def test_tall_buildings_have_their_roofs(tall_survey):
    """Roofs near the camera, seen near the photos' edges and with a repeating texture, come out at
    their height, not at the ground's or missing."""
    frames, dtm, truth, bounds = tall_survey
    dsm, report = dsm_from_photos(frames, dtm, bounds, TALL_CONFIG, SerialExecutor())
    m = measure_tall(dsm, frames, dtm, truth)
    print("tall DSM accuracy:", m, "pairs", report["pairs_matched"])
    assert m["roof_cells"] > 3000        # 3671
    assert m["roofs"] < 0.1              # measured 0.029 m (0.059 before the narrow second search)
    assert m["roofs_within_1m"] > 0.8    # measured 0.92 (0.64: roofs at ground height or missing)
    assert m["ground"] < 0.08            # measured 0.029 m
    assert m["iou"] > 0.85               # measured 0.96 (0.70)


@pytest.mark.slow
def test_photos_pair_with_their_neighbours_on_either_side(tall_survey):
    """Half-way up to the camera a photo sees half as wide: the top of a tall building near its
    edge is seen by its neighbour on that side only."""
    frames, dtm, _, _ = tall_survey
    pairs = set(select_pairs(frames, dtm.z_range, TALL_CONFIG))
    c = np.array([f.pose.C for f in frames])
    for i in range(len(frames)):
        d = c - c[i]
        line = (np.abs(d[:, 0]) < 5) & (np.arange(len(c)) != i)          # lines run north–south
        for side in (d[:, 1] > 0, d[:, 1] < 0):
            if (line & side).any():
                j = int(np.argmin(np.where(line & side, np.abs(d[:, 1]), np.inf)))
                assert (min(i, j), max(i, j)) in pairs, f"photo {i} is not paired with its neighbour {j}"


@pytest.mark.slow
def test_report_accounts_for_every_cell(result):
    dsm, report = result
    assert report["pairs_matched"] >= 10 and report["pairs_skipped"] == []
    assert report["points"] > 1_000_000
    assert report["cells"] == dsm.heights.size
    assert report["cells_matched"] + report["cells_interpolated"] + report["cells_terrain"] == report["cells"]
    assert report["cells_matched"] > 0.25 * report["cells"]
    assert report["cells_interpolated"] > 0 and report["cells_terrain"] > 0


@pytest.mark.slow
def test_cells_no_pair_sees_take_the_terrain(survey, result):
    _, dtm, _, _ = survey
    dsm, _ = result
    corner = (slice(0, 40), slice(0, 40))              # 10 m square at the scene's corner, unseen
    np.testing.assert_allclose(dsm.heights[corner], dtm.sample(dsm.grid)[corner], atol=1e-4)


def along_and_across(frames: list[Frame]) -> tuple[tuple[int, int], tuple[int, int]]:
    """The first photo's next one on its line (baseline down the photos) and its nearest photo on
    the next line, flown the other way (baseline across them, photos turned 180°)."""
    c = np.array([f.pose.C for f in frames])
    d = c - c[0]
    same_line = np.abs(d[:, 0]) < 5
    along = int(np.argmin(np.where(same_line & (np.arange(len(c)) > 0), np.hypot(d[:, 0], d[:, 1]), np.inf)))
    across = int(np.argmin(np.where(~same_line, np.hypot(d[:, 0], d[:, 1]), np.inf)))
    return (0, along), (0, across)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["along", "across"])
def test_a_pair_triangulates_the_same_surface_in_either_order(survey, kind):
    frames, dtm, truth, _ = survey
    i, j = along_and_across(frames)[kind == "across"]
    grid = truth.grid
    spec = (grid.left, grid.top, grid.res, *grid.shape)
    heights = search_heights(frames[i], dtm, CONFIG)
    out = {}
    for a, b in ((i, j), (j, i)):
        res = match_pair(PairTask(frames[a], frames[b], heights, spec, CONFIG))
        assert res.error is None and res.points > 50_000
        err = res.z - truth.heights.flat[res.cells]
        print(f"{kind} pair {a}-{b}: {res.cells.size} cells, median |error| {np.median(np.abs(err)):.3f} m, "
              f"bias {np.median(err):+.3f} m")
        assert np.median(np.abs(err)) < 0.1 and abs(np.median(err)) < 0.03
        assert np.mean(np.abs(err) < 0.5) > 0.8
        out[a, b] = dict(zip(res.cells.tolist(), res.z.tolist()))
    common = out[i, j].keys() & out[j, i].keys()
    assert len(common) > 0.8 * min(len(out[i, j]), len(out[j, i]))
    diff = np.array([out[i, j][k] - out[j, i][k] for k in common])
    assert abs(np.median(diff)) < 0.05 and np.median(np.abs(diff)) < 0.15   # no offset, like noise


@pytest.mark.slow
def test_pairs_are_unique_overlapping_and_in_two_directions(survey):
    frames, dtm, _, _ = survey
    pairs = select_pairs(frames, dtm.z_range, CONFIG)
    assert pairs == sorted(set(pairs)) and all(i < j for i, j in pairs)
    assert {i for p in pairs for i in p} == set(range(len(frames)))
    c = np.array([f.pose.C for f in frames])
    base = np.array([c[j] - c[i] for i, j in pairs])
    across = np.abs(base[:, 0]) > np.abs(base[:, 1])
    assert across.any() and (~across).any()
    assert (np.linalg.norm(base, axis=1) / 60.0 >= CONFIG.min_base_ratio).all()


@pytest.mark.slow
def test_an_undecodable_photo_is_skipped_and_reported(survey, tmp_path):
    frames, dtm, _, bounds = survey
    bad = tmp_path / frames[1].name
    bad.write_bytes(b"\xff\xd8 not really a JPEG")
    some = [frames[0], Frame(bad.name, bad, frames[1].camera, frames[1].pose), *frames[2:4]]
    config = DsmConfig(max_object_height=20.0)          # photos at 1/2, cells of 5 GSD: 0.5 m
    dsm, report = dsm_from_photos(some, dtm, bounds, config)
    assert np.isfinite(dsm.heights).all() and dsm.grid.res == pytest.approx(0.5, abs=0.02)
    assert report["pairs_matched"] >= 1 and report["pairs_skipped"]
    for skipped in report["pairs_skipped"]:
        assert bad.name in skipped["pair"] and "cannot decode" in skipped["reason"]


@pytest.mark.slow
def test_pairs_matched_in_worker_processes_give_the_same_dsm(survey):
    frames, dtm, _, bounds = survey
    config = DsmConfig(res=0.5, max_object_height=20.0)
    done = []
    with ProcessExecutor(2) as executor:
        there, report = dsm_from_photos(frames[:4], dtm, bounds, config, executor, lambda i, n: done.append((i, n)))
    here, same = dsm_from_photos(frames[:4], dtm, bounds, config, SerialExecutor())
    assert report == same and done[-1] == (report["pairs_matched"],) * 2
    np.testing.assert_array_equal(there.heights, here.heights)


@pytest.mark.slow
def test_no_pair_to_match_is_an_error(survey, tmp_path):
    frames, dtm, _, bounds = survey
    with pytest.raises(ReconstructionError, match="no pair"):
        dsm_from_photos(frames[:1], dtm, bounds, CONFIG)
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"")
    broken = [Frame(f"{i}.jpg", bad, f.camera, f.pose) for i, f in enumerate(frames[:3])]
    with pytest.raises(ReconstructionError, match="could be matched"):
        dsm_from_photos(broken, dtm, bounds, CONFIG)


def test_holes_by_walls_are_filled_with_the_ground_not_the_roof():
    ground = np.full((60, 80), 100.0, np.float32)
    heights = ground.copy()
    heights[20:40, 20:40] = 108.0                      # a roof, 5 m square
    heights[20:40, 40:46] = np.nan                     # unseen ground along its east wall
    heights[28:31, 28:31] = np.nan                     # a small hole in the roof
    heights[:, 60:] = np.nan                           # unseen: 7 columns within 1.9 m, 13 beyond
    filled, interpolated, fallback = fill_holes(heights, ground, 0.25, 1.9)
    assert filled.dtype == np.float32 and np.isfinite(filled).all()
    assert (interpolated, fallback) == (20 * 6 + 9 + 60 * 7, 60 * 13)
    np.testing.assert_allclose(filled[20:40, 40:46], 100.0, atol=0.05)
    np.testing.assert_allclose(filled[28:31, 28:31], 108.0, atol=0.05)
    np.testing.assert_allclose(filled[:, 60:], 100.0, atol=0.05)


def test_matching_drops_what_the_right_photo_cannot_see():
    """A block 30 px of disparity in front of a background at 10: the 20 columns of background left
    of it in the left photo are hidden in the right one and come out unmatched, block and
    background at their disparities."""
    rng = np.random.default_rng(1)
    texture = lambda w: cv2.GaussianBlur(rng.integers(0, 255, (200, w), dtype=np.uint8), (0, 0), 1.0)
    background, block = texture(520), texture(80)
    left, right = background[:, :500].copy(), background[:, 10:510].copy()
    left[50:150, 250:330], right[50:150, 220:300] = block[50:150], block[50:150]
    inside = np.ones(left.shape, bool)
    d, _ = match(left, right, inside, inside, 64, DsmConfig())
    rows = slice(60, 140)
    assert np.isnan(d[rows, 233:248]).mean() > 0.9              # hidden (a block's width is blurred)
    block_d, ground_d = d[rows, 260:320], d[rows, 100:200]
    assert np.nanmedian(block_d) == pytest.approx(30, abs=0.2) and np.isfinite(block_d).mean() > 0.9
    assert np.nanmedian(ground_d) == pytest.approx(10, abs=0.2) and np.isfinite(ground_d).mean() > 0.9
    assert np.isnan(d[:, :64]).all()                               # SGBM's search margin


def test_heights_kept_on_disk_by_tile_fuse_as_all_at_once(tmp_path):
    """The pairs' cells spilled by tile (here 7 × 7 cells, so a pair spans several) and fused tile
    by tile give the fusion of all of them at once, cell for cell."""
    rng = np.random.default_rng(0)
    shape = (30, 40)
    results = []
    for k in range(12):
        cells = np.unique(rng.integers(0, shape[0] * shape[1], 400))
        z = (10 + rng.normal(0, 0.1, cells.size) + (rng.random(cells.size) < 0.1) * rng.normal(0, 5, cells.size))
        results.append(PairResult((f"a{k}", f"b{k}"), cells.astype(np.int64), z.astype(np.float32)))
    spilled = SpilledCells(tmp_path, shape, tile=7)
    for result in results:
        spilled.add(result)
    heights, rejected = spilled.fuse(max_spread=0.5)
    cells, z, dropped = fuse(np.concatenate([r.cells for r in results]), np.concatenate([r.z for r in results]), 0.5)
    once = np.full(shape, np.nan, np.float32)
    once.flat[cells] = z
    assert len(list(tmp_path.glob("*.cells"))) == 6 * 5
    assert dropped > 0 and rejected == dropped
    np.testing.assert_array_equal(heights, once)
