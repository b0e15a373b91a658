"""``aeromap serve`` driven as WebODM, PyODM and ClusterODM drive a NodeODM: the real PyODM
client from PyPI, raw HTTP as ClusterODM sends it, and the faults a node meets (a killed server,
a cancel mid-stage, parallel tasks, a storm of /info calls, hostile uploads)."""

from __future__ import annotations

import io
import json
import os
import socket
import subprocess
import sys
import time
import uuid as uuidlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import morecantile
import numpy as np
import pytest
import rasterio
import requests
from PIL import Image

from aeromap.serve.api import _output
from aeromap.serve.options import OptionError, check_options
from aeromap.serve.runner import Runner, _group_alive
from aeromap.serve.store import Status, Store, Task
from aeromap.serve.uploads import UploadError, safe_name
from aeromap.simulate import SurveySpec
from aeromap.web.tiles import TileRenderer, tileset_of
from tests.conftest import shared
from tests.nodes import ServerProcess

pyodm = pytest.importorskip("pyodm", reason="pyodm (the NodeODM client, in the test extra) is not installed")
from pyodm.exceptions import NodeResponseError  # noqa: E402

#: 12 photos, 1200 × 900: a full-mode map in about half a minute.
SURVEY = SurveySpec(seed=11, lines=2, photos_per_line=6, image_width=1200, image_height=900, altitude=55.0,
                    buildings=6, trees=30)
CLI = [sys.executable, "-m", "aeromap.cli"]


def photos_of(folder: Path) -> list[str]:
    return sorted(str(p) for p in (folder / "images").glob("*.JPG"))


def cli_map(images: Path, out: Path, *args: str) -> Path:
    subprocess.run([*CLI, "map", str(images), "-o", str(out), "--quiet", *args], check=True, capture_output=True)
    return out / "orthophoto.tif"


def assert_same_raster(a: Path, b: Path) -> None:
    with rasterio.open(a) as ra, rasterio.open(b) as rb:
        assert ra.crs == rb.crs and ra.transform == rb.transform and ra.shape == rb.shape
        assert np.array_equal(ra.read(), rb.read())


@pytest.fixture(scope="module")
def survey(rendered) -> Path:
    return rendered(SURVEY)


@pytest.fixture(scope="module")
def node(tmp_path_factory):
    with ServerProcess(tmp_path_factory.mktemp("node") / "data") as server:
        yield server


# ------------------------------------------------------------------------ units, no server


@pytest.mark.parametrize(("name", "safe"), [
    ("DJI_0001.JPG", "DJI_0001.JPG"), ("../x.jpg", "x.jpg"), ("a/../../b.jpg", "b.jpg"),
    ("C:\\DCIM\\c.jpg", "c.jpg"), ("/etc/passwd", None), (".hidden.jpg", None), ("..", None),
    ("x" * 10_000 + ".jpg", None), ("bad\x00name.jpg", None), ("gcp_list.txt", "gcp_list.txt"), ("été.JPG", "été.JPG"),
])
def test_upload_names_reduced_to_a_safe_base_name(name, safe):
    if safe is None:
        with pytest.raises(UploadError):
            safe_name(name)
    else:
        assert safe_name(name) == safe


def test_options_checked_as_nodeodm_does():
    checked = check_options([{"name": "fast-orthophoto", "value": "true"}, {"name": "no-such-option", "value": 3},
                             {"name": "orthophoto-resolution", "value": 2.5}, {"name": "rerun-from", "value": "ortho"}])
    assert checked == [{"name": "fast-orthophoto", "value": True}, {"name": "orthophoto-resolution", "value": 2.5},
                       {"name": "rerun-from", "value": "ortho"}]
    for bad in ({"name": "orthophoto-resolution", "value": "fine"}, {"name": "dsm", "value": "maybe"},
                {"name": "rerun-from", "value": "meshing"}, {"name": "max-concurrency", "value": 0}):
        with pytest.raises(OptionError, match=bad["name"]):
            check_options([bad])


def test_output_lines_sliced_as_javascript_does(tmp_path):
    (tmp_path / "task_output.txt").write_text("before restart\none\ntwo\n\x1b[32mthree\x1b[0m\n")
    task = Task(uuid="u", name="n", kind="map", date_created=0, options=[], status=Status.RUNNING, committed=True,
                resume=False, error=None, images=0, started=None, processing_ms=0, finished=None, pid=None,
                output_offset=len("before restart\n"), folder=tmp_path)
    assert _output(task, "0") == ["one", "two", "three"]
    assert _output(task, "2") == ["three"]
    assert _output(task, "-2") == ["two", "three"]
    assert _output(task, "9") == [] and _output(task, "x") == ["one", "two", "three"]


