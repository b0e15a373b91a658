"""``aeromap live``: photo by photo into web tiles, equal to the batch quick-mode map, resumable."""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

import cv2
import morecantile
import numpy as np
import pytest
import rasterio
from click.testing import CliRunner
from pyproj import Transformer
from rasterio.crs import CRS
from rasterio.enums import Resampling
from rasterio.vrt import WarpedVRT

from aeromap.cli import main
from aeromap.geodesy import site_crs
from aeromap.live import LiveMap, State
from aeromap.photos import read_photo
from aeromap.pipeline import MapConfig, Mode, run_map
from aeromap.quality import measure_offsets
from aeromap.rasters import Grid
from aeromap.web.tiles import TILE, WEB_MERCATOR, decode, parent_from_children, tile_path, tile_res


def photos(survey: Path) -> list[Path]:
    return sorted((survey / "images").glob("*.JPG"))


def tiles_of(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted((out / "ortho").glob("*/*/*.png"))}


@pytest.fixture(scope="module")
def live_map(small_survey, tmp_path_factory) -> tuple[Path, LiveMap]:
    """Every photo of the small survey added one by one, and the top zoom exported (in UTM)."""
    out = tmp_path_factory.mktemp("live")
    live = LiveMap(out)
    results = [live.add(p) for p in photos(small_survey)]
    assert all("tiles" in r for r in results), results
    live.export(out / "orthophoto.tif")
    live.close()
    return out, live


@pytest.mark.slow
def test_live_map_equals_the_batch_quick_map(small_survey, live_map, tmp_path):
    out, live = live_map
    batch = run_map(small_survey / "images", tmp_path / "batch", MapConfig(mode=Mode.QUICK))
    offsets = measure_offsets(out / "orthophoto.tif", tmp_path / "batch" / "orthophoto.tif", res=batch["gsd_m"],
                              block=128)
    assert len(offsets.shifts) >= 20
    assert offsets.rmse_m < 0.5 * batch["gsd_m"]
    # pixel by pixel too: the same photos blended the same way (the seams' feathering differs a little)
    with rasterio.open(out / "orthophoto.tif") as live_src, rasterio.open(tmp_path / "batch" / "orthophoto.tif") as src:
        assert live_src.crs == src.crs == CRS.from_user_input(batch["crs"])     # the same UTM zone
        with WarpedVRT(src, crs=live_src.crs, transform=live_src.transform, width=live_src.width,
                       height=live_src.height, resampling=Resampling.bilinear) as vrt:
            batch_rgba, live_rgba = vrt.read().astype(int), live_src.read().astype(int)
    both = (batch_rgba[3] == 255) & (live_rgba[3] == 255)
    assert both.sum() > 500_000
    difference = np.abs(batch_rgba[:3] - live_rgba[:3]).max(axis=0)[both]
    assert np.median(difference) <= 3 and np.percentile(difference, 99) <= 40
    # and the batch map is itself far from exact (tag noise): the live map is not the truth either
    truth = measure_offsets(out / "orthophoto.tif", small_survey / "truth" / "ortho.tif", res=batch["gsd_m"],
                            block=128)
    assert truth.rmse_m > 5 * offsets.rmse_m


