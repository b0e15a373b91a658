"""``aeromap tiles``: a map's rasters as web-map layers with an offline viewer beside them.

Layers: the orthophoto; a hillshade of the DTM/DSM; the changes of ``aeromap change`` as a red
overlay. The latter two are first drawn into RGBA Cloud-Optimised GeoTIFFs (window by window,
with overviews) so that every layer is tiled the same way (:func:`aeromap.web.tiles.render_layer`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rasterio
import rasterio.errors
from rasterio.windows import Window

from aeromap.errors import InputError
from aeromap.rasters import CogWriter, Grid, check_raster
from aeromap.web.tiles import EQUATOR, render_layer, tileset_of, write_pmtiles
from aeromap.web.viewer import Layer, write_viewer

#: Sun for the hillshade: from the north-west, 45° above the horizon.
SUN_AZIMUTH, SUN_ALTITUDE = 315.0, 45.0
#: Colour of changed pixels in the change overlay (RGBA).
CHANGE_RGBA = (255, 40, 40, 170)

Progress = Callable[[str, int, int], None]


def grid_of(src) -> Grid:
    """The :class:`Grid` of a north-up raster with square pixels."""
    t = src.transform
    if t.b or t.d or not math.isclose(t.a, -t.e, rel_tol=1e-6):
        raise InputError(f"{src.name}: only north-up rasters with square pixels can be layered "
                         f"(pixel {t.a:g} × {-t.e:g}, rotation {t.b:g}, {t.d:g})")
    return Grid(src.crs, t.c, t.f, t.a, (src.height, src.width))


def hillshade(heights: np.ndarray, res_e: float, res_n: float) -> np.ndarray:
    """Lambertian shading (0–255) of a (rows, cols) height grid, rows to the south; pixel size
    ``res_e`` × ``res_n`` metres. NaN heights give NaN."""
    gn, ge = np.gradient(heights, -res_n, res_e)          # dz/dN (rows run south), dz/dE
    az, alt = np.radians(SUN_AZIMUTH), np.radians(SUN_ALTITUDE)
    sun = np.array([np.sin(az) * np.cos(alt), np.cos(az) * np.cos(alt), np.sin(alt)])
    shade = (-ge * sun[0] - gn * sun[1] + sun[2]) / np.sqrt(ge ** 2 + gn ** 2 + 1)
    return 255 * np.clip(shade, 0, 1)


def write_hillshade(dem, path, block: int = 1024) -> Path:
    """The hillshade of the DEM at ``dem`` as an RGBA COG at ``path`` (grey, transparent where
    there are no heights), one window (plus a pixel of margin) at a time."""
    with rasterio.open(dem) as src:
        grid = grid_of(src)
        res_n = grid.res * (EQUATOR / 360 if src.crs.is_geographic else src.crs.linear_units_factor[1])
        lat = (src.bounds.bottom + src.bounds.top) / 2
        res_e = res_n * (math.cos(math.radians(lat)) if src.crs.is_geographic else 1.0)
        with CogWriter(path, grid) as writer:
            for window in grid.windows(block):
                padded = Window(window.col_off - 1, window.row_off - 1, window.width + 2, window.height + 2)
                z = src.read(1, window=padded, boundless=True, masked=True, fill_value=src.nodata)
                z = np.ma.filled(z.astype(np.float64), np.nan)
                shade = hillshade(z, res_e, res_n)[1:-1, 1:-1]
                valid = np.isfinite(z[1:-1, 1:-1])
                shade = np.where(np.isfinite(shade), shade, 128)    # edges of the data: flat
                grey = shade.round().astype(np.uint8)
                writer.write(window, np.stack([grey, grey, grey, valid * np.uint8(255)]))
    return Path(path)


def write_change_overlay(change, path, block: int = 1024) -> Path:
    """``change.tif`` of ``aeromap change`` (1 change, 0 none, 255 no data) as an RGBA COG:
    changed pixels red and half transparent, the rest transparent."""
    with rasterio.open(change) as src:
        if src.count != 1 or src.dtypes[0] != "uint8":
            raise InputError(f"{change}: not a change map (one band of 0 / 1 / 255 expected)")
        grid = grid_of(src)
        with CogWriter(path, grid) as writer:
            for window in grid.windows(block):
                changed = src.read(1, window=window) == 1
                writer.write(window, np.stack([changed * np.uint8(v) for v in CHANGE_RGBA]))
    return Path(path)


def publish(ortho, out, *, dem=None, change=None, ext: str = "png", pmtiles: bool = False,
            workers: int | None = None, progress: Progress | None = None) -> dict:
    """Tile the orthophoto (and a hillshade of ``dem``, the ``change`` overlay) into
    ``out/<layer>/`` and write the viewer ``out/index.html``; returns what was written."""
    out = Path(out)
    for label, path in (("orthophoto", ortho), ("DEM", dem), ("change map", change)):
        if path is not None:
            check_raster(path, label)
    sources = [("ortho", "Orthophoto", Path(ortho), False)]
    if dem is not None:
        sources.append(("hillshade", "Hillshade", write_hillshade(dem, out / "sources" / "hillshade.tif"), False))
    if change is not None:
        sources.append(("change", "Changes", write_change_overlay(change, out / "sources" / "change.tif"), True))
    layers, report = [], {}
    for layer_id, name, path, overlay in sources:
        tileset = tileset_of(path)
        tick = (lambda i, n, lid=layer_id: progress(lid, i, n)) if progress else None
        report[layer_id] = render_layer(path, out / layer_id, tileset, ext, workers, tick)
        if pmtiles:
            report[layer_id]["pmtiles"] = str(out / f"{layer_id}.pmtiles")
            write_pmtiles(out / layer_id, out / f"{layer_id}.pmtiles", tileset, ext)
        layers.append(Layer(layer_id, name, tileset.minzoom, tileset.maxzoom, tileset.bounds, overlay, ext))
    report["viewer"] = str(write_viewer(out, layers, title=Path(ortho).stem))
    return report
