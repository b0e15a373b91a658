"""Full mode end to end: bundle adjustment, fitted DTM and blended mosaic against the truth; resume
after a kill; Dask gives the local pool's result; bounded memory (real data: test_full_real.py)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rasterio

from aeromap.camera import load_cameras
from aeromap.errors import AeromapError
from aeromap.geodesy import site_crs
from aeromap.photos import scan
from aeromap.pipeline import MapConfig, Mode, run_map
from aeromap.poses import poses_from_tags, takeoff_height
from aeromap.quality import bare_ground, measure_offsets
from aeromap.sfm import SfmConfig
from aeromap.simulate import SurveySpec
from tests.conftest import map_command, map_in_process

#: ≈ 60 photos, GPS noise 1.5 m, angle noise 1.5° (the simulator's defaults).
SURVEY = SurveySpec(seed=3, lines=4, photos_per_line=15, image_width=800, image_height=600, altitude=50.0)


@pytest.fixture(scope="module")
def full_map(rendered):
    root = rendered(SURVEY)
    report = run_map(root / "images", root / "map", MapConfig(mode=Mode.FULL))
    return root, report


def centre_errors(cameras, truth) -> np.ndarray:
    _, ours = load_cameras(cameras)
    _, true = load_cameras(truth)
    return np.array([ours[name][1].C - true[name][1].C for name in ours])


def gps_datum_floor(survey) -> float:
    """Centre RMSE of the true cameras moved by the similarity that best fits them to the GPS
    tags: how well any GPS-only placement of a perfect block can do."""
    photos = scan(survey / "images").photos
    crs = site_crs([p.lat for p in photos], [p.lon for p in photos])
    tags = np.array([p.C for p in poses_from_tags(photos, crs, takeoff_height(photos))])
    _, true = load_cameras(survey / "truth" / "poses.json")
    truth = np.array([true[p.name][1].C for p in photos])
    a, b = truth - truth.mean(0), tags - tags.mean(0)
    u, s, vt = np.linalg.svd(b.T @ a)
    d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    rotation, scale = u @ d @ vt, (s * np.diag(d)).sum() / (a ** 2).sum()
    moved = scale * a @ rotation.T + tags.mean(0)
    return float(np.sqrt(np.mean(np.sum((moved - truth) ** 2, axis=1))))


@pytest.mark.slow
def test_every_photo_is_registered_at_sub_pixel_error(full_map):
    _, report = full_map
    sfm = report["stages"]["sfm"]
    print(f"sfm: {json.dumps({k: v for k, v in sfm.items() if k != 'rejected'})}")
    assert report["photos_used"] == sfm["registered"] == SURVEY.lines * SURVEY.photos_per_line
    assert report["reprojection_rms_px"] < 0.5
    assert sfm["points"] > 5000


@pytest.mark.slow
def test_adjusted_camera_centres_are_within_0_3_m(full_map):
    root, _ = full_map
    errors = centre_errors(root / "map" / "cameras.json", root / "truth" / "poses.json")
    rmse = float(np.sqrt(np.mean(np.sum(errors ** 2, axis=1))))
    floor = gps_datum_floor(root)
    print(f"camera centres: RMSE {rmse:.3f} m; a perfect block placed on the GPS alone: {floor:.3f} m")
    assert rmse <= 0.3


@pytest.mark.slow
def test_a_block_mapped_in_partitions_registers_every_photo_as_well(rendered, tmp_path):
    """The mapper of large blocks (overlapping partitions mapped apart and merged) on a block
    three times the partition size: every photo, and the centres as close as the incremental
    mapper's bar."""
    root = rendered(SURVEY)
    config = MapConfig(mode=Mode.FULL, resolution=0.2, sfm=SfmConfig(partition_above=30, partition_photos=20))
    report = run_map(root / "images", tmp_path / "map", config)
    errors = centre_errors(tmp_path / "map" / "cameras.json", root / "truth" / "poses.json")
    rmse = float(np.sqrt(np.mean(np.sum(errors ** 2, axis=1))))
    print(f"partitioned: camera centres RMSE {rmse:.3f} m; sfm {report['stages']['sfm']['steps_s']}")
    assert report["stages"]["sfm"]["registered"] == SURVEY.lines * SURVEY.photos_per_line
    assert report["reprojection_rms_px"] < 0.5
    assert rmse <= 0.3


