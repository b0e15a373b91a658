"""The offline tile viewer (aeromap.web.viewer) in headless Chromium, opened from the file system.

A small tile set is made here (zooms 15–17 over ≈ 1.5 km × 1.5 km, one solid colour per zoom), so
what the page shows can be told from a screenshot: the colour at the centre is the zoom drawn.
"""

from __future__ import annotations

import io
import math
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from aeromap.web.viewer import Layer, write_layers, write_viewer

CHROMIUM = Path(os.environ.get("AEROMAP_CHROMIUM", "/usr/bin/chromium"))

pytestmark = [pytest.mark.slow, pytest.mark.skipif(     # a browser per module: slow
    not CHROMIUM.exists(), reason=f"no Chromium at {CHROMIUM} (apt-get install chromium, or set $AEROMAP_CHROMIUM)")]
sync_api = pytest.importorskip(
    "playwright.sync_api", reason="the playwright package is not installed (pip install playwright)")

#: The tile set's extent (lon/lat west, south, east, north), zooms, and a colour per zoom.
BOUNDS = (8.5301, 47.3634, 8.5499, 47.3766)
MINZOOM, MAXZOOM = 15, 17
COLOURS = {15: (220, 40, 40), 16: (40, 170, 60), 17: (40, 80, 220)}
#: The colour the live test gives zoom 15 while the page is open.
NEW_COLOUR = (230, 200, 20)
VIEWPORT = {"width": 800, "height": 600}
TILE_REQUEST = re.compile(r"/(\w+)/(\d+)/(\d+)/(\d+)\.png")


# ---------------------------------------------------------------- tiles


def tile_index(lon: float, lat: float, z: int) -> tuple[int, int]:
    """The XYZ tile (x, y counted from the top) holding a point at zoom z."""
    n = 2**z
    x = (lon + 180.0) / 360.0 * n
    y = (1.0 - math.asinh(math.tan(math.radians(lat))) / math.pi) / 2.0 * n
    return int(x), int(y)


def tile_range(z: int) -> tuple[range, range]:
    """The x and y ranges of the tiles over :data:`BOUNDS` at zoom z."""
    west, south, east, north = BOUNDS
    x0, y0 = tile_index(west, north, z)
    x1, y1 = tile_index(east, south, z)
    return range(x0, x1 + 1), range(y0, y1 + 1)


def write_tiles(out: Path, layer: str, z: int, rgba: tuple[int, int, int, int], every: int = 1) -> int:
    """Write solid 256 px tiles of one zoom (every ``every``-th one only); the number written."""
    xs, ys = tile_range(z)
    png = io.BytesIO()
    Image.new("RGBA", (256, 256), rgba).save(png, format="PNG")
    count = 0
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            if (i + j) % every == 0:
                path = out / layer / str(z) / str(x) / f"{y}.png"
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(png.getvalue())
                count += 1
    return count


def make_tile_set(out: Path) -> None:
    """The orthophoto tiles: one opaque colour per zoom."""
    for z, rgb in COLOURS.items():
        write_tiles(out, "ortho", z, (*rgb, 255))


ORTHO = Layer("ortho", "Orthophoto", MINZOOM, MAXZOOM, BOUNDS)


# ---------------------------------------------------------------- browser


