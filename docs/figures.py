"""Make the README's pictures from finished runs (see the README for the commands).

    python docs/figures.py ortho OUT.jpg ORTHO.tif [REFERENCE.tif]   # overview, or side by side
    python docs/figures.py crop OUT.jpg ORTHO.tif COL ROW [WIDTH HEIGHT]   # full resolution
    python docs/figures.py digits OUT.jpg POLARITY IMAGE...   # readings drawn on the images
    python docs/figures.py viewer OUT.jpg INDEX.html [ZOOM_IN]    # the web viewer in Chromium
    python docs/figures.py live OUT.jpg PHOTOS_DIR N...           # the live map after N photos
    python docs/figures.py true OUT.jpg SURVEY LABEL=ORTHO.tif...  # crops around the tallest roofs
    python docs/figures.py serve OUT.jpg URL UUID                 # aeromap serve's web app, a task's map open
    python docs/figures.py change OUT.jpg CHANGE_DIR TRUTH.tif    # before | after, changes found and true
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import rasterio
from rasterio.enums import Resampling
from rasterio.vrt import WarpedVRT


def overview(path: str, width: int, like: str | None = None) -> np.ndarray:
    """An RGB (rows, cols, 3) uint8 overview of a raster, white where there is no data."""
    with rasterio.open(like or path) as grid_src:
        crs, bounds = grid_src.crs, grid_src.bounds
        scale = (bounds.right - bounds.left) / width
        height = int((bounds.top - bounds.bottom) / scale)
    transform = rasterio.transform.from_bounds(*bounds, width, height)
    with rasterio.open(path) as src, WarpedVRT(src, crs=crs, transform=transform, width=width,
                                               height=height, resampling=Resampling.average) as vrt:
        rgb = vrt.read([1, 2, 3])
        alpha = vrt.read(4) if src.count == 4 else np.full(rgb.shape[1:], 255, np.uint8)
    rgb = np.where(alpha > 0, rgb, 255)
    return np.moveaxis(rgb, 0, 2).astype(np.uint8)


def main(out: str, ortho: str, reference: str | None = None, width: int = 640) -> None:
    images = [overview(ortho, width)]
    if reference:
        images = [overview(reference, width, like=ortho), images[0]]
    gap = np.full((images[0].shape[0], 12, 3), 255, np.uint8)
    row = np.hstack([images[0]] + [x for im in images[1:] for x in (gap, im)])
    cv2.imwrite(out, cv2.cvtColor(row, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])


def crop(out: str, ortho: str, col: str, row: str, width: str = "1400", height: str = "1000") -> None:
    """A window of the raster at full resolution, as it is (no resampling)."""
    with rasterio.open(ortho) as src:
        rgb = src.read([1, 2, 3], window=rasterio.windows.Window(int(col), int(row), int(width), int(height)))
    cv2.imwrite(out, cv2.cvtColor(np.moveaxis(rgb, 0, 2), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 88])


def digits(out: str, polarity: str, *images: str) -> None:
    """Each image read on its own (``aeromap digits IMAGE --polarity POLARITY``), the display's
    quadrilateral and the reading drawn on it, in a sheet of tiles 320 px wide."""
    from aeromap.digits.sequence import read_frames

    tiles = []
    for path in images:
        image = cv2.imread(path)
        reading = next(read_frames([(path, image)], polarity=polarity))
        scale = 320 / image.shape[1]
        tile = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        if reading.quad is not None:
            cv2.polylines(tile, [np.round(reading.quad * scale).astype(np.int32)], True, (0, 255, 0), 2)
        tile = cv2.copyMakeBorder(tile, 28, 0, 0, 0, cv2.BORDER_CONSTANT, value=(0, 0, 0))
        cv2.putText(tile, reading.text or "-", (6, 21), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 255, 255), 2)
        tiles.append(tile)
    height = max(t.shape[0] for t in tiles)
    tiles = [cv2.copyMakeBorder(t, 0, height - t.shape[0], 0, 4, cv2.BORDER_CONSTANT, value=(255, 255, 255)) for t in tiles]
    per_row = min(4, len(tiles))
    rows = [np.hstack(tiles[i:i + per_row] + [np.full_like(tiles[0], 255)] * (per_row - len(tiles[i:i + per_row])))
            for i in range(0, len(tiles), per_row)]
    cv2.imwrite(out, np.vstack(rows), [cv2.IMWRITE_JPEG_QUALITY, 88])


def _screenshot(page, index, zoom_in: int = 0, bounds: list[float] | None = None) -> np.ndarray:
    """The page at ``index`` once its tiles are drawn (framed on lon/lat ``bounds`` if given),
    as a BGR image."""
    page.goto(Path(index).resolve().as_uri())
    page.wait_for_function("window.aeromapMap !== undefined && window.aeromapVersion !== undefined")
    if bounds:
        w, s, e, n = bounds
        page.evaluate(f"aeromapMap.fitBounds([[{s}, {w}], [{n}, {e}]])")
    if zoom_in:
        page.evaluate(f"aeromapMap.setZoom(aeromapMap.getZoom() + {zoom_in})")
    page.wait_for_timeout(1500)
    return cv2.imdecode(np.frombuffer(page.screenshot(), np.uint8), cv2.IMREAD_COLOR)


def _browser(width: int = 960, height: int = 640):
    from playwright.sync_api import sync_playwright

    playwright = sync_playwright().start()
    browser = playwright.chromium.launch(executable_path="/usr/bin/chromium")
    return playwright, browser.new_page(viewport={"width": width, "height": height})


def viewer(out: str, index: str, zoom_in: str = "0") -> None:
    playwright, page = _browser()
    cv2.imwrite(out, _screenshot(page, index, int(zoom_in)), [cv2.IMWRITE_JPEG_QUALITY, 88])
    playwright.stop()


def serve(out: str, url: str, uuid: str) -> None:
    """The web app at ``url`` with the finished task ``uuid``'s map open in its viewer."""
    playwright, page = _browser(1280, 820)
    page.goto(url)
    row = page.locator(f'.task[data-uuid="{uuid}"]')
    row.locator(".open-map").click()
    frame = page.frame_locator("#map-frame")
    frame.locator("img.leaflet-tile-loaded").first.wait_for()
    page.wait_for_timeout(2500)
    image = cv2.imdecode(np.frombuffer(page.screenshot(), np.uint8), cv2.IMREAD_COLOR)
    cv2.imwrite(out, image, [cv2.IMWRITE_JPEG_QUALITY, 85])
    playwright.stop()