@pytest.mark.slow
def test_orthophoto_on_bare_ground(full_map):
    root, _ = full_map
    truth = root / "truth"
    offsets = measure_offsets(root / "map" / "orthophoto.tif", truth / "ortho.tif", block=64,
                              select=bare_ground(truth / "dsm.tif", truth / "dtm.tif"))
    gsd = SURVEY.altitude / SURVEY.camera.fx
    print(f"bare ground: {offsets.to_dict()} (GSD {gsd:.3f} m)")
    assert len(offsets.shifts) > 300
    assert offsets.relative_rmse_m <= 1.5 * gsd          # the map itself: seams, DTM, blending
    assert offsets.rmse_m <= 1.25 * gps_datum_floor(root)  # and placed as well as the GPS allows


@pytest.mark.slow
def test_the_dtm_follows_the_ground_not_the_roofs(full_map):
    root, report = full_map
    with rasterio.open(root / "map" / "dtm.tif") as ours, rasterio.open(root / "truth" / "dtm.tif") as truth:
        from rasterio.vrt import WarpedVRT
        with WarpedVRT(truth, crs=ours.crs, transform=ours.transform, width=ours.width,
                       height=ours.height) as vrt:
            diff = ours.read(1, masked=True) - vrt.read(1, masked=True)
    datum = float(np.mean(centre_errors(root / "map" / "cameras.json", root / "truth" / "poses.json")[:, 2]))
    inner = (diff[5:-5, 5:-5] - datum).compressed()        # the block's height error set apart
    print(f"DTM − true DTM − datum ({datum:+.3f} m): median {np.median(inner):+.3f} m, "
          f"p95 |.| {np.percentile(np.abs(inner), 95):.3f} m")
    assert abs(float(np.median(inner))) < 0.15     # the GPS sets the scale to ≈ 0.3 %: 15 cm at 50 m
    assert np.percentile(np.abs(inner), 95) < 0.5
    assert report["stages"]["terrain"]["rejected_above"] > 0


# --------------------------------------------------------------------------- resume and Dask


def map_small(survey, out, **options) -> dict:
    return run_map(survey / "images", out, MapConfig(**{"mode": Mode.FULL, "resolution": 0.1, **options}))


def read_ortho(out) -> np.ndarray:
    with rasterio.open(out / "orthophoto.tif") as src:
        return src.read()


