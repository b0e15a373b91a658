"""fit_dtm: a terrain grid under sparse 3D points, against terrains known analytically."""

import json

import numpy as np
import pytest
import rasterio

from aeromap.errors import ReconstructionError
from aeromap.rasters import Grid, write_heights
from aeromap.terrain import fit_dtm

CRS = "EPSG:32632"
E0, N0 = 500000.0, 5200000.0
SIZE = 200.0            # the site is E0 … E0 + SIZE, N0 … N0 + SIZE
NOISE = 0.05            # ground point heights, m


def ground(e: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The true terrain (m) at world ``e``, ``n``: a tilted plane with gentle hills."""
    x, y = e - E0, n - N0
    return (400 + 0.05 * x - 0.03 * y + 2.5 * np.sin(x / 40) * np.cos(y / 55)
            + 1.5 * np.exp(-((x - 120) ** 2 + (y - 80) ** 2) / 60**2))


def ground_points(rng: np.random.Generator, count: int, hole: float = 0.0) -> np.ndarray:
    """(3, ≤ count) points on the terrain with NOISE, none within ``hole`` m of the site centre."""
    e, n = rng.uniform(E0, E0 + SIZE, count), rng.uniform(N0, N0 + SIZE, count)
    out = np.hypot(e - E0 - SIZE / 2, n - N0 - SIZE / 2) >= hole
    e, n = e[out], n[out]
    return np.vstack([e, n, ground(e, n) + rng.normal(0, NOISE, e.size)])


def elevated_points(rng: np.random.Generator, count: int) -> np.ndarray:
    """(3, count) points 5–20 m above the terrain in clusters: 8 flat roofs (squares 8–16 m across)
    and 6 tree crowns (discs 6–12 m across), each roof or crown denser than the ground."""
    centres = np.array([E0, N0]) + rng.uniform(15, SIZE - 15, (14, 2))
    size = np.r_[rng.uniform(4, 8, 8), rng.uniform(3, 6, 6)]
    top = rng.uniform(5, 20, 14)
    k = rng.integers(0, 14, count)
    tree = k >= 8
    radius, angle = np.sqrt(rng.uniform(0, 1, count)), rng.uniform(0, 2 * np.pi, count)
    u = np.where(tree, radius * np.cos(angle), rng.uniform(-1, 1, count))
    v = np.where(tree, radius * np.sin(angle), rng.uniform(-1, 1, count))
    e, n = centres[k, 0] + u * size[k], centres[k, 1] + v * size[k]
    base = np.where(tree, ground(e, n), ground(centres[k, 0], centres[k, 1]))     # roofs are flat
    height = np.where(tree, np.maximum(top[k], 7) * rng.uniform(0.75, 1.0, count), top[k])
    return np.vstack([e, n, base + height + rng.normal(0, 0.1, count)])


def low_points(rng: np.random.Generator, count: int) -> np.ndarray:
    """(3, count) gross matching errors 5–30 m below the terrain."""
    e, n = rng.uniform(E0, E0 + SIZE, count), rng.uniform(N0, N0 + SIZE, count)
    return np.vstack([e, n, ground(e, n) - rng.uniform(5, 30, count)])


def errors(terrain, margin: float = 10.0) -> np.ndarray:
    """DTM − truth at the cell centres at least ``margin`` m inside the site."""
    e, n = terrain.grid.centres()
    ee, nn = np.meshgrid(e, n)
    inside = ((ee > E0 + margin) & (ee < E0 + SIZE - margin) & (nn > N0 + margin) & (nn < N0 + SIZE - margin))
    return (terrain.heights - ground(ee, nn))[inside]


@pytest.mark.parametrize("res", [2.0, 4.0])
def test_dtm_under_roofs_trees_and_low_outliers(res):
    rng = np.random.default_rng(3)
    xyz = np.hstack([ground_points(rng, 3000), elevated_points(rng, 1000), low_points(rng, 30)])
    terrain, report = fit_dtm(xyz, CRS, res)

    assert terrain.heights.dtype == np.float32 and terrain.heights.shape == terrain.grid.shape
    assert np.isfinite(terrain.heights).all()
    w, s, e, n = terrain.grid.bounds
    assert terrain.grid.res == res
    assert w <= xyz[0].min() - 2 * res and e >= xyz[0].max() + 2 * res       # padded around the points
    assert s <= xyz[1].min() - 2 * res and n >= xyz[1].max() + 2 * res
    err = errors(terrain)
    assert np.sqrt(np.mean(err**2)) < 0.05            # measured 0.025 (2 m), 0.028 (4 m)
    assert np.abs(err).max() < 0.2                    # measured 0.10–0.13; a roof left in gives metres
    assert abs(err.mean()) < 0.02                     # not pulled down onto the lower half of the noise

    assert json.loads(json.dumps(report)) == report
    assert report["points"] == report["points_used"] == 4030
    assert 985 <= report["rejected_above"] <= 1000 + 10       # the roofs and crowns, hardly any ground
    assert 28 <= report["rejected_below"] <= 30 + 10           # the matching errors
    assert 0.6 * NOISE < report["rms_ground_m"] < 1.1 * NOISE     # measured 0.76–0.80 × NOISE
    assert report["converged"] and 1 <= report["iterations"] <= 10
    assert report["grid_shape"] == list(terrain.grid.shape) and report["res_m"] == res


def test_dtm_fills_a_hole_smoothly():
    rng = np.random.default_rng(5)
    xyz = ground_points(rng, 3000, hole=15.0)                 # no point in a disc 30 m across
    terrain, report = fit_dtm(xyz, CRS, 2.0)
    e, n = terrain.grid.centres()
    ee, nn = np.meshgrid(e, n)
    hole = np.hypot(ee - E0 - SIZE / 2, nn - N0 - SIZE / 2) < 15.0
    assert hole.sum() > 150
    err = (terrain.heights - ground(ee, nn))[hole]
    assert np.isfinite(err).all()
    assert np.abs(err).max() < 0.1        # measured 0.05–0.07; the best plane through the truth there: 0.11
    assert report["rejected_above"] == 0 and report["rejected_below"] == 0


def test_dtm_of_a_plane_is_exact_even_beyond_the_points():
    rng = np.random.default_rng(1)
    e, n = rng.uniform(E0, E0 + SIZE, 500), rng.uniform(N0, N0 + SIZE, 500)
    plane = lambda e, n: 250.0 + 0.08 * (e - E0) - 0.12 * (n - N0)          # noqa: E731
    xyz = np.hstack([np.vstack([e, n, plane(e, n)]), elevated_points(rng, 150)])
    bounds = (E0 - 40, N0 - 40, E0 + SIZE + 40, N0 + SIZE + 40)           # extrapolated 40 m out
    terrain, report = fit_dtm(xyz, CRS, 2.0, bounds=bounds)
    assert terrain.grid == Grid.covering(CRS, bounds, 2.0)
    ee, nn = np.meshgrid(*terrain.grid.centres())
    assert np.abs(terrain.heights - plane(ee, nn)).max() < 2e-3      # planes cost the thin plate nothing
    assert report["rejected_above"] == 150


def test_points_outside_the_bounds_are_ignored():
    rng = np.random.default_rng(2)
    xyz = ground_points(rng, 2000)
    bounds = (E0 + 50, N0 + 50, E0 + 150, N0 + 150)
    terrain, report = fit_dtm(xyz, CRS, 2.0, bounds=bounds)
    assert terrain.grid == Grid.covering(CRS, bounds, 2.0)
    inside = (xyz[0] >= E0 + 50) & (xyz[0] <= E0 + 150) & (xyz[1] >= N0 + 50) & (xyz[1] <= N0 + 150)
    assert report["points"] == 2000 and report["points_used"] == inside.sum()
    assert np.sqrt(np.mean(errors(terrain, margin=60) ** 2)) < 0.05


def test_dtm_writes_as_a_height_raster(tmp_path):
    rng = np.random.default_rng(4)
    terrain, _ = fit_dtm(ground_points(rng, 500), CRS, 4.0)
    write_heights(tmp_path / "dtm.tif", terrain.heights, terrain.grid)
    with rasterio.open(tmp_path / "dtm.tif") as src:
        assert src.crs == terrain.grid.crs and src.transform == terrain.grid.transform
        np.testing.assert_array_equal(src.read(1), terrain.heights)      # no nodata anywhere


def test_non_finite_points_are_dropped():
    rng = np.random.default_rng(6)
    xyz = ground_points(rng, 1000)
    bad = xyz.copy()
    bad[2, ::10] = np.nan
    bad[0, 5::10] = np.inf
    terrain, report = fit_dtm(bad, CRS, 4.0)
    assert report["points"] == 1000 and report["points_used"] == 800
    assert np.isfinite(terrain.heights).all()
    assert np.sqrt(np.mean(errors(terrain) ** 2)) < 0.06


def test_bad_input():
    rng = np.random.default_rng(7)
    xyz = ground_points(rng, 200)
    with pytest.raises(ValueError, match="'xyz' should be a 3xN array"):
        fit_dtm(xyz[:2], CRS, 2.0)
    with pytest.raises(ValueError, match="'xyz' should be a 3xN array"):
        fit_dtm(xyz.T, CRS, 2.0)
    with pytest.raises(ValueError, match="'xyz' should be a 3xN array"):
        fit_dtm(xyz[0], CRS, 2.0)
    with pytest.raises(ReconstructionError, match="usable 3D points"):
        fit_dtm(xyz[:, :9], CRS, 2.0)
    few_finite = xyz.copy()
    few_finite[2, 5:] = np.nan
    with pytest.raises(ReconstructionError, match="5 usable 3D points"):
        fit_dtm(few_finite, CRS, 2.0)
    with pytest.raises(ReconstructionError):
        fit_dtm(np.full((3, 50), np.nan), CRS, 2.0)
    with pytest.raises(ReconstructionError, match="0 usable"):                # all outside the bounds
        fit_dtm(xyz, CRS, 2.0, bounds=(0.0, 0.0, 100.0, 100.0))
    for kwargs in ({"res": 0.0}, {"res": 2.0, "smoothness": 0.0}, {"res": 2.0, "above_tolerance": -1.0},
                   {"res": 2.0, "iterations": 0}):
        with pytest.raises(ValueError):
            fit_dtm(xyz, CRS, **kwargs)
    with pytest.raises(ValueError, match="too large"):
        fit_dtm(xyz, CRS, 0.05)
