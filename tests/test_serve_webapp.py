"""The web app of ``aeromap serve`` (aeromap/serve/static/) in headless Chromium, against a real
server process: photos chosen in the page become a quick-mode map whose viewer draws its tiles,
two such maps give a change-detection task with a "Changes" layer, and ``--token`` is honoured.

The survey is 12 photos from ``aeromap simulate``; a quick map of it takes ≈ 15 s, a change task
≈ 10 s (the module runs in about 1.5 min on 2 cores).
"""

from __future__ import annotations

import io
import json
import os
import re
import subprocess
import sys
import time
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import requests
from PIL import Image

from aeromap.serve.api import TOKEN_ERROR
from tests.nodes import ServerProcess

CHROMIUM = Path(os.environ.get("AEROMAP_CHROMIUM", "/usr/bin/chromium"))

pytestmark = [pytest.mark.slow, pytest.mark.skipif(
    not CHROMIUM.exists(), reason=f"no Chromium at {CHROMIUM} (apt-get install chromium, or set $AEROMAP_CHROMIUM)")]
sync_api = pytest.importorskip(
    "playwright.sync_api", reason="the playwright package is not installed (pip install playwright)")

TASK_TIMEOUT_S = 120
VIEWPORT = {"width": 1280, "height": 860}
VIEWER_BACKGROUND = np.array([0xd4, 0xd4, 0xd4])    # aeromap/web/static/viewer.css
AEROMAP = [sys.executable, "-c", "from aeromap.cli import main; main()"]


# ---------------------------------------------------------------- the server


@contextmanager
def serving(data: Path, *options: str):
    """``aeromap serve --data DATA OPTIONS…`` on a free port, until the end of the block; yields its URL."""
    with ServerProcess(data, *options) as server:
        yield server.url


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> list[Path]:
    """The 12 photos of a small simulated survey (2 lines of 6)."""
    out = tmp_path_factory.mktemp("survey")
    subprocess.run([*AEROMAP, "simulate", str(out), "--lines", "2", "--photos-per-line", "6"],
                   check=True, capture_output=True)
    found = sorted((out / "images").glob("*.JPG"))
    assert len(found) == 12
    return found


@pytest.fixture(scope="module")
def node(tmp_path_factory, photos):
    """A server without a token (``photos`` first, so the render does not compete with it)."""
    with serving(tmp_path_factory.mktemp("node") / "data") as base:
        yield base


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=str(CHROMIUM))
        yield chromium
        chromium.close()


class App:
    """The web app open in a fresh browser context, with its JavaScript errors and requests."""

    def __init__(self, browser, url: str):
        self.context = browser.new_context(viewport=VIEWPORT)
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.requests: list[str] = []
        self.page.on("pageerror", lambda error: self.errors.append(str(error)))
        self.page.on("request", lambda request: self.requests.append(request.url))
        self.page.goto(url)
        self.page.wait_for_selector("#tasks[data-refreshed]", state="attached")

    def row(self, uuid: str):
        return self.page.locator(f'.task[data-uuid="{uuid}"]')

    def start_map(self, photos: list[Path], name: str) -> str:
        """Choose the photos, quick mode and a name, press Start; the new task's uuid."""
        page = self.page
        page.set_input_files("#files", [str(p) for p in photos])
        assert page.locator("#selection").inner_text() == f"{len(photos)} photos chosen."
        page.select_option("#mode", "quick")
        page.fill("#name", name)
        page.click("#start")
        page.wait_for_function("n => document.querySelector('#upload-text').textContent.startsWith(n + ' / ' + n)",
                               arg=len(photos), timeout=30_000)
        row = page.locator(".task").filter(has=page.locator(".name", has_text=re.compile(f"^{re.escape(name)}$")))
        row.wait_for(timeout=10_000)
        return row.get_attribute("data-uuid")

    def wait_finished(self, uuid: str) -> list[float]:
        """Poll the task's row until its status is a final one; the progress values it showed."""
        row, seen = self.row(uuid), []
        deadline = time.monotonic() + TASK_TIMEOUT_S
        while time.monotonic() < deadline:
            seen.append(float(row.locator("progress").evaluate("bar => bar.value")))
            if row.get_attribute("data-status") in ("30", "40", "50"):
                break
            time.sleep(0.25)
        status = row.locator(".status").inner_text()
        assert status == "completed", f"task {uuid} is {status}: {row.inner_text()}"
        return seen

    def map_frame(self, uuid: str):
        """The viewer in #map-frame once it shows the task's map."""
        page = self.page
        page.wait_for_function("u => document.querySelector('#map-frame').dataset.uuid === u", arg=uuid)
        frame = page.locator("#map-frame").element_handle().content_frame()
        frame.wait_for_url(f"**/task/{uuid}/web/index.html*")
        frame.wait_for_function("window.aeromapMap !== undefined")
        return frame

    def close(self) -> None:
        self.context.close()