@pytest.fixture(scope="module")
def small_full(small_survey, tmp_path_factory):
    out = tmp_path_factory.mktemp("small_full")
    return out, map_small(small_survey, out)


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_same_result(small_survey, small_full, tmp_path):
    clean, _ = small_full
    out = tmp_path / "killed"
    proc = subprocess.Popen(map_command(small_survey / "images", out, 0.1),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 600
    while not (out / "stages" / "sfm.json").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    assert (out / "stages" / "sfm.json").exists() and not (out / "stages" / "ortho.json").exists()
    report = map_small(small_survey, out, resume=True)
    assert report["stages"]["sfm"]["resumed"] and not report["stages"]["ortho"].get("resumed")
    np.testing.assert_array_equal(read_ortho(out), read_ortho(clean))
    np.testing.assert_allclose(centre_errors(out / "cameras.json", clean / "cameras.json"), 0, atol=1e-9)


@pytest.mark.slow
def test_resume_at_another_resolution_keeps_the_adjustment_and_the_dtm(small_full, small_survey, tmp_path):
    clean, _ = small_full
    out = tmp_path / "coarser"
    shutil.copytree(clean, out)
    report = map_small(small_survey, out, resume=True, resolution=0.2)
    stages = report["stages"]
    assert stages["sfm"]["resumed"] and stages["terrain"]["resumed"] and not stages["ortho"].get("resumed")
    assert report["resolution_m"] == 0.2


def test_a_failed_stage_keeps_the_finished_ones(small_survey, tmp_path, monkeypatch):
    import aeromap.pipeline

    def broken(*args, **kwargs):
        raise AeromapError("disk full")

    monkeypatch.setattr(aeromap.pipeline, "orthomosaic", broken)
    with pytest.raises(AeromapError):
        map_small(small_survey, tmp_path, mode=Mode.QUICK)
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["error"].startswith("disk full; kept: the stages photos, poses, terrain")
    assert {"photos", "poses", "terrain"} <= set(report["stages"])
    assert (tmp_path / "stages" / "terrain.json").exists() and (tmp_path / "dtm.tif").exists()


@pytest.mark.slow
def test_dask_cluster_gives_the_local_pool_result(small_survey, small_full, tmp_path):
    clean, _ = small_full
    report = map_small(small_survey, tmp_path, scheduler="dask", workers=2)
    assert report["photos_used"] == 8
    np.testing.assert_array_equal(read_ortho(tmp_path), read_ortho(clean))


@pytest.fixture()
def dask_cluster(tmp_path):
    """A Dask scheduler and two workers (each with its nanny), started as separate commands as a
    user would on a cluster: ``(address, client)``; stopped afterwards."""
    from distributed import Client

    file = tmp_path / "scheduler.json"
    dask = [str(Path(sys.executable).with_name("dask"))]   # the command beside this Python
    common = ["--scheduler-file", str(file), "--no-dashboard"]
    procs = [subprocess.Popen([*dask, "scheduler", "--port", "0", *common], stderr=subprocess.DEVNULL)]
    try:
        deadline = time.time() + 60
        while not file.exists() and time.time() < deadline:
            time.sleep(0.1)
        procs += [subprocess.Popen([*dask, "worker", "--nthreads", "1", "--name", name, *common],
                                   stderr=subprocess.DEVNULL) for name in ("w1", "w2")]
        with Client(scheduler_file=str(file), timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
            yield client.scheduler.address, client
    finally:
        for proc in reversed(procs):
            proc.terminate()
        for proc in procs:
            proc.wait(timeout=60)


def kill_a_busy_worker(client, task: str, proc: subprocess.Popen) -> int | None:
    """SIGKILL the process of a worker while it runs a ``task`` (a function's name); its pid, or
    None if the run ended first."""
    while proc.poll() is None:
        for address, keys in client.processing().items():
            if any(str(key).startswith(task) for key in keys):
                pid = client.run(os.getpid, workers=[address])[address]
                os.kill(pid, signal.SIGKILL)
                return pid
        time.sleep(0.01)
    return None


@pytest.mark.slow
def test_a_cluster_that_loses_workers_mid_run_gives_the_local_pool_result(small_survey, small_full, dask_cluster,
                                                                         tmp_path):
    """``aeromap map --scheduler tcp://…`` on a scheduler and two workers of their own; a worker
    is killed while it extracts features, one while it matches pairs and one while it blends a
    window: each is replaced (its nanny starts it again), its task redone, and the orthophoto is
    the local pool's."""
    clean, _ = small_full
    address, client = dask_cluster
    out = tmp_path / "cluster"
    proc = subprocess.Popen(map_command(small_survey / "images", out, 0.1, "--scheduler", address),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    killed = [kill_a_busy_worker(client, task, proc) for task in ("_extract_task", "match_batch", "_blend_task")]
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert None not in killed
    client.wait_for_workers(2, timeout=120)
    assert not set(client.run(os.getpid).values()) & set(killed)      # all replaced
    np.testing.assert_array_equal(read_ortho(out), read_ortho(clean))


@pytest.mark.slow
def test_memory_does_not_grow_with_the_blended_mosaic(small_survey, small_full, tmp_path):
    """4× the output pixels; peak memory (with the worker processes) within 1.5×. The poses and
    DTM of the full run, so that only the blended mosaic differs."""
    clean, _ = small_full
    known = ("--cameras", str(clean / "cameras.json"), "--dem", str(clean / "dtm.tif"))
    peaks, pixels = {}, {}
    for res in (0.02, 0.01):
        stages = map_in_process(small_survey / "images", tmp_path / str(res), res, *known)
        peaks[res] = stages["ortho"]["peak_mb"]
        pixels[res] = stages["ortho"]["pixels"]
    print(f"pixels ×{pixels[0.01] / pixels[0.02]:.1f}: ortho peak {peaks[0.02]:.0f} → {peaks[0.01]:.0f} MB")
    assert pixels[0.01] >= 3.9 * pixels[0.02]
    assert peaks[0.01] <= 1.5 * peaks[0.02]
