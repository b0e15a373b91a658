"""XYZ web-map tiles (256 px, web mercator, y from the top) from rasters, and PMTiles archives.

``aeromap tiles`` renders each zoom level straight from the source's overviews: a tile at zoom z
is warped (GDAL, bilinear, alpha-aware) from the coarsest overview that is still at least as fine
as the tile, so every zoom costs about the same per tile and no tile reads more than its own
window. Tiles are written as ``DIR/<layer>/{z}/{x}/{y}.png`` (or ``.webp``) with transparency
where there is no data; tiles with no data at all are not written. The tile grid is morecantile's
``WebMercatorQuad`` (the one of OSM, Google and Leaflet).

Live mapping (:mod:`aeromap.live`) uses the other half: :func:`parent_from_children` merges four
tiles into their parent, to refresh the pyramid above the tiles a new photo touched, and
:func:`tiles_to_cog` warps the top zoom's tiles back into a COG in the site's UTM CRS.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import imagecodecs
import morecantile
import numpy as np
import rasterio
from rasterio.crs import CRS
from rasterio.enums import Resampling
from rasterio.transform import Affine, from_bounds
from rasterio.warp import reproject, transform_bounds

from aeromap.errors import InputError
from aeromap.execute import make_executor
from aeromap.files import atomic_path
from aeromap.rasters import CogWriter, Grid

TILE = 256
WEB_MERCATOR = morecantile.tms.get("WebMercatorQuad")
#: The tiles' CRS, as rasterio takes it.
WEB_MERCATOR_CRS = CRS.from_epsg(3857)
#: Ground size of a tile at zoom 0 on the equator, metres (2π × the WGS84 semi-major axis).
EQUATOR = 2 * math.pi * 6378137.0
#: Tiles per task handed to a worker.
CHUNK = 64


@dataclass(frozen=True)
class TileSet:
    """What a layer's tiles cover: zooms and lon/lat bounds (west, south, east, north)."""

    minzoom: int
    maxzoom: int
    bounds: tuple[float, float, float, float]

    def tiles(self, zoom: int) -> Iterator[morecantile.Tile]:
        """The tiles at ``zoom`` that meet the bounds."""
        yield from WEB_MERCATOR.tiles(*self.bounds, zooms=[zoom])


def zoom_for(res: float, lat: float) -> int:
    """The zoom whose tile pixels at latitude ``lat`` are nearest (in log scale) to ``res`` metres."""
    return max(0, round(math.log2(EQUATOR * math.cos(math.radians(lat)) / (TILE * res))))


def tile_res(zoom: int, lat: float) -> float:
    """Ground size (metres) of a tile pixel at ``zoom`` and latitude ``lat``."""
    return EQUATOR * math.cos(math.radians(lat)) / (TILE * 2 ** zoom)


def tileset_of(path) -> TileSet:
    """The zooms of a raster: from its pixel size down to the zoom where it fits in one tile."""
    with rasterio.open(path) as src:
        if src.crs is None:
            raise InputError(f"{path}: the raster has no CRS, so it cannot be placed on a web map")
        w, s, e, n = transform_bounds(src.crs, "EPSG:4326", *src.bounds, densify_pts=21)
        lat = (s + n) / 2
        res = _ground_res(src)
        extent = max(src.width * res, src.height * res)
    top = zoom_for(res, lat)
    low = max(0, min(top, int(math.floor(math.log2(EQUATOR * math.cos(math.radians(lat)) / extent)))))
    return TileSet(low, top, (w, s, e, n))


def _ground_res(src) -> float:
    """The raster's pixel size in metres on the ground (for geographic CRSs, at its centre)."""
    res = abs(src.transform.a)
    if src.crs.is_geographic:
        lat = (src.bounds.bottom + src.bounds.top) / 2
        return res * EQUATOR / 360 * math.cos(math.radians(lat))
    return res * src.crs.linear_units_factor[1]