@pytest.fixture
def app(browser, node):
    opened = App(browser, f"{node}/")
    yield opened
    opened.close()


def tiles_loaded(frame, uuid: str, layer: str) -> None:
    """Wait until the viewer shows loaded tiles of ``layer`` from the task's ``web/`` folder."""
    frame.wait_for_function(
        """(prefix) => [...document.querySelectorAll('img.leaflet-tile-loaded')]
            .filter((img) => img.src.includes(prefix) && img.naturalWidth > 1).length > 0""",
        arg=f"/task/{uuid}/web/{layer}/", timeout=15_000)


def screenshot(locator) -> np.ndarray:
    """The element as RGB, once two screenshots in a row agree (the tiles faded in)."""
    image = None
    for _ in range(20):
        previous, image = image, np.asarray(Image.open(io.BytesIO(locator.screenshot())).convert("RGB"))
        if previous is not None and np.array_equal(previous, image):
            break
        time.sleep(0.3)
    return image


def completed_maps(base: str) -> list[dict]:
    infos = [requests.get(f"{base}/task/{t['uuid']}/info").json() for t in requests.get(f"{base}/task/list").json()]
    return [i for i in infos if i["status"]["code"] == 40 and i["imagesCount"] > 0]


# ---------------------------------------------------------------- tests


def test_quick_map_from_the_page(app, photos):
    """Photos chosen in the page → a quick map: the row's progress passes through intermediate
    values to 100, its stage and console show, and Open map shows its orthophoto's tiles."""
    page = app.page
    uuid = app.start_map(photos, "survey A")
    row = app.row(uuid)
    seen = app.wait_finished(uuid)
    assert any(0 < v < 100 for v in seen), f"no intermediate progress among {sorted(set(seen))}"
    assert seen[-1] == 100
    assert "photos" in row.locator(".stage").inner_text()          # the report's summary: 12 of 12 photos
    row.locator("summary").click()
    output = row.locator(".output").inner_text()
    assert "[ortho]" in output and output.rstrip().endswith("done")
    assert row.locator(".download").is_visible() and row.locator(".cancel").is_hidden()
    assert requests.get(row.locator(".download").evaluate("a => a.href")).content[:2] == b"PK"

    row.locator(".open-map").click()
    frame = app.map_frame(uuid)
    tiles_loaded(frame, uuid, "ortho")
    image = screenshot(page.locator("#map-frame"))
    drawn = np.abs(image.astype(int) - VIEWER_BACKGROUND).max(axis=2) > 12
    assert drawn.mean() > 0.3, f"the viewer drew {drawn.mean():.0%} of the frame"
    assert image[drawn].std(axis=0).mean() > 10, "the map shows no texture"
    assert page.locator("#error").is_hidden()
    assert not app.errors