@dataclass
class Viewer:
    """An open viewer page with what it reported."""

    page: object  # playwright.sync_api.Page
    errors: list[str] = field(default_factory=list)  # uncaught JavaScript errors
    requests: list[str] = field(default_factory=list)  # URLs of the tile requests

    def tiles(self, layer: str = "ortho") -> set[tuple[int, int, int]]:
        """The (z, x, y) tiles of a layer requested so far."""
        found = (TILE_REQUEST.search(url) for url in self.requests)
        return {tuple(map(int, m.groups()[1:])) for m in found if m and m.group(1) == layer}

    def wait_tiles_loaded(self, z: int, layer: str = "ortho", timeout: float = 5000) -> None:
        """Wait until the layer shows <img> tiles of zoom z and all of them are loaded."""
        self.page.wait_for_function(
            """([layer, z]) => {
                const tag = '/' + layer + '/' + z + '/';
                const imgs = [...document.querySelectorAll('.aeromap-layer-' + layer + ' img.leaflet-tile')]
                    .filter(img => img.src.includes(tag));
                return imgs.length > 0 && imgs.every(img => img.complete && img.naturalWidth > 0);
            }""", arg=[layer, z], timeout=timeout)

    def screenshot(self) -> np.ndarray:
        """The page as an RGB array."""
        return np.asarray(Image.open(io.BytesIO(self.page.screenshot())).convert("RGB"))

    def wait_for_colour(self, rgb: tuple[int, int, int], timeout: float = 5.0) -> np.ndarray:
        """Take screenshots until the map's centre shows the colour (tiles fade in); the last one."""
        deadline = time.monotonic() + timeout
        while True:
            image = self.screenshot()
            centre = centre_colour(image)
            if np.all(np.abs(centre - rgb) <= 10) or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        assert np.all(np.abs(centre - rgb) <= 10), f"map centre is {centre.tolist()}, expected {list(rgb)}"
        return self.settled(image)

    def settled(self, image: np.ndarray, timeout: float = 5.0) -> np.ndarray:
        """Screenshots until two in a row are the same (every tile faded in); the last one."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            time.sleep(0.3)
            previous, image = image, self.screenshot()
            if np.array_equal(previous, image):
                break
        return image


def centre_colour(image: np.ndarray, half: int = 20) -> np.ndarray:
    """The median colour of the 40 × 40 px at the centre of a screenshot."""
    h, w = image.shape[:2]
    patch = image[h // 2 - half:h // 2 + half, w // 2 - half:w // 2 + half]
    return np.median(patch.reshape(-1, 3), axis=0)


def share_of_colour(image: np.ndarray, rgb: tuple[int, int, int]) -> float:
    """The share of the screenshot's pixels within 10 of a colour."""
    return float(np.mean(np.all(np.abs(image.astype(int) - rgb) <= 10, axis=2)))


@pytest.fixture(scope="module")
def browser():
    """Headless Debian Chromium, allowed to read files next to the page."""
    with sync_api.sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=str(CHROMIUM), args=["--allow-file-access-from-files"])
        yield chromium
        chromium.close()


@pytest.fixture
def open_viewer(browser):
    """A function opening an index.html via file:// in a fresh context; waits for the map."""
    contexts = []

    def _open(index: Path) -> Viewer:
        context = browser.new_context(viewport=VIEWPORT)
        contexts.append(context)
        page = context.new_page()
        viewer = Viewer(page)
        page.on("pageerror", lambda error: viewer.errors.append(str(error)))
        page.on("request", lambda request: viewer.requests.append(request.url))
        page.goto(index.resolve().as_uri())
        page.wait_for_function("window.aeromapMap !== undefined && window.aeromapVersion !== undefined")
        return viewer

    yield _open
    for context in contexts:
        context.close()


@pytest.fixture(scope="module")
def tile_set(tmp_path_factory) -> Path:
    """An output folder with the orthophoto tiles and the viewer (not live)."""
    out = tmp_path_factory.mktemp("tiles")
    make_tile_set(out)
    write_viewer(out, [ORTHO], title="viewer test")
    return out


# ---------------------------------------------------------------- tests


def test_write_viewer_files(tile_set):
    """index.html, layers.js and the vendored static files are written; layers.js is a call."""
    for name in ("index.html", "layers.js", "viewer/viewer.js", "viewer/viewer.css", "viewer/leaflet/leaflet.js",
                 "viewer/leaflet/leaflet.css", "viewer/leaflet/LICENSE", "viewer/leaflet/images/layers.png"):
        assert (tile_set / name).is_file(), name
    script = (tile_set / "layers.js").read_text()
    assert re.search(r"^aeromapLayers\(\{.*\}\);$", script, re.S | re.M)
    assert '"url": "ortho/{z}/{x}/{y}.png"' in script
    assert "http" not in (tile_set / "index.html").read_text()  # no CDN


