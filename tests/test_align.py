"""Sliding-window alignment: a photo moved off its true pose is moved back onto its neighbour."""

from __future__ import annotations

import numpy as np
import pytest

from aeromap.align import SlidingWindow, block_offsets, coarse_ortho, moved
from aeromap.camera import load_cameras
from aeromap.frame import Frame, PhotoCache
from aeromap.live import LiveConfig, LiveMap
from aeromap.quality import bare_ground, measure_offsets
from aeromap.terrain import Terrain


@pytest.fixture(scope="module")
def truth(small_survey):
    crs, poses = load_cameras(small_survey / "truth" / "poses.json")
    frames = [Frame(name, small_survey / "images" / name, camera, pose) for name, (camera, pose) in sorted(poses.items())]
    terrain = Terrain.from_dem(small_survey / "truth" / "dtm.tif", crs)
    return frames, terrain


def _turned(frame: Frame, east: float, north: float, degrees: float, ground: float) -> Frame:
    """The frame's footprint turned about its nadir and shifted, as a tag error would do."""
    a = np.radians(degrees)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    c = frame.pose.C[:2]
    m = np.hstack([rot, (c - rot @ c + [east, north])[:, None]])
    return moved(frame, m, ground)


@pytest.mark.slow
def test_block_offsets_measure_a_known_shift(truth):
    frames, terrain = truth
    frame = frames[1]
    image = PhotoCache().get(frame)
    a = coarse_ortho(frame, image, terrain, 0.3)
    b = coarse_ortho(_turned(frame, 1.2, -0.6, 0.0, float(np.nanmedian(terrain.heights))), image, terrain, 0.3)
    moves = np.array([m for _, m in block_offsets(a, b)])
    assert len(moves) >= 10
    assert np.allclose(np.median(moves, axis=0), [1.2, -0.6], atol=0.05)


@pytest.mark.slow
def test_a_photo_off_its_pose_is_moved_back_onto_its_neighbours(truth):
    frames, terrain = truth
    ground = float(np.nanmedian(terrain.heights))
    window = SlidingWindow()
    for frame in frames[:3]:                              # true poses: the window as mapped
        window.align(frame, PhotoCache().get(frame), terrain, 0.08)
    target = frames[3]
    off = _turned(target, 1.5, -1.0, 1.2, ground)
    fixed, done = window.align(off, PhotoCache().get(target), terrain, 0.08)
    assert done["blocks"] >= 10
    assert abs(done["turn_deg"] + 1.2) < 0.15
    # the footprint's centre, 1.8 m off, lands back within 2.5 GSD (0.6 coarse pixel) of the truth's
    centre = lambda f: f.pose.C[:2] + (f.pose.C[2] - ground) * (f.pose.R_wc[:2, 2] / -f.pose.R_wc[2, 2])
    assert np.hypot(*(centre(off) - centre(target))) > 1.7
    assert np.hypot(*(centre(fixed) - centre(target))) < 0.2


@pytest.mark.slow
def test_refined_live_map_agrees_with_itself_better(small_survey, tmp_path):
    """Tag errors move photos against each other; aligning each to the ones before it leaves
    less of that (on bare ground, once one overall similarity is removed)."""
    images = sorted((small_survey / "images").glob("*.JPG"))
    select = bare_ground(small_survey / "truth" / "dsm.tif", small_survey / "truth" / "dtm.tif")
    errors = {}
    for refine in (False, True):
        out = tmp_path / str(refine)
        live = LiveMap(out, LiveConfig(refine=refine))
        results = [live.add(p) for p in images]
        live.export(out / "orthophoto.tif")
        live.close()
        offsets = measure_offsets(out / "orthophoto.tif", small_survey / "truth" / "ortho.tif", block=96,
                                  select=select)
        errors[refine] = offsets.relative_rmse_m
    assert sum(r["blocks"] > 0 for r in results) >= len(images) - 1
    assert errors[True] < 0.75 * errors[False], errors