def test_orthophoto_is_a_cog_in_the_site_utm_zone(small_survey, live_map):
    """The exported orthophoto lies in the UTM zone ``aeromap map`` picks for the same photos, at
    the top zoom's pixel size, and holds the tiles' pixels at the same places (warped here
    independently: pyproj and OpenCV instead of GDAL)."""
    out, live = live_map
    tags = [read_photo(p) for p in photos(small_survey)]
    with rasterio.open(out / "orthophoto.tif") as src:
        assert src.crs == CRS.from_user_input(site_crs([t.lat for t in tags], [t.lon for t in tags]))
        assert src.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG" and src.overviews(1)
        assert src.count == 4 and src.dtypes[0] == "uint8" and src.res[0] == src.res[1]
        lat = float(np.mean([t.lat for t in tags]))
        assert abs(src.res[0] / tile_res(live.state.site.zoom, lat) - 1) < 0.05
        grid = Grid(src.crs, src.bounds.left, src.bounds.top, src.res[0], src.shape)
        ortho = src.read().astype(int)
    tiles = _tiles_on(out, live.state.site.zoom, grid).astype(int)
    both = (tiles[3] == 255) & (ortho[3] == 255)
    assert both.sum() > 0.8 * both.size
    difference = np.abs(tiles[:3] - ortho[:3]).max(axis=0)[both]
    assert np.median(difference) <= 1 and np.percentile(difference, 99) <= 3
    with rasterio.open(small_survey / "truth" / "ortho.tif") as truth:
        assert truth.crs == src.crs


def _tiles_on(out: Path, zoom: int, grid: Grid) -> np.ndarray:
    """The top-zoom tiles sampled (bilinear) at the pixel centres of ``grid``: (4, rows, cols) uint8."""
    found = {(int(f.parent.name), int(f.stem)): f for f in (out / "ortho" / str(zoom)).glob("*/*.png")}
    x0, y0 = min(x for x, _ in found), min(y for _, y in found)
    mosaic = np.zeros(((max(y for _, y in found) - y0 + 1) * TILE, (max(x for x, _ in found) - x0 + 1) * TILE, 4),
                      np.uint8)
    for (x, y), path in found.items():
        mosaic[(y - y0) * TILE:(y - y0 + 1) * TILE, (x - x0) * TILE:(x - x0 + 1) * TILE] = np.moveaxis(decode(path), 0, 2)
    corner = WEB_MERCATOR.xy_bounds(morecantile.Tile(x0, y0, zoom))
    px = (corner.right - corner.left) / TILE
    e, n = np.meshgrid(*grid.centres())
    x, y = Transformer.from_crs(grid.crs, "EPSG:3857", always_xy=True).transform(e, n)
    cols, rows = ((x - corner.left) / px - 0.5).astype(np.float32), ((corner.top - y) / px - 0.5).astype(np.float32)
    return np.moveaxis(cv2.remap(mosaic, cols, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT), 2, 0)


