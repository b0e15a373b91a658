"""Blind spots over a DSM: the pyramid walk against a brute-force ray march."""

from __future__ import annotations

import numpy as np
import pytest
from rasterio.crs import CRS

from aeromap.rasters import Grid
from aeromap.terrain import sample_grid
from aeromap.visibility import TOLERANCE_M, HeightPyramid, hidden

CRS_UTM = CRS.from_epsg(32632)
DSM_GRID = Grid(CRS_UTM, 0.0, 200.0, 0.25, (800, 800))


@pytest.fixture(scope="module")
def dsm() -> np.ndarray:
    """Level ground with a 10 m box (E 75–85, N 115–125) and a long 6 m block."""
    heights = np.zeros(DSM_GRID.shape, np.float32)
    heights[300:340, 300:340] = 10.0
    heights[500:520, 100:180] = 6.0
    return heights


def brute_force(grid: Grid, camera: np.ndarray, heights: np.ndarray, step: float = 0.02) -> np.ndarray:
    """Every ray marched in steps of ``step`` metres, the DSM sampled bilinearly at each."""
    e, n = grid.centres()
    ee, nn = np.meshgrid(e, n)
    geo = np.array([DSM_GRID.left, DSM_GRID.top, DSM_GRID.res])
    h = np.empty(grid.shape, np.float32)
    sample_grid(heights, geo, e, n, h)
    d = np.stack([camera[0] - ee, camera[1] - nn, camera[2] - h])
    run = np.hypot(d[0], d[1])
    out = np.zeros(grid.shape, bool)
    rows, cols = heights.shape
    clear = ((np.nanmax(heights) + 1 - h) * run / d[2]).max()   # beyond, every ray is above the DSM
    for s in np.arange(DSM_GRID.res, min(run.max(), clear), step):
        t = s / run
        x, y, z = ee + d[0] * t, nn + d[1] * t, h + d[2] * t
        fc = ((x - geo[0]) / geo[2] - 0.5).clip(0, cols - 1.001)
        fr = ((geo[1] - y) / geo[2] - 0.5).clip(0, rows - 1.001)
        r, c = fr.astype(int), fc.astype(int)
        a, b = fr - r, fc - c
        surface = ((1 - a) * ((1 - b) * heights[r, c] + b * heights[r, c + 1])
                   + a * ((1 - b) * heights[r + 1, c] + b * heights[r + 1, c + 1]))
        out |= (t < 1) & (surface > z + TOLERANCE_M)
    return out


@pytest.mark.slow
def test_blind_spots_match_a_brute_force_march(dsm):
    camera = np.array([40.0, 80.0, 90.0])
    grid = Grid(CRS_UTM, 50.0, 150.0, 0.1, (500, 500))
    got, expected = hidden(grid, camera, dsm, DSM_GRID), brute_force(grid, camera, dsm)
    assert expected.mean() > 0.03                      # the box's shadow is there
    assert (got == expected).mean() > 0.9995


def test_the_lattice_shortcut_changes_nothing(dsm):
    camera = np.array([150.0, 20.0, 70.0])
    fine = Grid(CRS_UTM, 60.0, 140.0, 0.025, (1200, 1200))   # lattice every 5 pixels
    pyramid = HeightPyramid.of(dsm)
    got = hidden(fine, camera, dsm, DSM_GRID, pyramid)
    every_pixel = hidden(fine, camera, dsm, DSM_GRID, pyramid, lattice=False)
    assert every_pixel.mean() > 0.02
    assert (got == every_pixel).mean() > 0.9999


def test_a_camera_overhead_sees_the_roof_and_all_but_the_foot_of_its_walls(dsm):
    camera = np.array([80.0, 120.0, 200.0])                 # above the box's centre, 200 m up
    grid = Grid(CRS_UTM, 70.0, 130.0, 0.1, (200, 200))
    blind = hidden(grid, camera, dsm, DSM_GRID)
    e, n = grid.centres()
    ee, nn = np.meshgrid(e, n)
    outside = np.maximum(np.abs(ee - 80.0), np.abs(nn - 120.0)) - 5.0   # distance beyond the walls
    assert not blind[outside < -0.3].any()                  # the roof
    assert not blind[outside > 0.3].any()                   # rays clear the wall from 0.26 m out


def test_pyramid_levels_hold_the_highest_surface():
    rng = np.random.default_rng(3)
    heights = rng.uniform(0, 20, (37, 53)).astype(np.float32)
    heights[5, 7] = np.nan
    pyramid = HeightPyramid.of(heights)
    assert pyramid.top == pytest.approx(np.nanmax(heights))
    rows, cols = pyramid.shapes[2]
    level = pyramid.data[pyramid.offsets[2]: pyramid.offsets[2] + rows * cols].reshape(rows, cols)
    block = np.nan_to_num(heights[:4, :4], nan=-np.inf).max()
    assert level[0, 0] >= block
    assert tuple(pyramid.shapes[-1]) == (1, 1)