class TileRenderer:
    """Warps tiles from one RGB(A) uint8 raster, opening its overviews as needed.

    Each worker process keeps its own (see :func:`_render_chunk`).
    """

    def __init__(self, path):
        self.path = str(path)
        self._levels: dict[int, rasterio.DatasetReader] = {}
        with rasterio.open(self.path) as src:
            if src.count not in (3, 4) or src.dtypes[0] != "uint8":
                raise InputError(f"{path}: tiles are made from RGB or RGBA 8-bit rasters "
                                 f"(this one has {src.count} band(s) of {src.dtypes[0]})")
            self.factors = src.overviews(1)
            self.res = _ground_res(src)
            self.count = src.count

    def source_for(self, zoom: int, lat: float):
        """The dataset (full resolution or an overview) to warp a tile at ``zoom`` from: the
        coarsest that is at least as fine as the tile."""
        level = -1
        for i, factor in enumerate(self.factors):
            if self.res * factor <= tile_res(zoom, lat) * 1.001:
                level = i
        if level not in self._levels:
            self._levels[level] = rasterio.open(self.path, overview_level=level if level >= 0 else None)
        return self._levels[level]

    def render(self, tile: morecantile.Tile) -> np.ndarray:
        """The tile as (4, 256, 256) uint8 RGBA, alpha 0 where there is no data."""
        xy, ll = WEB_MERCATOR.xy_bounds(tile), WEB_MERCATOR.bounds(tile)
        src = self.source_for(tile.z, (ll.bottom + ll.top) / 2)
        out = np.zeros((4, TILE, TILE), np.uint8)
        alpha = {"src_alpha": 4} if self.count == 4 else {}
        reproject(rasterio.band(src, list(range(1, self.count + 1))), out,
                  dst_transform=from_bounds(xy.left, xy.bottom, xy.right, xy.top, TILE, TILE),
                  dst_crs=WEB_MERCATOR.crs.to_epsg(), resampling=Resampling.bilinear,
                  dst_alpha=4, **alpha)
        return out


def encode(rgba: np.ndarray, ext: str = "png", level: int = 3) -> bytes:
    """A (4, 256, 256) RGBA tile as PNG (lossless, zlib ``level``) or WebP (quality 90) bytes.

    PNG with the "up" filter throughout: as small as libpng's adaptive filters at level 1 and
    40 % faster to write (imagecodecs); level 3 makes files ≈ 10 % smaller than level 1."""
    hwc = np.ascontiguousarray(np.moveaxis(rgba, 0, 2))
    if ext == "png":
        return imagecodecs.png_encode(hwc, level=level, filter=imagecodecs.PNG.FILTER.UP)
    ok, data = cv2.imencode(f".{ext}", cv2.cvtColor(hwc, cv2.COLOR_RGBA2BGRA), [cv2.IMWRITE_WEBP_QUALITY, 90])
    if not ok:
        raise InputError(f"OpenCV cannot encode .{ext} tiles")
    return data.tobytes()


def decode(path) -> np.ndarray | None:
    """A tile file as (4, 256, 256) RGBA, or None if there is none."""
    if not Path(path).is_file():
        return None
    bgra = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if bgra is None:
        return None
    if bgra.shape[2] == 3:
        bgra = cv2.cvtColor(bgra, cv2.COLOR_BGR2BGRA)
    return np.moveaxis(cv2.cvtColor(bgra, cv2.COLOR_BGRA2RGBA), 2, 0)


def tile_path(folder, z: int, x: int, y: int, ext: str = "png") -> Path:
    return Path(folder) / str(z) / str(x) / f"{y}.{ext}"


def write_tile(folder, tile: morecantile.Tile, rgba: np.ndarray, ext: str = "png", level: int = 3) -> bool:
    """Write the tile atomically; a tile without data is removed instead. Returns whether it has data."""
    path = tile_path(folder, tile.z, tile.x, tile.y, ext)
    if not rgba[3].any():
        path.unlink(missing_ok=True)
        return False
    with atomic_path(path) as tmp:
        tmp.write_bytes(encode(rgba, ext, level))
    return True


