"""``OUT/report.html`` (:mod:`aeromap.quality_report`) and ``aeromap report OUT``, on a real map of a
small simulated survey (2 lines of 5 photos, 640 × 480 px; mapped once per module, ≈ 20 s).

The map's report.json does not yet carry ground control, per-photo errors or the residual
histogram (another change adds them): :func:`with_new_keys` writes made-up ones of the documented
form into a copy of the project, so the sections that show them are tested now.
"""

from __future__ import annotations

import base64
import io
import json
import math
import os
import re
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from aeromap.camera import Camera, Pose, load_cameras
from aeromap.cli import main
from aeromap.pipeline import MapConfig, run_map
from aeromap.quality_report import (
    MAX_RASTER_PX,
    REPORT_HTML,
    arrow_scale,
    count_views,
    nice_floor,
    read_decimated,
    write_report_html,
)
from aeromap.simulate import SurveySpec, simulate

CHROMIUM = Path(os.environ.get("AEROMAP_CHROMIUM", "/usr/bin/chromium"))

SURVEY = SurveySpec(seed=1, lines=2, photos_per_line=5, image_width=640, image_height=480)
#: The files of a finished project that the report reads.
PROJECT_FILES = ("report.json", "orthophoto.tif", "dtm.tif", "cameras.json")
NOTE = "not georeferenced: a local frame (made up by the test)"


# ------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def mapped(tmp_path_factory) -> Path:
    """The output folder of a full-mode map of :data:`SURVEY`, report.json as the pipeline wrote it."""
    root = tmp_path_factory.mktemp("report")
    simulate(root / "sim", SURVEY)
    run_map(root / "sim" / "images", root / "map", MapConfig())
    return root / "map"


def copy_project(src: Path, dest: Path) -> Path:
    """The files of :data:`PROJECT_FILES` of ``src`` copied into the new folder ``dest``."""
    dest.mkdir()
    for name in PROJECT_FILES:
        shutil.copy2(src / name, dest / name)
    return dest


def made_up_new_keys(report: dict, cameras: dict) -> dict:
    """``report`` with made-up values of the keys being added elsewhere: ``georeferenced`` and
    ``note``, ``stages.sfm.photos``, ``stages.sfm.residual_histogram`` and ``control``."""
    rng = np.random.default_rng(3)
    sfm = report["stages"]["sfm"]
    sfm["photos"] = [{"image": name, "reprojection_rms_px": float(rng.uniform(0.1, 0.6)), "observations": 800,
                      "gps_residual_m": rng.normal(0, 1.5, 3).round(4).tolist() if i else None}
                     for i, name in enumerate(sorted(cameras))]
    edges = np.linspace(0, 1.5, 16)
    sfm["residual_histogram"] = {"edges": edges.tolist(), "counts": (900 * np.exp(-edges[:-1] / 0.3)).astype(int).tolist()}
    xmin, ymin, xmax, ymax = report["extent"]
    points = []
    for i, role in enumerate(["gcp", "gcp", "gcp", "check", "check"]):
        surveyed = [xmin + (xmax - xmin) * rng.uniform(0.2, 0.8), ymin + (ymax - ymin) * rng.uniform(0.2, 0.8), 420.0]
        residual = rng.normal(0, 0.04, 3).round(6).tolist()
        points.append({"name": f"GCP{i + 1}" if role == "gcp" else f"CHK{i - 2}", "role": role, "surveyed": surveyed,
                       "measured": [s + r for s, r in zip(surveyed, residual)], "residual": residual,
                       "observations": 4 + i,
                       "dropped": [{"image": "SIM_0003.JPG", "error_px": 14.25, "reason": "far from the others"}]
                       if i == 1 else []})
    points.append({"name": "CHK3", "role": "check", "surveyed": [xmin + 5, ymin + 5, 420.0], "measured": None,
                   "residual": None, "observations": 0, "dropped": []})
    report["control"] = {
        "crs": report["crs"], "pixel_scale": 1.0,
        "messages": ["pixel scale detected: 1 (the photos as they are)", "1 observation of GCP2 dropped"],
        "points": points,
        "rmse_m": {"gcp": {"x": 0.0312, "y": 0.02789, "z": 0.0555, "horizontal": 0.04184, "count": 3},
                   "check": {"x": 0.04, "y": 0.0456789, "z": 0.0612345, "horizontal": 0.0607, "count": 2}}}
    report["georeferenced"] = False
    report["note"] = NOTE
    return report


