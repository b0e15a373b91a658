"""Tie points and adjustment: camera conversion, pairs, the datum from GPS and attitudes."""

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from aeromap.camera import Camera, Pose
from aeromap.frame import Frame
from aeromap.sfm import (
    COLMAP_SHIFT,
    Prior,
    SfmConfig,
    _colmap_camera,
    _pose,
    feature_count,
    feature_reduction,
    fuse_datum,
    place_on_datum,
    select_pairs,
    to_camera,
)

CAMERA = Camera(1600, 1200, 1210.0, 1205.0, 801.3, 598.7, -0.03, 0.008, 0.0004, -0.0003)
DOWN = np.diag([1.0, -1.0, -1.0])          # camera looking straight down, image top to the north


def grid_frames(rows: int = 3, cols: int = 6, spacing: float = 30.0, height: float = 100.0) -> list[Frame]:
    frames = []
    for r in range(rows):
        for c in range(cols):
            C = np.array([c * spacing, r * spacing * 1.5, height])
            frames.append(Frame(f"P{r}{c}.JPG", Path("."), CAMERA, Pose(C, DOWN)))
    return frames


def test_colmap_camera_round_trip_and_projection():
    cam = _colmap_camera(CAMERA)
    assert to_camera(cam) == CAMERA
    xyz = np.array([[3.0, -2.0, 10.0], [-4.0, 3.5, 12.0]]).T      # camera frame
    ours = CAMERA.project(xyz)
    theirs = np.array([cam.img_from_cam(p) for p in xyz.T]).T - COLMAP_SHIFT
    np.testing.assert_allclose(ours, theirs, atol=1e-6)


def test_colmap_pose_conversion():
    R_wc = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0] @ DOWN
    C = np.array([12.0, -7.0, 55.0])
    pose = _pose_from_matrix(R_wc.T, -R_wc.T @ C)
    np.testing.assert_allclose(pose.C, C + 1000.0, atol=1e-9)
    np.testing.assert_allclose(pose.R_wc, R_wc, atol=1e-12)


def _pose_from_matrix(R_cw: np.ndarray, t: np.ndarray) -> Pose:
    """:func:`_pose` of an image whose ``cam_from_world`` is ``(R_cw, t)``, origin 1000 m."""
    class Image:
        @staticmethod
        def cam_from_world():
            return pycolmap.Rigid3d(pycolmap.Rotation3d(R_cw), t)
    return _pose(Image(), np.full(3, 1000.0))


@pytest.mark.parametrize("width, reduction", [(4000, 4), (3600, 4), (1600, 2), (1400, 1), (800, 1), (8000, 8)])
def test_feature_reduction_keeps_sifts_first_octave_at_least_the_feature_width(width, reduction):
    assert feature_reduction(width, 1500) == reduction


def test_feature_count_follows_the_decoded_area_up_to_the_cap():
    config = SfmConfig()
    assert feature_count(800, 600, 1, config) == 2400                 # 0.48 Mpx × 5,000
    assert feature_count(4000, 3000, 4, config) == 3750               # decoded 1000 × 750
    assert feature_count(8000, 6000, 4, config) == config.max_features
    assert feature_count(4000, 3000, 4, replace(config, features_per_mpx=1000)) == 750


def test_pairs_are_neighbours_whose_footprints_overlap():
    frames = grid_frames()
    pairs = select_pairs(frames, neighbours=8, ground=0.0)
    n = len(frames)
    assert len(pairs) < n * (n - 1) // 2                      # not exhaustive
    centres = np.array([f.pose.C[:2] for f in frames])
    for i, j in pairs:
        assert i < j
        # footprints 132 m × 99 m at 100 m: photos overlap when closer than that along each axis
        d = np.abs(centres[i] - centres[j])
        assert d[0] < 132.3 and d[1] < 99.3
    assert (0, 1) in pairs and (0, 6) in pairs               # along and across the lines
    without_ground = select_pairs(frames, neighbours=8, ground=None)
    assert set(pairs) <= set(without_ground)