def test_finished_tasks_and_stale_uploads_expire(tmp_path):
    store = Store(tmp_path / "data")
    runner = Runner(store, expire_hours=1)
    now_ms = int(time.time() * 1000)
    for name, status, committed, finished, created in [
            ("old", Status.COMPLETED, 1, time.time() - 7200, now_ms), ("new", Status.FAILED, 1, time.time() - 60, now_ms),
            ("running", Status.RUNNING, 1, None, now_ms - 9_000_000), ("stale", Status.QUEUED, 0, None, now_ms - 9_000_000),
            ("uploading", Status.QUEUED, 0, None, now_ms)]:
        uuid = str(uuidlib.uuid4())
        store.create(uuid, name, [], created)
        store.update(uuid, status=int(status), committed=committed, finished=finished)
    runner.expire()
    assert sorted(t.name for t in store.all()) == ["new", "running", "uploading"]
    assert len(list((tmp_path / "data" / "tasks").iterdir())) == 3


# ------------------------------------------------------------------------ the node answers as NodeODM


def test_info_and_options_as_pyodm_reads_them(node):
    client = pyodm.Node("127.0.0.1", node.port)
    info = client.info()
    assert info.engine == "aeromap" and info.cpu_cores >= 1 and info.max_parallel_tasks == 1
    assert tuple(int(v) for v in info.version.split(".")) >= (1, 5, 1)
    assert info.total_memory > info.available_memory > 0
    options = {o.name: o for o in client.options()}
    assert {"fast-orthophoto", "true-ortho", "orthophoto-resolution", "dsm", "dtm", "rerun-from"} <= set(options)
    raw = node.get("/options")
    assert all(set(o) == {"name", "type", "value", "domain", "help"} and isinstance(o["value"], str) for o in raw)
    assert options["rerun-from"].domain == ["", "photos", "poses", "sfm", "terrain", "dsm", "ortho"]


def test_unknown_task_and_bad_calls_answered_as_nodeodm_does(node):
    missing = str(uuidlib.uuid4())
    with pytest.raises(NodeResponseError, match=f"{missing} not found"):
        pyodm.Node("127.0.0.1", node.port).get_task(missing).info()
    assert node.get(f"/task/{missing}/output") == {"error": f"{missing} not found"}
    assert node.post("/task/cancel", data={"uuid": missing}) == {"success": False, "error": f"{missing} not found"}
    assert node.post("/task/remove", json={}) == {"error": "uuid param missing."}
    assert node.post(f"/task/new/upload/{missing}", files=[("images", ("a.jpg", b"x"))]) == \
        {"error": "Invalid uuid (not found)"}
    assert node.post("/task/new/init", headers={"set-uuid": "not-a-uuid"}) == {"error": "Invalid set-uuid: not-a-uuid"}
    bad = node.post("/task/new/init", data={"options": json.dumps([{"name": "dsm", "value": "maybe"}])})
    assert json.loads(bad["error"])[0]["name"] == "dsm"


def test_wrong_token_refused_everywhere(tmp_path):
    with ServerProcess(tmp_path / "data", token="s3cret") as server:
        with pytest.raises(NodeResponseError, match="Invalid authentication token"):
            pyodm.Node("127.0.0.1", server.port, token="wrong").info()
        for path in ("/info", "/options", "/task/list", f"/task/{uuidlib.uuid4()}/info"):
            answer = requests.get(server.url + path, timeout=5)
            assert answer.status_code == 200 and "Invalid authentication token" in answer.json()["error"], path
        assert requests.post(server.url + "/task/new/init", timeout=5).json()["error"].startswith("Invalid auth")
        assert pyodm.Node("127.0.0.1", server.port, token="s3cret").info().engine == "aeromap"


