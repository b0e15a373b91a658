"""The final adjustment of a large block in a skeleton and windows (aeromap.windows), against
COLMAP's whole-block pose-prior adjustment on a synthetic block with known cameras."""

import numpy as np
import pycolmap
import pytest

from aeromap import windows
from aeromap.georef import adjustment_options, every_photo

PRIOR_SIGMA = 0.05     # m


def test_split_cuts_a_grid_into_compact_patches():
    columns, rows = np.meshgrid(np.arange(20.0), np.arange(10.0))
    centres = np.column_stack([columns.ravel(), rows.ravel()])
    parts = windows.split(centres, 25)
    assert sorted(np.concatenate(parts)) == list(range(200))
    assert [len(p) for p in parts] == [25] * 8
    assert all(np.ptp(centres[p], axis=0).max() <= 4 for p in parts)   # 5 × 5 patches


def test_split_keeps_a_block_that_fits_whole():
    centres = np.random.default_rng(0).uniform(0, 100, (30, 2))
    assert [sorted(p) for p in windows.split(centres, 30)] == [list(range(30))]


@pytest.fixture(scope="module")
def block():
    """A synthetic block of 60 photos (COLMAP's synthesizer, 0.5 px of image noise), its true
    camera centres, and GPS priors about them."""
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_frames_per_rig, options.num_points3D = 1, 60, 4000
    options.camera_model_id = pycolmap.CameraModelId.SIMPLE_RADIAL
    pycolmap.set_random_seed(0)
    rec = pycolmap.synthesize_dataset(options)
    truth = {i: rec.image(i).projection_center() for i in rec.reg_image_ids()}
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = 0.5
    pycolmap.synthesize_noise(noise, rec)
    rng = np.random.default_rng(1)
    priors = [pycolmap.PosePrior(position=truth[i] + rng.normal(0, PRIOR_SIGMA, 3),
                                 position_covariance=np.eye(3) * PRIOR_SIGMA ** 2,
                                 coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN,
                                 corr_data_id=rec.image(i).data_id) for i in sorted(truth)]
    return rec, truth, priors


def _disturbed(rec: pycolmap.Reconstruction, seed: int) -> pycolmap.Reconstruction:
    """A copy with every pose shifted and every point moved by about 0.1 m, and the lens off."""
    rng = np.random.default_rng(seed)
    out = pycolmap.Reconstruction(rec)
    for frame in out.frames.values():
        pose = frame.rig_from_world
        pose.params[4:] += rng.normal(0, 0.1, 3)
        frame.rig_from_world = pose
    for point3D_id in out.point3D_ids():
        out.point3D(point3D_id).xyz += rng.normal(0, 0.1, 3)
    for camera in out.cameras.values():
        camera.params = camera.params * [1.0, 1.0, 1.0, 0.0]        # radial distortion forgotten
    return out


def _centre_errors(rec: pycolmap.Reconstruction, truth: dict) -> np.ndarray:
    return np.array([np.linalg.norm(rec.image(i).projection_center() - c) for i, c in truth.items()])


def test_a_skeleton_and_windows_give_what_one_whole_adjustment_gives(block):
    rec, truth, priors = block
    options = adjustment_options(refine_focal=False)
    whole = _disturbed(rec, 2)
    pycolmap.create_pose_prior_bundle_adjuster(options, pycolmap.PosePriorBundleAdjustmentOptions(),
                                               every_photo(whole), priors, whole).solve()
    parts = _disturbed(rec, 2)
    steps = []
    assert windows.adjust_block(parts, priors, options, most=15, per_photo=60, max_error_px=3.0,
                                progress=lambda done, total: steps.append((done, total))) == 4
    assert steps == [(k, 5) for k in range(1, 6)]                  # the skeleton, then 4 windows
    start, errors, reference = (_centre_errors(r, truth) for r in (_disturbed(rec, 2), parts, whole))
    print(f"centre errors, m: disturbed {start.mean():.4f}, whole {reference.mean():.4f}, in windows {errors.mean():.4f}")
    assert start.mean() > 0.1
    assert errors.mean() <= 1.1 * reference.mean() and errors.max() < 2 * PRIOR_SIGMA
    lens = [c.params[3] for c in parts.cameras.values()]
    assert lens == pytest.approx([c.params[3] for c in rec.cameras.values()], abs=0.005)


def test_a_block_without_gps_keeps_its_shape_in_windows(block):
    """No priors at all: three points of the skeleton hold the block, the windows their
    neighbours; the shape comes back to the true one up to a similarity."""
    rec, truth, _ = block
    before, parts = _shape_error(_disturbed(rec, 3), truth), _disturbed(rec, 3)
    windows.adjust_block(parts, [], adjustment_options(refine_focal=False), most=15, per_photo=60,
                         max_error_px=3.0)
    print(f"shape error, m: disturbed {before:.4f}, in windows {_shape_error(parts, truth):.4f}")
    assert before > 0.1 and _shape_error(parts, truth) < 0.03


def _shape_error(rec: pycolmap.Reconstruction, truth: dict) -> float:
    """Mean distance of the centres from the true ones after the best similarity, m."""
    ours, true = np.array([rec.image(i).projection_center() for i in truth]), np.array(list(truth.values()))
    found = pycolmap.estimate_sim3d(ours, true)
    return float(np.linalg.norm(np.array([found * c for c in ours]) - true, axis=1).mean())