@pytest.fixture(scope="module")
def with_new_keys(mapped, tmp_path_factory) -> Path:
    """A copy of :func:`mapped` whose report.json also has made-up values of the keys another
    change adds (:func:`made_up_new_keys`); its report.html written."""
    out = copy_project(mapped, tmp_path_factory.mktemp("new_keys") / "map")
    report = json.loads((out / "report.json").read_text())
    (out / "report.json").write_text(json.dumps(made_up_new_keys(report, load_cameras(out / "cameras.json")[1])))
    write_report_html(out)
    return out


@pytest.fixture(scope="module")
def plain(mapped, tmp_path_factory) -> Path:
    """A copy of :func:`mapped` (report.json as written, without the new keys), its report.html written."""
    out = copy_project(mapped, tmp_path_factory.mktemp("plain") / "map")
    write_report_html(out)
    return out


# ------------------------------------------------------------------------------ reading the page


class Tables(HTMLParser):
    """The rows of the ``<table id=…>`` of a page: per table id, a list of (row attributes,
    {cell class (its last word, or the cell's index): text})."""

    def __init__(self, page: str):
        super().__init__()
        self.tables: dict[str, list[tuple[dict, dict]]] = {}
        self._table = self._cell = None
        self.feed(page)

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "table":
            self._table = attrs.get("id")
            self.tables.setdefault(self._table, [])
        elif tag == "tr" and self._table:
            self.tables[self._table].append((attrs, {}))
        elif tag == "td" and self._table:
            cells = self.tables[self._table][-1][1]
            self._cell = (attrs.get("class") or str(len(cells))).split()[-1]    # a cell without class: its index
            cells[self._cell] = ""

    def handle_endtag(self, tag):
        if tag == "table":
            self._table = None
        elif tag == "td":
            self._cell = None

    def handle_data(self, data):
        if self._table and self._cell:
            self.tables[self._table][-1][1][self._cell] += data


def page_of(out: Path) -> str:
    return (out / REPORT_HTML).read_text(encoding="utf-8")


def expected_control_rows(report: dict) -> list[list[str]]:
    """The control table's rows as report.json says they must read: name, role, X, Y, Z,
    horizontal, observations."""
    rows = []
    for p in report["control"]["points"]:
        r = p["residual"]
        numbers = [f"{v:.3f}" for v in (*r, math.hypot(r[0], r[1]))] if r is not None else ["–"] * 4
        rows.append([p["name"], p["role"], *numbers, str(p["observations"])])
    return rows


def expected_rmse_rows(report: dict) -> list[list[str]]:
    return [[role, *(f"{report['control']['rmse_m'][role][k]:.3f}" for k in ("x", "y", "z", "horizontal")),
             str(report["control"]["rmse_m"][role]["count"])] for role in ("gcp", "check")]


def assert_self_contained(page: str) -> None:
    """No reference to anything outside the page, no script; every picture an inline PNG that
    decodes, at most about 1000 px wide."""
    for outside in ("http://", "https://", 'src="/', "file:", "<script", "<link"):
        assert outside not in page, outside
    sources = re.findall(r'<img[^>]*\ssrc="([^"]*)"', page)
    assert len(sources) == page.count("<img")
    assert sources
    for src in sources:
        assert src.startswith("data:image/png;base64,"), src[:40]
        with Image.open(io.BytesIO(base64.b64decode(src.split(",", 1)[1], validate=True))) as image:
            image.load()
            assert image.format == "PNG" and 100 < image.width <= 1000 and image.height > 50


