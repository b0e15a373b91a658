"""Partitions of a large block: how they are cut, mapped and merged (aeromap.mapping), on
COLMAP's synthetic datasets (exact poses, points and tracks)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from aeromap import mapping


def test_partition_cores_cover_the_block_once_and_neighbours_share_photos():
    x, y = np.meshgrid(np.arange(20) * 30.0, np.arange(15) * 45.0)
    centres = np.column_stack([x.ravel(), y.ravel()])
    cuts = mapping.partitions(centres, most=40)
    cores = np.concatenate([core for core, _ in cuts])
    assert sorted(cores) == list(range(len(centres)))
    assert all(len(core) <= 40 and set(core) <= set(members) for core, members in cuts)
    for core, members in cuts:
        ring = centres[np.setdiff1d(members, core)]
        gaps = np.min(np.linalg.norm(ring[:, None] - centres[core][None], axis=2), axis=1)
        assert len(ring) and gaps.max() <= 1.5 * 45.0      # a ring of one photo, no farther
        others = [set(m) for c, m in cuts if c is not core]
        assert any(len(set(core) & o) >= min(8, len(core)) for o in others), "a partition shares photos"


def _synthetic(tmp_path: Path, frames: int = 12, points: int = 400) -> tuple[Path, pycolmap.Reconstruction]:
    """A database (keypoints, matches, GPS priors at the true centres) and its true model."""
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, frames
    options.num_points3D, options.num_points2D_without_point3D = points, 20
    options.sensor_from_rig_translation_stddev = options.sensor_from_rig_rotation_stddev = 0.0
    options.prior_position = True
    path = tmp_path / "database.db"
    db = pycolmap.Database.open(str(path))
    pycolmap.set_random_seed(7)
    truth = pycolmap.synthesize_dataset(options, db)
    for prior in db.read_all_pose_priors():                 # 1 cm, as sharp as the test
        prior.position_covariance = np.eye(3) * 1e-4
        db.update_pose_prior(prior)
    db.close()
    return path, truth


def _keep_only(truth: pycolmap.Reconstruction, image_ids: set[int]) -> pycolmap.Reconstruction:
    """The true model seen by ``image_ids`` alone, as a partition would map it."""
    part = pycolmap.Reconstruction(truth)
    for point3D_id in list(part.point3D_ids()):
        point = part.point3D(point3D_id)
        xyz, kept = point.xyz.copy(), [pycolmap.TrackElement(e.image_id, e.point2D_idx)
                                      for e in point.track.elements if e.image_id in image_ids]
        part.delete_point3D(point3D_id)
        if len(kept) >= 2:
            part.add_point3D(xyz, pycolmap.Track(kept))
    for image_id in set(part.reg_image_ids()) - image_ids:
        part.deregister_frame(part.image(image_id).frame_id)
    return part


def _nudge(model: pycolmap.Reconstruction, image_id: int) -> None:
    frame = model.frame(model.image(image_id).frame_id)
    pose = frame.rig_from_world
    frame.rig_from_world = pycolmap.Rigid3d(pose.rotation, pose.translation + np.array([0.3, 0.0, 0.0]))


def test_merged_partitions_keep_every_pose_and_join_the_points_they_share(tmp_path):
    """Three partitions; the third joins points the first two saw apart. Every pose from the
    photo's own partition; every point one true point's; a true point's copies that are linked
    by shared observations are one point, with all their observations."""
    database, truth = _synthetic(tmp_path, frames=12, points=600)
    ids = sorted(truth.reg_image_ids())
    views = [set(ids[:5]), set(ids[7:]), set(ids[3:9])]
    owner = {truth.image(i).name: 0 if i in ids[:4] else 1 if i in ids[8:] else 2 for i in ids}
    parts = [_keep_only(truth, view) for view in views]
    _nudge(parts[2], ids[3])                             # shared photos are off in the partitions
    _nudge(parts[0], ids[4])                             # they do not belong to
    merged = mapping.merge(database, parts, lambda image: owner[image.name])
    assert sorted(merged.reg_image_ids()) == ids
    for i in ids:
        assert np.allclose(merged.image(i).cam_from_world().matrix(), truth.image(i).cam_from_world().matrix())
    truth_of = {(e.image_id, e.point2D_idx): point3D_id for point3D_id, p in truth.points3D.items()
                for e in p.track.elements}
    joined: dict[int, list[int]] = {}
    for point3D_id, point in merged.points3D.items():
        sources = {truth_of[(e.image_id, e.point2D_idx)] for e in point.track.elements}
        assert len(sources) == 1, "a merged point holds the observations of one true point"
        source = sources.pop()
        assert np.linalg.norm(point.xyz - truth.point3D(source).xyz) < 1e-9
        joined.setdefault(source, []).append(point3D_id)
    linked_by_third = 0
    for source, point in truth.points3D.items():
        copies = [{e.image_id for e in point.track.elements} & view for view in views]
        copies = [c for c in copies if len(c) >= 2]
        if len(copies) == 3 and not copies[0] & copies[1] and copies[2] & copies[0] and copies[2] & copies[1]:
            linked_by_third += 1
        if _linked(copies):
            assert len(joined[source]) == 1, "the partitions' copies of a point are one point"
            assert merged.point3D(joined[source][0]).track.length() == len(set().union(*copies))
    assert linked_by_third > 0, "the test has points the third partition joins"


def _linked(groups: list[set[int]]) -> bool:
    """Whether there are groups, all connected through shared members."""
    if not groups:
        return False
    reached, rest = set(groups[0]), list(groups[1:])
    while rest:
        touching = [g for g in rest if g & reached]
        if not touching:
            return False
        reached = reached.union(*touching)
        rest = [g for g in rest if not g <= reached]
    return True


def test_a_partition_maps_its_photos_alone_and_lands_on_their_priors(tmp_path):
    database, truth = _synthetic(tmp_path, frames=10, points=300)
    names = tuple(sorted(truth.image(i).name for i in truth.reg_image_ids())[:7])
    task = mapping.Partition(database, tmp_path, names, tmp_path / "part")
    folders = mapping.map_partition(task)
    assert len(folders) >= 1
    model = pycolmap.Reconstruction(str(folders[0]))
    assert {model.image(i).name for i in model.reg_image_ids()} == set(names)
    for i in model.reg_image_ids():
        true = truth.find_image_with_name(model.image(i).name)
        assert np.linalg.norm(model.image(i).projection_center() - true.projection_center()) < 1e-3
    stamp = (folders[0] / "images.bin").stat().st_mtime_ns
    assert mapping.map_partition(task) == folders, "a mapped partition is kept"
    assert (folders[0] / "images.bin").stat().st_mtime_ns == stamp


@pytest.mark.parametrize("most", [4, 5])
def test_a_mapped_block_is_the_merge_of_its_partitions(tmp_path, most):
    """map_block on a synthetic block cut into partitions of ``most`` photos: every photo
    registered, on its prior."""
    database, truth = _synthetic(tmp_path, frames=14, points=500)
    workdir = database.parent
    rec = mapping.map_block(workdir, tmp_path, 14, lambda done, total: None, partition_above=6,
                            partition_photos=most)
    assert rec.num_reg_images() == 14
    for i in rec.reg_image_ids():
        true = truth.find_image_with_name(rec.image(i).name)
        assert np.linalg.norm(rec.image(i).projection_center() - true.projection_center()) < 1e-3
    assert (workdir / "sparse" / "model" / "images.bin").exists()
    assert not (workdir / "sparse" / "parts").exists(), "the partitions are dropped once merged"
