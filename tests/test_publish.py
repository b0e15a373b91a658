"""``aeromap tiles``: hillshade and change layers, tile folders, PMTiles and the viewer."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import rasterio
from click.testing import CliRunner
from rasterio.windows import Window
from test_tiles import CRS_UTM, LEFT, TOP, cog  # noqa: F401  (the RGBA COG fixture)

from aeromap.cli import main
from aeromap.rasters import Grid, write_heights
from aeromap.web.publish import CHANGE_RGBA, SUN_ALTITUDE, SUN_AZIMUTH, hillshade, write_change_overlay, write_hillshade


def test_hillshade_of_a_tilted_plane_is_its_lambert_shade():
    rows, cols, res, slope = 40, 50, 0.5, 0.3
    e = np.arange(cols) * res
    heights = np.tile(slope * e, (rows, 1))               # rises to the east
    shade = hillshade(heights, res, res)
    az, alt = math.radians(SUN_AZIMUTH), math.radians(SUN_ALTITUDE)
    normal = np.array([-slope, 0.0, 1.0]) / math.hypot(slope, 1.0)
    sun = np.array([math.sin(az) * math.cos(alt), math.cos(az) * math.cos(alt), math.sin(alt)])
    assert np.allclose(shade, 255 * normal @ sun, atol=1e-6)
    facing_north = hillshade(np.tile(slope * np.arange(rows)[:, None] * res, (1, cols)), res, res)
    assert np.allclose(facing_north, shade)               # the NW sun lights north and west slopes alike
    assert (hillshade(heights[:, ::-1], res, res) < shade - 20).all()   # and east slopes less


def test_hillshade_raster_is_transparent_where_there_are_no_heights(tmp_path):
    grid = Grid(rasterio.crs.CRS.from_string(CRS_UTM), LEFT, TOP, 1.0, (300, 260))
    heights = np.fromfunction(lambda r, c: 0.05 * c + 0.02 * r, grid.shape).astype(np.float32)
    heights[:50, :60] = np.nan
    write_heights(tmp_path / "dem.tif", heights, grid)
    write_hillshade(tmp_path / "dem.tif", tmp_path / "shade.tif", block=128)
    with rasterio.open(tmp_path / "shade.tif") as src:
        rgba = src.read()
        assert src.crs == grid.crs and src.transform == grid.transform
    assert (rgba[3, :50, :60] == 0).all() and (rgba[3, 60:, 70:] == 255).all()
    inner = rgba[0, 60:-2, 70:-2]
    assert inner.max() - inner.min() <= 1                 # a plane: one shade, blocks seamless


def test_change_overlay_colours_changes_only(tmp_path):
    grid = Grid(rasterio.crs.CRS.from_string(CRS_UTM), LEFT, TOP, 0.5, (100, 120))
    change = np.zeros(grid.shape, np.uint8)
    change[20:40, 30:70] = 1
    change[80:, :] = 255
    with rasterio.open(tmp_path / "change.tif", "w", driver="GTiff", width=120, height=100, count=1,
                       dtype="uint8", crs=grid.crs, transform=grid.transform, nodata=255) as dst:
        dst.write(change, 1)
    write_change_overlay(tmp_path / "change.tif", tmp_path / "overlay.tif")
    with rasterio.open(tmp_path / "overlay.tif") as src:
        rgba = src.read(window=Window(0, 0, 120, 100))
    assert tuple(rgba[:, 30, 50]) == CHANGE_RGBA
    assert (rgba[3][change != 1] == 0).all()


@pytest.mark.slow
def test_tiles_command_writes_layers_archives_and_viewer(cog, tmp_path):  # noqa: F811
    grid = Grid(rasterio.crs.CRS.from_string(CRS_UTM), LEFT, TOP, 1.0, (150, 180))
    write_heights(tmp_path / "dtm.tif", np.fromfunction(lambda r, c: np.sin(c / 9) * 3, grid.shape), grid)
    out = tmp_path / "web"
    result = CliRunner().invoke(main, ["tiles", str(cog), "-o", str(out), "--dem", str(tmp_path / "dtm.tif"),
                                       "--pmtiles", "--quiet", "--workers", "1"])
    assert result.exit_code == 0, result.output
    assert "viewer:" in result.output
    for layer in ("ortho", "hillshade"):
        tilejson = json.loads((out / layer / "tilejson.json").read_text())
        assert tilejson["tiles"] == ["{z}/{x}/{y}.png"] and tilejson["minzoom"] <= tilejson["maxzoom"]
        assert (out / f"{layer}.pmtiles").stat().st_size > 0
        assert any((out / layer / str(tilejson["maxzoom"])).glob("*/*.png"))
    layers = (out / "layers.js").read_text()
    assert '"id": "ortho"' in layers and '"id": "hillshade"' in layers
    assert (out / "index.html").is_file()
    bad = CliRunner().invoke(main, ["tiles", str(tmp_path / "dtm.tif"), "-o", str(tmp_path / "bad")])
    assert bad.exit_code == 1 and "RGB or RGBA 8-bit" in bad.output