def parent_from_children(children: list[np.ndarray | None]) -> np.ndarray:
    """The parent of four tiles ``[(x, y), (x+1, y), (x, y+1), (x+1, y+1)]`` at twice their zoom's
    pixel size: (4, 256, 256) RGBA, each pixel the alpha-weighted mean of its 2 × 2 children's
    pixels (missing children are transparent)."""
    mosaic = np.zeros((4, 2 * TILE, 2 * TILE), np.float32)
    for i, child in enumerate(children):
        if child is not None:
            r, c = divmod(i, 2)
            mosaic[:, r * TILE:(r + 1) * TILE, c * TILE:(c + 1) * TILE] = child
    mosaic[:3] *= mosaic[3] / 255.0                                    # premultiplied by alpha
    small = np.stack([cv2.resize(band, (TILE, TILE), interpolation=cv2.INTER_AREA) for band in mosaic])
    small[:3] *= 255.0 / np.maximum(small[3], 1e-3)                    # 2 × 2 means, unpremultiplied
    return (small + 0.5).clip(0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------ a whole layer


def _render_chunk(task: tuple[str, str, str, list[tuple[int, int, int]]]) -> int:
    """Worker: render and write a chunk of tiles of one raster; returns how many have data."""
    path, folder, ext, tiles = task
    if path not in _RENDERERS:
        _RENDERERS[path] = TileRenderer(path)
    renderer = _RENDERERS[path]
    return sum(write_tile(folder, t, renderer.render(t), ext) for t in (morecantile.Tile(*xyz) for xyz in tiles))


_RENDERERS: dict[str, TileRenderer] = {}     # per worker process: each raster opened once


def _chunks(tileset: TileSet) -> Iterator[list[tuple[int, int, int]]]:
    chunk: list[tuple[int, int, int]] = []
    for zoom in range(tileset.maxzoom, tileset.minzoom - 1, -1):
        for t in tileset.tiles(zoom):
            chunk.append((t.x, t.y, t.z))
            if len(chunk) == CHUNK:
                yield chunk
                chunk = []
    if chunk:
        yield chunk


def render_layer(path, folder, tileset: TileSet | None = None, ext: str = "png", workers: int | None = None,
                 progress: Callable[[int, int], None] | None = None) -> dict:
    """Write every tile of the raster at ``path`` into ``folder/{z}/{x}/{y}.<ext>`` and
    ``folder/tilejson.json``, in parallel; returns the tile set and counts."""
    tileset = tileset or tileset_of(path)
    TileRenderer(path)                                   # check the raster before any worker starts
    folder = Path(folder)
    tasks = [(str(path), str(folder), ext, chunk) for chunk in _chunks(tileset)]
    with make_executor(None, workers) as executor:
        written = sum(executor.map(_render_chunk, tasks, progress=progress))
    write_tilejson(folder, tileset, ext, name=Path(path).stem)
    return {"minzoom": tileset.minzoom, "maxzoom": tileset.maxzoom, "bounds": list(tileset.bounds),
            "tiles_written": written}


def write_tilejson(folder, tileset: TileSet, ext: str = "png", name: str = "aeromap") -> None:
    """``folder/tilejson.json`` (TileJSON 3.0.0) with tile URLs relative to it."""
    w, s, e, n = tileset.bounds
    doc = {"tilejson": "3.0.0", "name": name, "scheme": "xyz", "tiles": [f"{{z}}/{{x}}/{{y}}.{ext}"],
           "minzoom": tileset.minzoom, "maxzoom": tileset.maxzoom, "bounds": [w, s, e, n],
           "center": [(w + e) / 2, (s + n) / 2, max(tileset.minzoom, tileset.maxzoom - 3)]}
    with atomic_path(Path(folder) / "tilejson.json") as tmp:
        tmp.write_text(json.dumps(doc, indent=1))


def write_pmtiles(folder, path, tileset: TileSet, ext: str = "png") -> int:
    """Pack the tiles under ``folder`` into one PMTiles v3 archive at ``path``; returns the count."""
    from pmtiles.tile import Compression, TileType, zxy_to_tileid
    from pmtiles.writer import Writer

    found = []
    for zoom in range(tileset.minzoom, tileset.maxzoom + 1):
        for t in tileset.tiles(zoom):
            file = tile_path(folder, t.z, t.x, t.y, ext)
            if file.is_file():
                found.append((zxy_to_tileid(t.z, t.x, t.y), file))
    if not found:
        raise InputError(f"{folder}: no tiles to pack")
    w, s, e, n = tileset.bounds
    e7 = lambda v: int(round(v * 1e7))
    header = {"tile_type": TileType.PNG if ext == "png" else TileType.WEBP,
              "tile_compression": Compression.NONE, "min_lon_e7": e7(w), "min_lat_e7": e7(s),
              "max_lon_e7": e7(e), "max_lat_e7": e7(n), "center_zoom": max(tileset.minzoom, tileset.maxzoom - 3),
              "center_lon_e7": e7((w + e) / 2), "center_lat_e7": e7((s + n) / 2)}
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        writer = Writer(fh)
        for tile_id, file in sorted(found):
            writer.write_tile(tile_id, file.read_bytes())
        writer.finalize(header, {"name": Path(path).stem, "format": ext})
    return len(found)


def tiles_to_cog(folder, zoom: int, grid: Grid, path, ext: str = "png", block: int = 1024) -> Path:
    """The tiles of one zoom under ``folder`` warped onto ``grid`` (any CRS, its pixels about the
    tiles' size; GDAL, bilinear, alpha-aware) as an RGBA COG, one ``block`` × ``block`` window at a
    time: a window reads only the tiles it meets, so memory stays bounded whatever the map's size."""
    if not any(Path(folder).glob(f"{zoom}/*/*.{ext}")):
        raise InputError(f"{folder}: no tiles at zoom {zoom}")
    with CogWriter(path, grid) as writer:
        for window in grid.windows(block):
            part = grid.window_grid(window)
            source = _tiles_under(folder, zoom, part, ext)
            if source is None:                  # no tile there: left transparent
                continue
            rgba = np.zeros((4, *part.shape), np.uint8)
            reproject(source[0], rgba, src_transform=source[1], src_crs=WEB_MERCATOR_CRS,
                      dst_transform=part.transform, dst_crs=grid.crs, resampling=Resampling.bilinear,
                      src_alpha=4, dst_alpha=4)
            writer.write(window, rgba)
    return Path(path)


def _tiles_under(folder, zoom: int, grid: Grid, ext: str) -> tuple[np.ndarray, Affine] | None:
    """The tiles of ``zoom`` under ``grid`` (with a margin of two tile pixels for the interpolation)
    side by side: (4, rows, cols) uint8 RGBA, transparent where a tile is missing, and its affine
    transform in EPSG:3857 (metres, y up); None if none of them exists."""
    size = EQUATOR / 2 ** zoom                           # a tile's side, EPSG:3857 metres
    pad = 2 * size / TILE
    w, s, e, n = transform_bounds(grid.crs, WEB_MERCATOR_CRS, *grid.bounds, densify_pts=21)
    last = 2 ** zoom - 1
    col = lambda x: min(max(int(math.floor((x + EQUATOR / 2) / size)), 0), last)
    row = lambda y: min(max(int(math.floor((EQUATOR / 2 - y) / size)), 0), last)
    x0, x1, y0, y1 = col(w - pad), col(e + pad), row(n + pad), row(s - pad)
    rgba = np.zeros((4, (y1 - y0 + 1) * TILE, (x1 - x0 + 1) * TILE), np.uint8)
    found = False
    for y in range(y0, y1 + 1):
        for x in range(x0, x1 + 1):
            tile = decode(tile_path(folder, zoom, x, y, ext))
            if tile is not None:
                rgba[:, (y - y0) * TILE:(y - y0 + 1) * TILE, (x - x0) * TILE:(x - x0 + 1) * TILE] = tile
                found = True
    if not found:
        return None
    corner = WEB_MERCATOR.xy_bounds(morecantile.Tile(x0, y0, zoom))
    return rgba, Affine(size / TILE, 0.0, corner.left, 0.0, -size / TILE, corner.top)