def report(out: str, html: str) -> None:
    """The top of a quality report (header and overview) beside its ground-control tables."""
    playwright, page = _browser(1100, 1400)
    page.goto(Path(html).resolve().as_uri())
    top = cv2.imdecode(np.frombuffer(page.screenshot(), np.uint8), cv2.IMREAD_COLOR)[:1330]
    tables = page.locator("#control").screenshot(), page.locator("#rmse").screenshot()
    parts = [cv2.imdecode(np.frombuffer(t, np.uint8), cv2.IMREAD_COLOR) for t in tables]
    width = max(p.shape[1] for p in parts)
    right = np.vstack([cv2.copyMakeBorder(p, 0, 20, 0, width - p.shape[1], cv2.BORDER_CONSTANT, value=(255, 255, 255))
                       for p in parts])
    right = cv2.copyMakeBorder(right, 60, max(0, top.shape[0] - right.shape[0] - 60), 20, 20, cv2.BORDER_CONSTANT,
                               value=(255, 255, 255))[:top.shape[0]]
    cv2.imwrite(out, np.hstack([top, right]), [cv2.IMWRITE_JPEG_QUALITY, 85])
    playwright.stop()


def live(out: str, photos: str, *counts: str) -> None:
    """Fly ``aeromap live`` over the photos (in a temporary folder), keep a copy of the web map
    after each of the given numbers of photos, and show the copies side by side, all framed on
    the final map."""
    import shutil
    import tempfile

    from aeromap.live import LiveMap

    with tempfile.TemporaryDirectory() as tmp:
        live_map = LiveMap(Path(tmp) / "map")
        for i, photo in enumerate(sorted(Path(photos).glob("*.JPG")), start=1):
            live_map.add(photo)
            if str(i) in counts:
                shutil.copytree(Path(tmp) / "map", Path(tmp) / str(i), ignore=shutil.ignore_patterns("live"))
        live_map.close()
        playwright, page = _browser(360, 480)
        shots = []
        for count in counts:
            shot = _screenshot(page, Path(tmp) / count / "index.html", bounds=live_map.state.bounds)
            cv2.putText(shot, f"{count} photos", (50, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 2)
            shots.append(shot)
        playwright.stop()
    cv2.imwrite(out, np.hstack(shots), [cv2.IMWRITE_JPEG_QUALITY, 88])


def true(out: str, survey: str, *labelled: str, roofs: int = 2, half_m: float = 16.0) -> None:
    """Crops (2 × ``half_m`` wide) of the simulated survey's truth and of each ``LABEL=ORTHO.tif``
    around its ``roofs`` tallest buildings that the first orthophoto shows whole: one row per
    building, one column per raster; no-data magenta."""
    from scipy import ndimage

    truth = Path(survey) / "truth"
    rasters = [("truth", str(truth / "ortho.tif"))] + [tuple(item.split("=", 1)) for item in labelled]
    with rasterio.open(truth / "dsm.tif") as dsm, rasterio.open(truth / "dtm.tif") as dtm:
        above, transform = dsm.read(1) - dtm.read(1), dsm.transform
    labels, _ = ndimage.label(above > 12)
    boxes = ndimage.find_objects(labels)
    heights = ndimage.maximum(above, labels, range(1, len(boxes) + 1))
    rows = []
    with rasterio.open(rasters[1][1]) as first:
        for i in np.argsort(heights)[::-1]:
            r, c = [(s.start + s.stop) / 2 for s in boxes[i]]
            e, n = transform * (c, r)
            b = first.bounds
            if b.left + half_m < e < b.right - half_m and b.bottom + half_m < n < b.top - half_m:
                rows.append(np.hstack([_crop_around(path, e, n, half_m, label) for label, path in rasters]))
            if len(rows) == roofs:
                break
    cv2.imwrite(out, cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 88])