# ------------------------------------------------------------------------------ the page


def test_report_of_a_map_as_written(plain):
    """A map as run_map writes it: every section there, no ground control said in a sentence."""
    page = page_of(plain)
    assert_self_contained(page)
    sections = re.findall(r'<section id="([^"]+)"', page)
    assert sections == ["overview", "overlap", "reprojection", "terrain", "ground-control", "rejected-photos",
                        "stages"]
    assert page.count("<img") == 6       # overview, overlap, per photo, histogram, terrain, stages
    assert "No ground control was given." in page
    assert "no reprojection error per photo" not in page and "no histogram" not in page
    assert 'id="note"' not in page
    assert 'id="rejected-none">none<' in page
    report = json.loads((plain / "report.json").read_text())
    assert f"{report['photos_used']} of {report['photos_total']}" in page
    stages = Tables(page).tables["stage-table"]
    assert [row[0]["data-stage"] for row in stages[1:]] == list(report["stages"])


def test_report_with_the_new_keys(with_new_keys):
    page = page_of(with_new_keys)
    assert_self_contained(page)
    assert page.count("<img") == 6       # + reprojection error per photo and its histogram
    assert page.index(f'id="note">{NOTE}<') < page.index('id="overview"')
    assert "No ground control was given." not in page
    assert "<li>pixel scale detected: 1 (the photos as they are)</li>" in page
    assert "GPS residual arrows drawn" in page and "control residual arrows drawn" in page


def test_control_table_cells_are_report_json_values(with_new_keys):
    report = json.loads((with_new_keys / "report.json").read_text())
    tables = Tables(page_of(with_new_keys)).tables
    rows = [row for row in tables["control"] if row[1]]
    got = [[cells[k] for k in ("name", "role", "x", "y", "z", "horizontal", "observations")] for _, cells in rows]
    assert got == expected_control_rows(report)
    assert [(a["data-name"], a["data-role"]) for a, _ in rows] == [(p["name"], p["role"])
                                                                   for p in report["control"]["points"]]
    assert rows[1][1]["dropped"] == "SIM_0003.JPG (14.25 px: far from the others)"
    rmse = [[cells[k] for k in ("role", "x", "y", "z", "horizontal", "count")] for _, cells in tables["rmse"] if cells]
    assert rmse == expected_rmse_rows(report)


def test_a_missing_role_is_no_rmse_row(with_new_keys, tmp_path):
    out = copy_project(with_new_keys, tmp_path / "map")
    report = json.loads((out / "report.json").read_text())
    del report["control"]["rmse_m"]["check"]
    (out / "report.json").write_text(json.dumps(report))
    write_report_html(out)
    rmse = Tables(page_of(out)).tables["rmse"]
    assert [a.get("data-role") for a, cells in rmse if cells] == ["gcp"]


def test_overlap_share_under_three(plain):
    match = re.search(r'id="overlap-under" data-share="([^"]+)">([\d.]+)%<', page_of(plain))
    assert match, "the overlap's share under 3 photos is missing"
    share = float(match[1])
    assert 0 <= share <= 1
    assert abs(float(match[2]) / 100 - share) < 1e-3


def test_count_views_in_front_and_inside_only():
    """A camera 100 m up looking straight down, field of view ±45°: the ground within 100 m
    of the nadir is seen, farther or above the camera (behind it) is not."""
    camera = Camera(101, 101, 50.0, 50.0, 50.0, 50.0)
    down = Pose(np.array([0.0, 0.0, 100.0]), np.diag([1.0, -1.0, -1.0]))
    xyz = np.array([[0, 0, 0], [90, -90, 0], [110, 0, 0], [0, 0, 200], [0, 0, 99]], float).T
    assert count_views({"a": (camera, down)}, xyz).tolist() == [1, 1, 0, 0, 1]
    assert count_views({"a": (camera, down), "b": (camera, down)}, xyz).tolist() == [2, 2, 0, 0, 2]