def test_loads_and_draws_tiles(tile_set, open_viewer):
    """The page loads cleanly, fits the tiles' bounds, has its controls and draws the tiles."""
    viewer = open_viewer(tile_set / "index.html")
    page = viewer.page
    assert page.locator(".leaflet-control-scale-line").count() == 1
    assert page.locator(".aeromap-coords").count() == 1
    assert page.title() == "viewer test"
    zoom = page.evaluate("aeromapMap.getZoom()")
    assert zoom == MINZOOM  # the ≈ 1.5 km area fits 800 × 600 px at zoom 15, not 16
    assert page.evaluate("aeromapMap.getMaxZoom()") == MAXZOOM + 2
    viewer.wait_tiles_loaded(zoom)
    image = viewer.wait_for_colour(COLOURS[zoom])
    assert share_of_colour(image, COLOURS[zoom]) > 0.3
    assert viewer.tiles() and {z for z, _, _ in viewer.tiles()} == {zoom}
    assert not viewer.errors


def test_zoom_changes_tiles(tile_set, open_viewer):
    """Each zoom level fetches and shows its own tiles; past maxzoom the last level is upscaled."""
    viewer = open_viewer(tile_set / "index.html")
    page = viewer.page
    viewer.wait_tiles_loaded(MINZOOM)
    for z in range(MINZOOM + 1, MAXZOOM + 1):
        page.evaluate("z => aeromapMap.setZoom(z)", z)
        viewer.wait_tiles_loaded(z)
        viewer.wait_for_colour(COLOURS[z])
        assert any(tz == z for tz, _, _ in viewer.tiles())
    page.evaluate("z => aeromapMap.setZoom(z)", MAXZOOM + 2)
    page.wait_for_function("z => aeromapMap.getZoom() === z && !aeromapMap._animatingZoom", arg=MAXZOOM + 2)
    viewer.wait_tiles_loaded(MAXZOOM)
    viewer.wait_for_colour(COLOURS[MAXZOOM])
    requested = viewer.tiles()
    assert max(z for z, _, _ in requested) == MAXZOOM  # no tiles above maxNativeZoom
    for z, x, y in requested:  # none outside the layer's bounds
        xs, ys = tile_range(z)
        assert x in xs and y in ys, (z, x, y)
    assert not viewer.errors


def test_live_update(tmp_path, open_viewer):
    """A higher version in layers.js makes the open page fetch the new tiles and add new layers."""
    make_tile_set(tmp_path)
    write_viewer(tmp_path, [ORTHO], live=True, version=1)
    viewer = open_viewer(tmp_path / "index.html")
    page = viewer.page
    assert page.evaluate("aeromapVersion") == 1
    viewer.wait_tiles_loaded(MINZOOM)
    viewer.wait_for_colour(COLOURS[MINZOOM])

    write_tiles(tmp_path, "ortho", MINZOOM, (*NEW_COLOUR, 255))
    write_tiles(tmp_path, "change", MINZOOM, (255, 0, 0, 128))
    change = Layer("change", "Changes", MINZOOM, MAXZOOM, BOUNDS, overlay=True)
    write_layers(tmp_path, [ORTHO, change], live=True, version=2)
    page.wait_for_function("window.aeromapVersion === 2", timeout=6000)
    viewer.wait_for_colour(NEW_COLOUR)
    assert page.evaluate("performance.getEntriesByType('navigation').length") == 1  # not reloaded
    assert any("?v=2" in url for url in viewer.requests if "/ortho/" in url)
    assert "Changes" in page.locator(".leaflet-control-layers-overlays").inner_text()
    page.wait_for_function("document.querySelectorAll('script[src^=\"layers.js\"]').length === 1")
    assert not viewer.errors