def test_change_detection_from_the_page(app, node, photos):
    """Two completed maps picked in the change selects → a change task; when it completes its
    map opens by itself, with a "Changes" overlay whose tiles come from the task's change/."""
    page = app.page
    for name in ("survey B", "survey C")[: max(0, 2 - len(completed_maps(node)))]:
        app.wait_finished(app.start_map(photos, name))
    before, after = (m["uuid"] for m in sorted(completed_maps(node), key=lambda m: m["dateCreated"])[-2:])
    page.wait_for_function("n => document.querySelectorAll('#change-after option').length >= n", arg=2)
    page.select_option("#change-before", before)
    page.select_option("#change-after", after)
    known = set(page.locator(".task").evaluate_all("rows => rows.map((r) => r.dataset.uuid)"))
    page.click("#change-run")
    row = page.locator('.task[data-kind="change"]')
    row.wait_for(timeout=10_000)
    uuid = row.get_attribute("data-uuid")
    assert uuid not in known
    assert row.locator(".name").inner_text().startswith("Changes ")
    app.wait_finished(uuid)
    assert "changed area" in row.locator(".stage").inner_text()
    assert page.locator(f'#change-after option[value="{uuid}"]').count() == 0    # not a map to compare

    frame = app.map_frame(uuid)                # opened when it completed, no click
    tiles_loaded(frame, uuid, "ortho")
    assert frame.locator(".leaflet-control-layers-overlays").text_content().strip() == "Changes"
    frame.hover(".leaflet-control-layers")
    frame.locator(".leaflet-control-layers-overlays input").check()
    frame.wait_for_function("document.querySelectorAll('.aeromap-layer-change img.leaflet-tile-loaded').length > 0")
    assert any(f"/task/{uuid}/web/change/" in u for u in app.requests)
    results = requests.get(row.locator(".download").evaluate("a => a.href"))
    assert {"change/change.tif", "change/report.json", "task_output.txt"} <= set(
        zipfile.ZipFile(io.BytesIO(results.content)).namelist())
    assert page.locator("#error").is_hidden()
    assert not app.errors


def test_drop_and_upload_error(app):
    """Files dropped on the drop zone are chosen (photos and .txt kept, the rest left out); an
    upload the server refuses shows its error on the page."""
    page = app.page
    page.evaluate("""() => {
        const data = new DataTransfer();
        data.items.add(new File([], 'empty.jpg', {type: 'image/jpeg'}));
        data.items.add(new File(['x'], 'gcp_list.txt'));
        data.items.add(new File(['x'], 'notes.doc'));
        document.querySelector('#drop').dispatchEvent(new DragEvent('drop', {dataTransfer: data, bubbles: true}));
    }""")
    page.wait_for_function("document.querySelector('#selection').textContent.startsWith('1 photo')")
    assert page.locator("#selection").inner_text() == "1 photo chosen (and 1 text file); 1 other file left out."
    page.click("#start")
    page.wait_for_selector("#error:not([hidden])")
    assert page.locator("#error-text").inner_text() == \
        "The new map could not be started: empty.jpg: the file is empty"
    assert page.locator("#upload-text").inner_text() == "stopped after 0 / 2 files"
    page.click("#error-close")
    assert page.locator("#error").is_hidden()
    assert not app.errors


def test_token(browser, tmp_path, photos):
    """With --token: the page opened with ?token= lists the tasks; without it the page shows the
    token error, and so does the API."""
    with serving(tmp_path / "data", "--token", "secret") as base:
        assert requests.get(f"{base}/task/list").json() == {"error": TOKEN_ERROR}
        token = {"token": "secret"}
        uuid = requests.post(f"{base}/task/new/init", params=token,
                             data={"name": "guarded", "options": json.dumps([{"name": "fast-orthophoto", "value": True}])}
                             ).json()["uuid"]
        with open(photos[0], "rb") as photo:
            assert requests.post(f"{base}/task/new/upload/{uuid}", params=token,
                                 files=[("images", (photos[0].name, photo, "image/jpeg"))]).json() == {"success": True}
        assert requests.post(f"{base}/task/new/commit/{uuid}", params=token).json() == {"uuid": uuid}
        assert requests.post(f"{base}/task/cancel", params=token, data={"uuid": uuid}).json() == {"success": True}

        opened = App(browser, f"{base}/?token=secret")
        try:
            row = opened.row(uuid)
            assert row.locator(".name").inner_text() == "guarded"
            assert row.locator(".status").inner_text() == "canceled"
            assert opened.page.locator("#error").is_hidden()
            assert not opened.errors
        finally:
            opened.close()

        context = browser.new_context()
        try:
            page = context.new_page()
            page.goto(f"{base}/")
            page.wait_for_selector("#error:not([hidden])")
            assert page.locator("#error-text").inner_text() == TOKEN_ERROR
            assert page.locator(".task").count() == 0
        finally:
            context.close()