def test_arrow_scale_is_round():
    assert nice_floor(7.3) == 5 and nice_floor(0.031) == 0.02 and nice_floor(100) == 100
    exaggeration, key = arrow_scale(np.array([0.5, 1.8, np.nan]), 200.0, share=0.1)
    assert (exaggeration, key) == (10.0, 1.0)           # 20 m / 1.8 m → 10; key 1 m
    assert arrow_scale(np.array([]), 200.0) == (1.0, 1.0)


def test_rasters_are_read_decimated(mapped):
    data, transform = read_decimated(mapped / "orthophoto.tif", max_px=300)
    assert max(data.shape[1:]) <= 300 and data.shape[0] == 4
    assert max(read_decimated(mapped / "orthophoto.tif")[0].shape[1:]) <= MAX_RASTER_PX


# ------------------------------------------------------------------------------ the command


def test_cli_report_rebuilds_the_page(with_new_keys, tmp_path):
    out = copy_project(with_new_keys, tmp_path / "map")
    result = CliRunner().invoke(main, ["report", str(out)])
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == f"wrote {out / REPORT_HTML}"
    assert page_of(out) == page_of(with_new_keys).replace(str(with_new_keys.resolve()), str(out.resolve()))


@pytest.mark.parametrize("missing", ["report.json", "orthophoto.tif", "folder"])
def test_cli_report_of_an_unfinished_folder_is_one_line(mapped, tmp_path, missing):
    out = copy_project(mapped, tmp_path / "map")
    if missing == "folder":
        shutil.rmtree(out)
    else:
        (out / missing).unlink()
    result = CliRunner().invoke(main, ["report", str(out)])
    assert result.exit_code == 1
    assert "Traceback" not in result.stdout + result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and str(out) in lines[0], result.stderr
    if missing != "folder":
        assert missing in lines[0]
    assert not (out / REPORT_HTML).exists()


# ------------------------------------------------------------------------------ in a browser


def check_in_chromium(folder: Path) -> None:
    """Open ``folder``'s report.html from the file system without a network: every picture shows,
    the control tables read as its report.json, and nothing is fetched from elsewhere."""
    if not CHROMIUM.exists():
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium, or set $AEROMAP_CHROMIUM)")
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="the playwright package is not installed (pip install playwright)")
    report = json.loads((folder / "report.json").read_text())
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM))
        try:
            context = browser.new_context(offline=True)
            page = context.new_page()
            requests: list[str] = []
            page.on("request", lambda r: requests.append(r.url))
            page.goto((folder / REPORT_HTML).resolve().as_uri())
            page.wait_for_load_state("load")
            shown = page.eval_on_selector_all("img", "els => els.map(e => e.complete && e.naturalWidth)")
            rows = page.eval_on_selector_all(
                "#control tbody tr", "rows => rows.map(r => [r.dataset.name, r.dataset.role, "
                "...Array.from(r.querySelectorAll('td')).slice(2, 7).map(td => td.textContent.trim())])")
            rmse = page.eval_on_selector_all(
                "#rmse tbody tr", "rows => Array.from(rows).map(r => "
                "Array.from(r.querySelectorAll('td')).map(td => td.textContent.trim()))")
        finally:
            browser.close()
    assert len(shown) == 6 and all(width and width > 0 for width in shown), shown
    assert rows == expected_control_rows(report) and rows
    assert rmse == expected_rmse_rows(report)
    assert all(url.startswith(("file:", "data:")) for url in requests), requests


@pytest.mark.slow
def test_page_in_chromium(with_new_keys):
    check_in_chromium(with_new_keys)