def test_serve_refuses_a_file_as_data_and_a_port_in_use(tmp_path):
    (tmp_path / "data").write_text("not a folder")
    run = subprocess.run([*CLI, "serve", "--data", str(tmp_path / "data"), "--port", "0"], capture_output=True, text=True)
    assert run.returncode == 1 and run.stderr.strip() == f"Error: {tmp_path / 'data'}: is a file, not a folder: " \
                                                         "give another output folder"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        run = subprocess.run([*CLI, "serve", "--data", str(tmp_path / "node"), "--port", str(port)],
                             capture_output=True, text=True, timeout=60)
    assert run.returncode == 1 and "cannot listen there" in run.stderr and "Traceback" not in run.stderr
    assert len(run.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------------------ maps through the real client


@pytest.fixture(scope="module")
def cli_full(survey, tmp_path_factory) -> Path:
    """``aeromap map`` of the survey in full mode, the reference of the server's maps."""
    return cli_map(survey / "images", tmp_path_factory.mktemp("cli") / "map")


@pytest.mark.slow
def test_pyodm_full_map_matches_aeromap_map(node, survey, cli_full, tmp_path):
    client = pyodm.Node("127.0.0.1", node.port)
    seen = []
    task = client.create_task(photos_of(survey), {"dtm": True, "tiles": True}, name="simulated")
    task.wait_for_completion(status_callback=lambda info: seen.append(info.progress), interval=0.5)
    info = task.info()
    assert info.status.value == 40 and info.images_count == 12 and info.name == "simulated"
    assert any(0 < p < 100 for p in seen) and seen == sorted(seen) and info.progress == 100
    lines = task.output()
    assert lines[-1] == "done" and any(line.startswith("[ortho]") for line in lines)
    assert task.output(-2) == lines[-2:]
    task.download_assets(str(tmp_path / "assets"))
    assets = tmp_path / "assets"
    for expected in ("odm_orthophoto/odm_orthophoto.tif", "odm_dem/dtm.tif", "cameras.json", "images.json",
                     "task_output.txt", "odm_report/report.json", "odm_report/shots.geojson"):
        assert (assets / expected).is_file(), expected
    assert not (assets / "odm_dem" / "dsm.tif").exists()          # not asked for
    assert len(list((assets / "orthophoto_tiles").rglob("*.png"))) > 20
    with rasterio.open(assets / "odm_orthophoto" / "odm_orthophoto.tif") as src:
        assert src.crs.to_epsg() // 100 in (326, 327)              # the site's UTM zone
    assert_same_raster(assets / "odm_orthophoto" / "odm_orthophoto.tif", cli_full)
    assert len(json.loads((assets / "images.json").read_text())) == 12
    zip_url = f"{node.url}/task/{task.uuid}/download/all.zip"
    with requests.get(zip_url, stream=True, timeout=10) as answer:
        assert answer.headers["content-type"] == "application/zip"
        assert int(answer.headers["content-length"]) == (node.data / "tasks" / task.uuid / "all.zip").stat().st_size
    # a restart that asks for the DSM too, from the ortho stage on: the reconstruction is kept,
    # the DSM matched, and the mosaic (on the DTM, as before) the same
    assert task.restart({"dtm": True, "dsm": True, "rerun-from": "ortho"})
    task.wait_for_completion(interval=0.5)
    again = task.output()
    assert "stage ortho: started" in again and "stage dsm: started" in again and "stage sfm: started" not in again
    task.download_assets(str(tmp_path / "again"))
    assert (tmp_path / "again" / "odm_dem" / "dsm.tif").is_file()
    assert not (tmp_path / "again" / "orthophoto_tiles").exists()  # tiles not asked for this time
    assert_same_raster(tmp_path / "again" / "odm_orthophoto" / "odm_orthophoto.tif", cli_full)


@pytest.mark.slow
def test_pyodm_gcp_list_upload_enters_the_adjustment(node, rendered, tmp_path):
    survey = rendered(SurveySpec(**{**SURVEY.__dict__, "gcps": 5}))
    task = pyodm.Node("127.0.0.1", node.port).create_task([*photos_of(survey), str(survey / "gcp_list.txt")])
    task.wait_for_completion(interval=0.5)
    assert task.info().status.value == 40 and task.info().images_count == 12
    assert "gcp_list.txt: ground control" in task.output()
    task.download_assets(str(tmp_path / "assets"))
    report = json.loads((tmp_path / "assets" / "odm_report" / "report.json").read_text())
    assert report["control"]["rmse_m"]["gcp"]["count"] >= 3
    assert report["control"]["rmse_m"]["gcp"]["horizontal"] < 2 * report["gsd_m"]
    assert 'id="control"' in (tmp_path / "assets" / "odm_report" / "report.html").read_text()


@pytest.mark.slow
@pytest.mark.needs_shared_data
def test_pyodm_brighton_beach_matches_aeromap_map(node, tmp_path):
    images = shared("brighton_beach_dji", "images")
    reference = cli_map(images, tmp_path / "cli")
    task = pyodm.Node("127.0.0.1", node.port).create_task(sorted(str(p) for p in images.glob("*.JPG")))
    task.wait_for_completion(interval=1)
    task.download_assets(str(tmp_path / "assets"))
    ortho = tmp_path / "assets" / "odm_orthophoto" / "odm_orthophoto.tif"
    with rasterio.open(ortho) as src:
        assert src.crs.to_epsg() == 32615                          # Brighton Beach, Minnesota: UTM 15N
    assert_same_raster(ortho, reference)


@pytest.mark.slow
def test_cancel_mid_stage_then_restart_with_other_options(node, survey, tmp_path):
    client = pyodm.Node("127.0.0.1", node.port)
    task = client.create_task(photos_of(survey))                   # full mode: long enough to cancel
    deadline = time.time() + 120
    started = ("features", "matching", "mapping", "adjustment", "ortho")
    while node.get(f"/task/{task.uuid}/stage").get("stage") not in started:
        assert time.time() < deadline, "the task never started its sfm stage"
        time.sleep(0.2)
    assert node.get(f"/task/{task.uuid}/info")["status"]["code"] == 20
    pid = _task_pid(node, task.uuid)
    assert pid and _group_alive(pid)
    start = time.time()
    assert task.cancel()
    assert node.wait(task.uuid, codes=(50,), timeout=5)["status"]["code"] == 50
    assert time.time() - start < 5
    assert not _group_alive(pid), "the task's processes outlived the cancel"
    time.sleep(1.5)                                                # and the runner does not call it FAILED
    assert task.info().status.value == 50
    assert task.restart({"fast-orthophoto": True})
    task.wait_for_completion(interval=0.5)
    info = node.get(f"/task/{task.uuid}/info", with_output=0)
    assert info["options"] == [{"name": "fast-orthophoto", "value": True}] and info["status"]["code"] == 40
    assert "stage ortho: started" in info["output"] and info["output"][0].startswith("stage photos")
    reference = cli_map(survey / "images", tmp_path / "quick", "--mode", "quick")
    task.download_assets(str(tmp_path / "assets"))
    assert_same_raster(tmp_path / "assets" / "odm_orthophoto" / "odm_orthophoto.tif", reference)
    # the viewer's tiles are rendered when asked for: as aeromap.web.tiles renders them
    tileset = tileset_of(reference)
    centre = morecantile.tms.get("WebMercatorQuad").tile((tileset.bounds[0] + tileset.bounds[2]) / 2,
                                                         (tileset.bounds[1] + tileset.bounds[3]) / 2, tileset.maxzoom)
    tile_url = f"{node.url}/task/{task.uuid}/web/ortho/{centre.z}/{centre.x}/{centre.y}.png"
    for _ in range(2):                                             # rendered, then read back
        answer = requests.get(tile_url, timeout=10)
        assert answer.status_code == 200 and answer.headers["content-type"] == "image/png"
        served = np.moveaxis(np.asarray(Image.open(io.BytesIO(answer.content)).convert("RGBA")), 2, 0)
        assert np.array_equal(served, TileRenderer(reference).render(centre))
    assert requests.get(f"{node.url}/task/{task.uuid}/web/ortho/{centre.z}/0/0.png", timeout=10).status_code == 404
    for page in ("index.html", "viewer/leaflet/images/layers.png"):       # the viewer's own files, not tiles
        assert requests.get(f"{node.url}/task/{task.uuid}/web/{page}", timeout=10).status_code == 200, page
    assert task.remove()
    with pytest.raises(NodeResponseError, match="not found"):
        task.info()
    assert not (node.data / "tasks" / task.uuid).exists()


def _task_pid(node: ServerProcess, uuid: str) -> int:
    return Store(node.data).get(uuid).pid


# ------------------------------------------------------------------------ ClusterODM's way in


def test_clusterodm_init_parallel_uploads_commit(node, survey):
    wanted = str(uuidlib.uuid4())
    options = json.dumps([{"name": "fast-orthophoto", "value": True}])
    form = {"name": (None, "cluster"), "options": (None, options), "dateCreated": (None, "1700000000000")}
    assert node.post("/task/new/init", headers={"set-uuid": wanted}, files=form) == {"uuid": wanted}
    # a retried init (ClusterODM retries the whole sequence with the same uuid) starts over
    assert node.post("/task/new/init", headers={"set-uuid": wanted}, files=form) == {"uuid": wanted}
    photos = photos_of(survey)
    chunks = [photos[i:i + 3] for i in range(0, len(photos), 3)]

    def upload(chunk: list[str]) -> dict:
        files = [("images", (Path(p).name, Path(p).read_bytes(), "image/jpeg")) for p in chunk]
        return node.post(f"/task/new/upload/{wanted}", files=files)

    with ThreadPoolExecutor(4) as pool:
        assert list(pool.map(upload, chunks)) == [{"success": True}] * len(chunks)
    gcp = "EPSG:32632\n500000 5200000 400 600 450 SIM_0001.JPG gcp1\n"
    assert node.post(f"/task/new/upload/{wanted}", files=[("images", ("gcp_list.txt", gcp.encode()))]) == \
        {"success": True}
    assert node.post(f"/task/new/upload/{wanted}", files={"name": (None, "x")}) == \
        {"error": "Need at least 1 file.", "noRetry": True}
    assert node.post(f"/task/new/commit/{wanted}") == {"uuid": wanted}
    assert node.post(f"/task/new/commit/{wanted}") == {"error": "Invalid uuid (not found)"}
    assert node.post("/task/new/init", headers={"set-uuid": wanted}) == {"error": f"Invalid set-uuid: {wanted}"}
    info = node.wait(wanted)
    assert info["status"]["code"] == 40 and info["imagesCount"] == 12 and info["name"] == "cluster"
    assert info["dateCreated"] == 1700000000000
    assert (node.data / "tasks" / wanted / "gcp" / "gcp_list.txt").read_text() == gcp   # kept for the run
    assert any("gcp_list.txt" in line for line in node.get(f"/task/{wanted}/output"))
    assert {"uuid": wanted} in node.get("/task/list")


# ------------------------------------------------------------------------ faults


@pytest.mark.slow
def test_server_killed_mid_task_finishes_it_on_restart(survey, cli_full, tmp_path):
    server = ServerProcess(tmp_path / "data").start()
    task = pyodm.Node("127.0.0.1", server.port).create_task(photos_of(survey))
    deadline = time.time() + 120
    while server.get(f"/task/{task.uuid}/stage").get("stage") not in ("mapping", "adjustment", "ortho"):
        assert time.time() < deadline
        time.sleep(0.2)
    server.kill()
    with ServerProcess(tmp_path / "data", port=server.port) as again:
        info = again.wait(task.uuid)
        assert info["status"]["code"] == 40, info
        task.download_assets(str(tmp_path / "assets"))
        assert_same_raster(tmp_path / "assets" / "odm_orthophoto" / "odm_orthophoto.tif", cli_full)
        output = again.get(f"/task/{task.uuid}/output")
        assert output.count("stage photos: started") == 2 and output[-1] == "done"


@pytest.mark.slow
def test_two_tasks_at_once_and_info_answers_under_load(survey, tmp_path):
    with ServerProcess(tmp_path / "data", "--parallel", "2") as server:
        client = pyodm.Node("127.0.0.1", server.port)
        coarse = client.create_task(photos_of(survey), {"fast-orthophoto": True, "orthophoto-resolution": 20})
        fine = client.create_task(photos_of(survey), {"fast-orthophoto": True, "orthophoto-resolution": 10})
        both_running, slowest = False, 0.0

        def timed_info(_):
            start = time.perf_counter()
            assert requests.get(server.url + "/info", timeout=5).json()["engine"] == "aeromap"
            return time.perf_counter() - start

        while not both_running:
            codes = [server.get(f"/task/{t.uuid}/info")["status"]["code"] for t in (coarse, fine)]
            both_running = codes == [20, 20]
            assert all(c in (10, 20) for c in codes), codes
            time.sleep(0.05)
        with ThreadPoolExecutor(50) as pool:
            slowest = max(pool.map(timed_info, range(50)))
        assert slowest < 1.0
        for task, res in ((coarse, 0.2), (fine, 0.1)):
            task.wait_for_completion(interval=0.5)
            task.download_assets(str(tmp_path / task.uuid))
            with rasterio.open(tmp_path / task.uuid / "odm_orthophoto" / "odm_orthophoto.tif") as src:
                assert src.res == pytest.approx((res, res))


def test_hostile_upload_names_stay_inside_the_task(node, survey):
    answer = node.post("/task/new/init")
    uuid = answer["uuid"]
    photo = Path(photos_of(survey)[0]).read_bytes()
    results = {}
    for name in ("../x.jpg", "/etc/passwd", "a/../../b.jpg", "y" * 10_000 + ".jpg", "..\\..\\c.jpg"):
        results[name] = node.post(f"/task/new/upload/{uuid}", files=[("images", (name, photo, "image/jpeg"))])
    assert results["../x.jpg"] == {"success": True} and results["a/../../b.jpg"] == {"success": True}
    assert results["..\\..\\c.jpg"] == {"success": True}
    assert "not a photo" in results["/etc/passwd"]["error"] and results["/etc/passwd"]["noRetry"]
    assert "longer than 255 bytes" in results["y" * 10_000 + ".jpg"]["error"]
    folder = node.data / "tasks" / uuid
    assert sorted(p.name for p in (folder / "images").iterdir()) == ["b.jpg", "c.jpg", "x.jpg"]
    outside = [p for p in node.data.rglob("*") if p.is_file() and not p.is_relative_to(node.data / "tasks")
               and p.name not in ("tasks.sqlite", "tasks.sqlite-wal", "tasks.sqlite-shm")]
    assert outside == []
    assert not (node.data.parent / "x.jpg").exists() and not (node.data / "b.jpg").exists()
    node.post(f"/task/new/commit/{uuid}")
    for path in ("%2e%2e/images/x.jpg", "..%2fimages%2fx.jpg", "%2e%2e/%2e%2e/%2e%2e/tasks.sqlite"):
        assert requests.get(f"{node.url}/task/{uuid}/web/{path}", timeout=5).status_code == 404, path
    node.post("/task/remove", data={"uuid": uuid})


def test_oversized_upload_refused_before_it_is_written(tmp_path):
    with ServerProcess(tmp_path / "data", "--max-upload-mb", "1", "--max-task-gb", "0.004") as server:
        uuid = server.post("/task/new/init")["uuid"]
        folder = server.data / "tasks" / uuid
        big = os.urandom(3 << 20)
        answer = server.post(f"/task/new/upload/{uuid}", files=[("images", ("big.jpg", big, "image/jpeg"))])
        assert "larger than 1 MB" in answer["error"] and answer["noRetry"] is True
        assert not any(folder.rglob("*.jpg")) and not any(p.name.endswith(".part") for p in folder.rglob("*"))
        huge = os.urandom(5 << 20)                                  # beyond the task's 4 MB: refused from its length
        answer = server.post(f"/task/new/upload/{uuid}", files=[("images", ("a.jpg", huge, "image/jpeg"))])
        assert "larger than the task may hold" in answer["error"]
        assert [p for p in folder.rglob("*") if p.is_file()] == []


def test_max_images_answered_as_nodeodm_does(tmp_path, survey):
    with ServerProcess(tmp_path / "data", "--max-images", "5") as server:
        assert server.get("/info")["maxImages"] == 5
        files = [("images", (Path(p).name, Path(p).read_bytes(), "image/jpeg")) for p in photos_of(survey)[:6]]
        assert server.post("/task/new", files=files) == {"error": "6 images uploaded, but this node can only "
                                                                  "process up to 5."}
        task = pyodm.Node("127.0.0.1", server.port).create_task(photos_of(survey)[:6])
        info = server.wait(task.uuid)
        assert info["status"] == {"code": 30, "errorMessage": "6 images uploaded, but this node can only process up to 5."}
        one_shot = server.post("/task/new", files=files[:5] + [("name", (None, "one shot")), ("options", (
            None, json.dumps([{"name": "fast-orthophoto", "value": True}])))])
        info = server.wait(one_shot["uuid"])
        assert info["status"]["code"] == 40 and info["name"] == "one shot" and info["imagesCount"] == 5
        assert info["options"] == [{"name": "fast-orthophoto", "value": True}]


@pytest.mark.slow
def test_schemathesis_finds_no_server_error(tmp_path):
    with ServerProcess(tmp_path / "data") as server:
        run = subprocess.run([sys.executable, "-m", "schemathesis.cli", "run", f"{server.url}/openapi.json",
                              "--checks", "not_a_server_error", "--max-examples", "40", "--workers", "2",
                              "--suppress-health-check", "all"], capture_output=True, text=True, timeout=600,
                             cwd=tmp_path)           # its cache folder goes there
        assert run.returncode == 0, run.stdout[-3000:]
        data = server.data
        outside = [p for p in data.rglob("*") if p.is_file() and not p.is_relative_to(data / "tasks")
                   and not p.name.startswith("tasks.sqlite")]
        assert outside == []