def _crop_around(path: str, e: float, n: float, half_m: float, label: str, px: int = 320) -> np.ndarray:
    """(px, px, 3) uint8 of ``path`` around (e, n), no-data magenta, ``label`` written on it."""
    transform = rasterio.transform.from_bounds(e - half_m, n - half_m, e + half_m, n + half_m, px, px)
    with rasterio.open(path) as src, WarpedVRT(src, transform=transform, width=px, height=px,
                                               resampling=Resampling.average) as vrt:
        data = vrt.read()
    rgb = np.moveaxis(data[:3], 0, 2).copy()
    if data.shape[0] == 4:
        rgb[data[3] == 0] = (255, 0, 255)
    cv2.rectangle(rgb, (0, 0), (px - 1, px - 1), (255, 255, 255), 2)
    cv2.putText(rgb, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.65, (255, 255, 255), 2)
    return rgb


def change(out: str, folder: str, truth: str, width: int = 1400) -> None:
    """``aeromap change``'s before.png and after.png side by side; on the after, the true
    changes (simulator's truth/changes.tif) tinted green under the red outlines of those found."""
    from aeromap.judge import mask_on

    before, after = (cv2.imread(str(Path(folder) / name)) for name in ("before.png", "after.png"))
    with rasterio.open(Path(folder) / "change.tif") as ref:
        true = mask_on(truth, ref).astype(np.uint8)
    true = cv2.resize(true, (after.shape[1], after.shape[0]), interpolation=cv2.INTER_NEAREST).astype(bool)
    after[true] = (0.5 * after[true] + (0, 110, 0)).astype(np.uint8)
    pair = np.hstack([before, np.full((before.shape[0], 8, 3), 255, np.uint8), after])
    pair = cv2.resize(pair, (width, round(pair.shape[0] * width / pair.shape[1])), interpolation=cv2.INTER_AREA)
    cv2.imwrite(out, pair, [cv2.IMWRITE_JPEG_QUALITY, 88])


if __name__ == "__main__":
    commands = {"ortho": main, "crop": crop, "digits": digits, "viewer": viewer, "live": live, "true": true,
                "report": report, "serve": serve, "change": change}
    commands[sys.argv[1]](*sys.argv[2:]) if sys.argv[1:] and sys.argv[1] in commands else sys.exit(__doc__)