def test_parents_are_merged_from_their_children(live_map):
    out, live = live_map
    site = live.state.site
    parents = sorted((out / "ortho" / str(site.zoom - 1)).glob("*/*.png"))
    assert parents
    for path in parents[:: max(1, len(parents) // 5)]:
        x, y = int(path.parent.name), int(path.stem)
        children = [decode(tile_path(out / "ortho", site.zoom, 2 * x + dx, 2 * y + dy))
                    for dy in (0, 1) for dx in (0, 1)]
        assert np.array_equal(decode(path), parent_from_children(children))
    lowest = list((out / "ortho" / str(site.minzoom)).glob("*/*.png"))
    assert 1 <= len(lowest) <= 4


def test_viewer_and_state_follow_each_photo(small_survey, live_map):
    out, live = live_map
    state = json.loads((out / "live" / "state.json").read_text())
    assert set(state["done"]) == {p.name for p in photos(small_survey)}
    assert state["version"] == len(state["done"])
    layers = (out / "layers.js").read_text()
    assert f'"version": {state["version"]}' in layers and '"live": true' in layers
    assert (out / "index.html").is_file() and (out / "viewer" / "viewer.js").is_file()


def test_a_photo_added_twice_changes_nothing(small_survey, tmp_path):
    live = LiveMap(tmp_path)
    for p in photos(small_survey)[:2]:
        live.add(p)
    live.close()
    before = tiles_of(tmp_path)
    live = LiveMap(tmp_path)
    live.add(photos(small_survey)[1])
    live.close()
    after = tiles_of(tmp_path)
    assert before.keys() == after.keys()
    for key in before:
        assert np.array_equal(_pixels(before[key]), _pixels(after[key])), f"{key} changed"


def _pixels(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def test_restart_continues_where_it_stopped(small_survey, live_map, tmp_path):
    out, _ = live_map
    images = photos(small_survey)
    first = LiveMap(tmp_path)
    for p in images[:3]:
        first.add(p)
    first.close()                                           # stopped after three photos
    second = LiveMap(tmp_path)
    assert len(second.state.done) == 3
    watch = tmp_path / "watch"
    watch.mkdir()
    for p in images:                                        # same size and time: the first three are known
        shutil.copy2(p, watch / p.name)
    done = []
    second.watch(watch, idle_exit_s=0.5, on_photo=done.append)
    second.close()
    assert [r["image"] for r in done] == [p.name for p in images[3:]]
    uninterrupted = tiles_of(out)
    resumed = tiles_of(tmp_path)
    assert uninterrupted.keys() == resumed.keys()
    for key in uninterrupted:
        assert np.array_equal(_pixels(uninterrupted[key]), _pixels(resumed[key])), f"{key} differs"


@pytest.mark.slow
def test_watch_waits_for_photos_to_land_and_skips_bad_ones(small_survey, tmp_path):
    watch, out = tmp_path / "watch", tmp_path / "out"
    watch.mkdir()
    images = photos(small_survey)[:3]
    results: list[dict] = []
    live = LiveMap(out)
    stop = threading.Event()
    watcher = threading.Thread(target=live.watch, args=(watch, stop), kwargs={"on_photo": results.append})
    watcher.start()
    try:
        for p in images:                                     # written slowly, as from a card
            data = p.read_bytes()
            with open(watch / p.name, "wb") as fh:
                for i in range(0, len(data), len(data) // 4 + 1):
                    fh.write(data[i:i + len(data) // 4 + 1])
                    fh.flush()
                    time.sleep(0.15)
        (watch / "BROKEN.JPG").write_bytes(images[0].read_bytes()[:5000])
        (watch / "notes.txt").write_text("not a photo")
        deadline = time.time() + 60
        while len(results) < 4 and time.time() < deadline:
            time.sleep(0.1)
    finally:
        stop.set()
        watcher.join()
        live.close()
    mapped = [r["image"] for r in results if "tiles" in r]
    assert mapped == [p.name for p in images]                 # each once, whole
    rejected = [r for r in results if "rejected" in r]
    assert len(rejected) == 1 and "BROKEN.JPG" in rejected[0]["rejected"]
    assert State.load(out / "live" / "state.json").rejected.keys() == {"BROKEN.JPG"}


def test_live_command(small_survey, tmp_path):
    result = CliRunner().invoke(main, ["live", str(small_survey / "images"), "-o", str(tmp_path / "out"),
                                       "--idle-exit", "0.5"])
    assert result.exit_code == 0, result.output
    assert "8 photos mapped" in result.output and (tmp_path / "out" / "orthophoto.tif").is_file()
    missing = CliRunner().invoke(main, ["live", str(tmp_path / "nowhere"), "-o", str(tmp_path / "o2")])
    assert missing.exit_code == 1 and "not a folder" in missing.output


def test_ctrl_c_stops_after_the_photo_being_mapped(small_survey, tmp_path):
    import os
    import signal

    from aeromap.live import stop_on_interrupt

    live = LiveMap(tmp_path / "out")
    results: list[dict] = []

    def interrupt_after_first(result: dict) -> None:
        results.append(result)
        if len(results) == 1:
            os.kill(os.getpid(), signal.SIGINT)            # as Ctrl-C would, mid-flight

    before = signal.getsignal(signal.SIGINT)
    with stop_on_interrupt() as stop:
        live.watch(small_survey / "images", stop, on_photo=interrupt_after_first)
    live.close()
    assert len(results) == 1 and "tiles" in results[0]
    state = State.load(tmp_path / "out" / "live" / "state.json")
    assert list(state.done) == [results[0]["image"]]
    assert signal.getsignal(signal.SIGINT) == before
