"""XYZ tiles: placed where morecantile says, pixels equal to the COG warped independently."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import rasterio
from rasterio.enums import Resampling
from rasterio.transform import from_bounds
from rasterio.vrt import WarpedVRT
from rasterio.warp import transform

from aeromap.rasters import CogWriter, Grid
from aeromap.web.tiles import (
    TILE,
    WEB_MERCATOR,
    TileRenderer,
    decode,
    parent_from_children,
    render_layer,
    tile_path,
    tile_res,
    tileset_of,
    write_pmtiles,
)

CRS_UTM = "EPSG:32632"
LEFT, TOP, RES = 500000.0, 5200000.0, 0.1          # 9° E, 46.9° N
SHAPE = (1500, 1800)
MARK = (700, 900)                                  # (row, col) of a white square's centre


def texture(shape: tuple[int, int], seed: int = 0) -> np.ndarray:
    """Smooth random RGB (3, rows, cols) uint8: a few octaves of blurred noise."""
    rng = np.random.default_rng(seed)
    out = np.zeros((3,) + shape, np.float32)
    for sigma in (3, 12, 40):
        noise = rng.normal(0, 1, (3,) + shape).astype(np.float32)
        out += np.stack([cv2.GaussianBlur(b, (0, 0), sigma) * sigma for b in noise])
    out = (out - out.min()) / np.ptp(out) * 200 + 20
    return out.astype(np.uint8)


@pytest.fixture(scope="module")
def cog(tmp_path_factory):
    """An RGBA COG in UTM 32N: texture, a white 9 × 9 px square at MARK, a transparent corner."""
    path = tmp_path_factory.mktemp("cog") / "ortho.tif"
    grid = Grid(rasterio.crs.CRS.from_string(CRS_UTM), LEFT, TOP, RES, SHAPE)
    rgb = texture(SHAPE)
    r, c = MARK
    rgb[:, r - 4:r + 5, c - 4:c + 5] = 255
    alpha = np.full(SHAPE, 255, np.uint8)
    alpha[:300, :400] = 0
    with CogWriter(path, grid) as writer:
        writer.write(rasterio.windows.Window(0, 0, SHAPE[1], SHAPE[0]), np.concatenate([rgb, alpha[None]]))
    return path


@pytest.fixture(scope="module")
def tiles(cog, tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiles") / "ortho"
    tileset = tileset_of(cog)
    report = render_layer(cog, folder, tileset, workers=2)
    return folder, tileset, report


def test_zoom_range_follows_the_pixel_size(cog, tiles):
    _, tileset, _ = tiles
    lat = transform(CRS_UTM, "EPSG:4326", [LEFT], [TOP])[1][0]
    assert 1 / math.sqrt(2) <= tile_res(tileset.maxzoom, lat) / RES <= math.sqrt(2)
    extent = max(SHAPE) * RES
    assert tile_res(tileset.minzoom, lat) * TILE >= extent > tile_res(tileset.minzoom + 1, lat) * TILE


def test_tiles_written_are_those_morecantile_lists_over_the_data(tiles):
    folder, tileset, report = tiles
    written = {tuple(int(p) for p in (f.parent.parent.name, f.parent.name, f.stem))
               for f in folder.glob("*/*/*.png")}
    expected = {(t.z, t.x, t.y) for z in range(tileset.minzoom, tileset.maxzoom + 1) for t in tileset.tiles(z)}
    assert written <= expected and len(written) == report["tiles_written"]
    assert {z for z, _, _ in written} == set(range(tileset.minzoom, tileset.maxzoom + 1))
    assert (folder / "tilejson.json").is_file()


def test_a_known_point_lands_in_the_tile_and_pixel_morecantile_gives(tiles):
    folder, tileset, _ = tiles
    r, c = MARK
    e, n = LEFT + (c + 0.5) * RES, TOP - (r + 0.5) * RES
    (lon,), (lat,) = transform(CRS_UTM, "EPSG:4326", [e], [n])
    for zoom in (tileset.maxzoom, tileset.maxzoom - 1):
        tile = WEB_MERCATOR.tile(lon, lat, zoom)
        b = WEB_MERCATOR.xy_bounds(tile)
        (x,), (y,) = transform("EPSG:4326", "EPSG:3857", [lon], [lat])
        col, row = (x - b.left) / (b.right - b.left) * TILE, (b.top - y) / (b.top - b.bottom) * TILE
        rgba = decode(tile_path(folder, tile.z, tile.x, tile.y))
        white = np.argwhere(rgba[:3].min(axis=0) > 250)
        assert len(white), f"the white square is not in tile {tile}"
        centre = white.mean(axis=0)
        assert abs(centre[0] - row) < 1.0 and abs(centre[1] - col) < 1.0


def test_tile_pixels_equal_the_cog_warped_by_gdal_from_the_same_overview(cog, tiles):
    """Equal within a level where the overview is less than twice as fine as the tile; below the
    coarsest overview (a wider kernel), within 2 levels on average."""
    folder, tileset, _ = tiles
    renderer = TileRenderer(cog)
    checked = 0
    for zoom in range(tileset.minzoom, tileset.maxzoom + 1):
        for tile in list(tileset.tiles(zoom))[::3]:
            path = tile_path(folder, tile.z, tile.x, tile.y)
            if not path.is_file():
                continue
            ll, xy = WEB_MERCATOR.bounds(tile), WEB_MERCATOR.xy_bounds(tile)
            src = renderer.source_for(zoom, (ll.bottom + ll.top) / 2)
            with WarpedVRT(src, crs="EPSG:3857", resampling=Resampling.bilinear, width=TILE, height=TILE,
                           transform=from_bounds(xy.left, xy.bottom, xy.right, xy.top, TILE, TILE)) as vrt:
                expected = vrt.read()
            got = decode(path)
            opaque = (got[3] == 255) & (expected[3] == 255)
            assert opaque.mean() > 0.05 or zoom < tileset.maxzoom
            diff = np.abs(got[:3].astype(int) - expected[:3])[:, opaque]
            if src.res[0] > tile_res(zoom, (ll.bottom + ll.top) / 2) / 2:
                assert diff.max() <= 1, f"tile {tile}: {diff.max()} levels off"
            else:
                assert diff.mean() <= 2, f"tile {tile}: {diff.mean():.1f} levels off on average"
            checked += 1
    assert checked >= 5


def test_overviews_are_used_below_the_native_zoom(cog, tiles):
    _, tileset, _ = tiles
    renderer = TileRenderer(cog)
    lat = (tileset.bounds[1] + tileset.bounds[3]) / 2
    full = renderer.source_for(tileset.maxzoom, lat)
    coarse = renderer.source_for(tileset.minzoom, lat)
    assert coarse.width < full.width / 2
    assert coarse.res[0] <= tile_res(tileset.minzoom, lat) * 1.001


def test_parent_is_the_alpha_weighted_mean_of_its_children():
    rng = np.random.default_rng(1)
    children = [rng.integers(0, 256, (4, TILE, TILE), dtype=np.uint8) for _ in range(3)] + [None]
    for child in children[:3]:
        child[3] = 255
    children[1][3, :, :128] = 0                 # half of one child transparent
    parent = parent_from_children(children)
    a = children[0][:3, :2, :2].reshape(3, -1).mean(axis=1)
    assert np.allclose(parent[:3, 0, 0], a, atol=0.51) and parent[3, 0, 0] == 255
    b = children[1][:3, :2, 128:130].reshape(3, -1).mean(axis=1)   # right half of child 1 → cols 192..
    assert np.allclose(parent[:3, 0, 192], b, atol=0.51)
    assert parent[3, 0, 130] == 0                # child 1's transparent half
    assert parent[3, 200, 200] == 0              # the missing child


def test_pmtiles_archive_holds_every_tile(tiles, tmp_path):
    from pmtiles.reader import MmapSource, Reader

    folder, tileset, report = tiles
    archive = tmp_path / "ortho.pmtiles"
    assert write_pmtiles(folder, archive, tileset) == report["tiles_written"]
    with open(archive, "rb") as fh:
        reader = Reader(MmapSource(fh))
        header = reader.header()
        assert (header["min_zoom"], header["max_zoom"]) == (tileset.minzoom, tileset.maxzoom)
        some = next(folder.glob(f"{tileset.maxzoom}/*/*.png"))
        z, x, y = int(some.parent.parent.name), int(some.parent.name), int(some.stem)
        assert reader.get(z, x, y) == some.read_bytes()