def rotate_block(frames: list[Frame], omega_deg: np.ndarray, shift: np.ndarray) -> list[Frame]:
    """The block turned by a small rotation about its centroid and shifted: a wrong datum."""
    R = cv2.Rodrigues(np.radians(omega_deg))[0]
    centre = np.mean([f.pose.C for f in frames], axis=0)
    return [replace(f, pose=Pose(R @ (f.pose.C - centre) + centre + shift, R @ f.pose.R_wc)) for f in frames]


def test_datum_from_exact_tags_undoes_a_rotated_block():
    truth = grid_frames()
    tagged = {f.name: f for f in truth}
    adjusted = rotate_block(truth, np.array([0.3, -0.2, 0.5]), np.array([0.4, -0.3, 0.2]))
    priors = {f.name: Prior(1.5, 0.3, 1.5) for f in truth}
    move = fuse_datum(adjusted, tagged, priors)
    fixed = [move.frame(f) for f in adjusted]
    err = np.array([f.pose.C - t.pose.C for f, t in zip(fixed, truth)])
    assert np.abs(err).max() < 0.02      # linearised: a few mm at these angles
    assert move.degrees == pytest.approx(np.linalg.norm([0.3, 0.2, 0.5]), rel=0.05)


def test_attitudes_help_the_gps_and_a_biased_compass_is_left_out():
    rng = np.random.default_rng(4)
    truth = grid_frames(4, 8)
    noisy = {}
    for f in truth:
        R = cv2.Rodrigues(np.radians(rng.normal(0, 1.5, 3)))[0]
        noisy[f.name] = replace(f, pose=Pose(f.pose.C + rng.normal(0, [1.5, 1.5, 0.3]), R @ f.pose.R_wc))
    priors = {f.name: Prior(1.5, 0.3, 1.5) for f in truth}
    gps_only = {n: Prior(1.5, 0.3, None) for n in priors}

    def centre_rmse(tags, prior):
        move = fuse_datum(truth, tags, prior)
        moved = np.array([move.frame(f).pose.C - f.pose.C for f in truth])
        return float(np.sqrt(np.mean(np.sum(moved ** 2, axis=1))))

    assert centre_rmse(noisy, priors) < centre_rmse(noisy, gps_only)
    bias = cv2.Rodrigues(np.radians([0.0, 0.0, 4.0]))[0]                 # compass 4° off
    biased = {n: replace(f, pose=Pose(f.pose.C, bias @ f.pose.R_wc)) for n, f in noisy.items()}
    assert fuse_datum(truth, biased, priors).degrees < 1.0
    flipped = dict(noisy)                                                 # a yaw tag 180° off
    name = truth[0].name
    flip = cv2.Rodrigues(np.radians([0.0, 0.0, 180.0]))[0]
    flipped[name] = replace(noisy[name], pose=Pose(noisy[name].pose.C, flip @ noisy[name].pose.R_wc))
    assert abs(fuse_datum(truth, flipped, priors).degrees - fuse_datum(truth, noisy, priors).degrees) < 0.1


def test_a_single_flight_line_rolled_by_the_mapper_is_set_level_by_the_attitudes():
    """GPS cannot fix the roll of a block about its one flight line; the attitude tags can."""
    truth = grid_frames(rows=1, cols=8)
    tagged = {f.name: f for f in truth}
    adjusted = rotate_block(truth, np.array([40.0, 0.0, 0.0]), np.zeros(3))    # about the line (east)
    priors = {f.name: Prior(1.5, 0.3, 1.5) for f in truth}
    fixed, _, turned = place_on_datum(adjusted, np.zeros((3, 0)), tagged, priors)
    tilt = max(np.degrees(np.linalg.norm(cv2.Rodrigues(f.pose.R_wc @ t.pose.R_wc.T)[0])) for f, t in zip(fixed, truth))
    assert tilt < 0.1 and turned == pytest.approx(40.0, abs=0.5)