def test_coordinates_follow_mouse(tile_set, open_viewer):
    """Moving the mouse over the map shows its lat, lon (6 decimals) inside the layer's bounds."""
    viewer = open_viewer(tile_set / "index.html")
    page = viewer.page
    coords = page.locator(".aeromap-coords")
    page.mouse.move(380, 280)
    page.mouse.move(420, 330, steps=4)
    page.wait_for_function(
        "/^-?\\d+\\.\\d{6}, -?\\d+\\.\\d{6}$/.test(document.querySelector('.aeromap-coords').textContent)")
    lat, lon = (float(v) for v in coords.inner_text().split(","))
    west, south, east, north = BOUNDS
    assert west < lon < east and south < lat < north
    expected = page.evaluate("(() => { const p = aeromapMap.containerPointToLatLng([420, 330]);"
                             " return [p.lat, p.lng]; })()")
    assert lat == pytest.approx(expected[0], abs=2e-6) and lon == pytest.approx(expected[1], abs=2e-6)
    assert not viewer.errors


def test_layer_switcher(tmp_path, open_viewer):
    """Base layers are radio buttons (orthophoto checked), overlays checkboxes; an overlay with
    missing tiles can be switched on without errors."""
    make_tile_set(tmp_path)
    written = write_tiles(tmp_path, "change", MINZOOM, (255, 0, 0, 128), every=2)  # every other tile missing
    layers = [ORTHO,
              Layer("hillshade", "Hillshade (DTM)", MINZOOM, MAXZOOM, BOUNDS),
              Layer("change", "Changes", MINZOOM, MAXZOOM, BOUNDS, overlay=True)]
    write_viewer(tmp_path, layers)
    viewer = open_viewer(tmp_path / "index.html")
    page = viewer.page
    base = page.locator(".leaflet-control-layers-base label")
    overlays = page.locator(".leaflet-control-layers-overlays label")
    assert [t.strip() for t in base.all_inner_texts()] == ["Orthophoto", "Hillshade (DTM)"]
    assert [t.strip() for t in overlays.all_inner_texts()] == ["Changes"]
    assert page.locator(".leaflet-control-layers-base input[type=radio]").count() == 2
    assert page.locator(".leaflet-control-layers-base input").first.is_checked()
    assert page.locator(".leaflet-control-layers-overlays input[type=checkbox]").count() == 1
    assert not viewer.tiles("hillshade") and not viewer.tiles("change")

    page.hover(".leaflet-control-layers")  # expands the control
    overlays.first.click()
    page.wait_for_function("document.querySelectorAll('.aeromap-layer-change img.leaflet-tile-loaded').length > 0")
    assert viewer.tiles("change")
    assert 0 < written < len(viewer.tiles("change"))  # some requested tiles do not exist
    assert not viewer.errors


def test_published_orthophoto_is_drawn(tmp_path, open_viewer):
    """End to end: an orthophoto tiled by aeromap.web.publish shows in the page, and zooming in
    fetches the next level's tiles."""
    import rasterio
    from test_tiles import cog as cog_fixture

    from aeromap.web.publish import publish

    ortho = cog_fixture.__wrapped__(type("Factory", (), {"mktemp": lambda self, name: tmp_path})())
    publish(ortho, tmp_path / "web", workers=1)
    viewer = open_viewer(tmp_path / "web" / "index.html")
    zoom = viewer.page.evaluate("aeromapMap.getZoom()")
    viewer.wait_tiles_loaded(zoom)
    background = np.array([0xd4, 0xd4, 0xd4])    # viewer.css
    image = viewer.settled(viewer.screenshot())
    h, w = image.shape[:2]
    centre = image[h // 4: 3 * h // 4, w // 4: 3 * w // 4].astype(int)
    drawn = np.abs(centre - background).max(axis=2) > 12
    assert drawn.mean() > 0.6, "the orthophoto is not drawn at the centre of the map"
    with rasterio.open(ortho) as src:
        rgba = src.read(out_shape=(4, 150, 180))
    expected = rgba[:3, rgba[3] == 255].mean(axis=1)
    assert np.abs(centre[drawn].mean(axis=0) - expected).max() < 20, "not the orthophoto's colours"
    assert centre[drawn].std(axis=0).mean() > 4, "the map shows no texture"
    viewer.page.evaluate("aeromapMap.setZoom(aeromapMap.getZoom() + 1)")
    viewer.wait_tiles_loaded(zoom + 1)
    assert {z for z, _, _ in viewer.tiles()} >= {zoom, zoom + 1}
    assert not viewer.errors
