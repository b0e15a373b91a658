"""Terrain heights for orthorectification: a DEM brought once into the site CRS, a level plane, or a
DTM fitted to the sparse 3D points of a bundle adjustment (:func:`fit_dtm`).

The heights live in memory at the DEM's own resolution (DEMs are coarse next to orthophotos:
a 0.5 m DEM has 600× fewer pixels than a 2 cm mosaic) and are interpolated bilinearly inside
the ortho kernels, so no window has to resample the DEM again.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
import scipy.sparse as sparse
from numba import njit
from rasterio._err import CPLE_BaseError  # GDAL errors (rasterio exports no public base)
from rasterio.enums import Resampling
from rasterio.errors import NotGeoreferencedWarning
from rasterio.warp import calculate_default_transform, reproject
from scipy.sparse.linalg import splu
from scipy.spatial import ConvexHull, QhullError

from aeromap.camera import check_points
from aeromap.errors import GeoError, InputError, ReconstructionError
from aeromap.rasters import Grid

#: Extent of a level plane around its centre, metres (far beyond any footprint).
PLANE_HALF_SIZE = 1e5


@dataclass(frozen=True)
class Terrain:
    """Heights (rows, cols) float32 on ``grid`` (NaN = unknown), in the site CRS."""

    heights: np.ndarray
    grid: Grid

    @classmethod
    def level(cls, crs, z: float, centre: tuple[float, float]) -> Terrain:
        """A level plane of height ``z`` around ``centre`` (E, N)."""
        e, n = centre
        h = PLANE_HALF_SIZE
        grid = Grid.covering(crs, (e - h, n - h, e + h, n + h), h)
        return cls(np.full(grid.shape, z, np.float32), grid)

    @classmethod
    def from_dem(cls, path: str | Path, crs) -> Terrain:
        """Read a DEM (any CRS, resolution) and reproject it once into ``crs`` at its resolution."""
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", NotGeoreferencedWarning)     # said below, in one line
                src = rasterio.open(path)
            with src:
                if src.count >= 3 and src.dtypes[0] == "uint8":
                    raise InputError(f"{path}: an image of {src.count} bands, not a DEM (heights are one band)")
                if src.crs is None:
                    raise GeoError(f"{path}: the DEM has no CRS: assign the one its coordinates are in "
                                   f"({_assign_hint(path, crs)})")
                _check_degrees(path, src, crs)
                transform, width, height = calculate_default_transform(
                    src.crs, crs, src.width, src.height, *src.bounds)
                res = max(abs(transform.a), abs(transform.e))
                w, s, e, n = rasterio.warp.transform_bounds(src.crs, crs, *src.bounds)
                grid = Grid.covering(crs, (w, s, e, n), res)
                heights = np.full(grid.shape, np.nan, np.float32)
                reproject(rasterio.band(src, 1), heights, dst_transform=grid.transform, dst_crs=grid.crs,
                          dst_nodata=np.nan, resampling=Resampling.bilinear)
        except rasterio.errors.RasterioIOError as exc:
            raise InputError(f"{path}: cannot read the DEM ({exc})") from exc
        except CPLE_BaseError as exc:
            raise GeoError(f"{path}: cannot be reprojected into {crs.to_string()} ({exc}): is its CRS right?") from exc
        if not np.isfinite(heights).any():
            raise InputError(f"{path}: the DEM holds no valid heights")
        return cls(heights, grid)

    def heights_at(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Bilinear heights at world points ``(e, n)`` (N,), NaN outside."""
        return np.array([height_at(self.heights, self.geo, float(x), float(y)) for x, y in zip(e, n)])

    @property
    def geo(self) -> np.ndarray:
        """``(left, top, res)`` for the kernels."""
        return np.array([self.grid.left, self.grid.top, self.grid.res])

    @property
    def z_range(self) -> tuple[float, float]:
        return float(np.nanmin(self.heights)), float(np.nanmax(self.heights))

    @property
    def ground_height(self) -> float:
        """The terrain's median height: the ground a photo's GSD is measured from."""
        return float(np.nanmedian(self.heights))

    def sample(self, grid: Grid) -> np.ndarray:
        """Heights at the pixel centres of ``grid``: (rows, cols) float32, NaN where unknown."""
        e, n = grid.centres()
        out = np.empty(grid.shape, np.float32)
        sample_grid(self.heights, self.geo, e, n, out)
        return out


def _check_degrees(path, src, site) -> None:
    """A DEM whose CRS is geographic must have an extent in degrees: else the CRS is wrong."""
    left, bottom, right, top = src.bounds
    if src.crs.is_geographic and not (-180 <= left <= right <= 360 and -90 <= bottom <= top <= 90):
        raise GeoError(f"{path}: its CRS ({src.crs.to_string()}) is in degrees but its extent "
                       f"({left:.0f}, {bottom:.0f}, {right:.0f}, {top:.0f}) is not: the CRS is wrong; assign the "
                       f"right one ({_assign_hint(path, site)})")


def _assign_hint(path, site) -> str:
    return f"gdal_edit.py -a_srs {site.to_string()} {Path(path).name} if it is in the photos' UTM zone"


@njit(cache=True, inline="always")
def height_at(heights: np.ndarray, geo: np.ndarray, e: float, n: float) -> float:
    """Bilinear height at world ``(e, n)`` from a grid with ``geo`` = (left, top, res); NaN outside."""
    rows, cols = heights.shape
    fc = (e - geo[0]) / geo[2] - 0.5
    fr = (geo[1] - n) / geo[2] - 0.5
    if fr < -0.5 or fc < -0.5 or fr > rows - 0.5 or fc > cols - 0.5:
        return np.nan
    fr = min(max(fr, 0.0), rows - 1.0)
    fc = min(max(fc, 0.0), cols - 1.0)
    r, c = min(int(fr), rows - 2), min(int(fc), cols - 2)
    if rows == 1 or cols == 1:
        return heights[int(fr), int(fc)]
    a, b = fr - r, fc - c
    return ((1 - a) * ((1 - b) * heights[r, c] + b * heights[r, c + 1])
            + a * ((1 - b) * heights[r + 1, c] + b * heights[r + 1, c + 1]))


@njit(cache=True)
def sample_grid(heights, geo, e, n, out) -> None:
    for r in range(n.shape[0]):
        for c in range(e.shape[0]):
            out[r, c] = height_at(heights, geo, e[c], n[r])


# --- A DTM fitted to sparse 3D points ---------------------------------------------------------------

#: Fewest finite points inside the grid that :func:`fit_dtm` accepts.
MIN_DTM_POINTS = 10
#: Margin (cells) around the points' bounds when no bounds are given.
DTM_PAD_CELLS = 3
#: Largest DTM grid (nodes): sparse points never justify more; beyond it ``res`` is surely a mistake.
MAX_DTM_NODES = 4_000_000
#: Gross low outliers (matching errors) are left out first: points more than LOW_STEP metres below
#: the second lowest other point around them (:func:`_low_outliers`).
LOW_STEP = 3.0
#: Dense clusters of points (textured roofs, cars) must not outvote the sparser ground around them:
#: the weights are normalised so that no square of DECLUSTER / √(points per m²) metres (≈ 4 points
#: where they are even) weighs more than one point.
DECLUSTER = 2.0
#: The fit starts from seeds, one low point per SEED_CELL metres square (its SEED_QUANTILE point, the
#: second lowest at least): ground unless a roof covers the whole square. A stiff surface (smoothness
#: SEED_SMOOTHNESS metres) is fitted through them, dropping seeds more than SEED_TOLERANCE metres above
#: it (roofs among ground seeds).
SEED_CELL = 32.0
SEED_QUANTILE = 0.05
SEED_SMOOTHNESS = 16.0
SEED_TOLERANCE = 3.0
#: From there all points near the surface pull it up, solve after solve, as far as the ground goes on
#: without steps (up hills, not up walls): on the coarsest grid with CLIMB_TOLERANCE × above_tolerance
#: and up to CLIMB_ITERATIONS × iterations solves, then with above_tolerance on each finer grid.
CLIMB_TOLERANCE = 2.0
CLIMB_ITERATIONS = 2
#: The coarsest grid is a copy of the DTM grid with res × 2, × 4 … up to cells of PYRAMID_TOP_RES
#: metres (or at most PYRAMID_TOP_NODES nodes), if the grid is at least 2 × PYRAMID_MIN_SIDE nodes
#: across: the many climbing solves are cheap there, the full grid needs a couple.
PYRAMID_TOP_RES = 8.0
PYRAMID_TOP_NODES = 40_000
PYRAMID_MIN_SIDE = 6
#: Below the surface, the Tukey cap on outliers is max(BELOW_SIGMAS × σ, BELOW_TOLERANCES ×
#: above_tolerance) metres, σ the robust scale of the residuals below: large while the surface is
#: still too high somewhere, so the ground there is kept; the floor keeps real hollows in.
BELOW_SIGMAS = 5.0
BELOW_TOLERANCES = 2.0
#: The reweighting on a grid stops once no node moves more than this between two solves (m).
DTM_CONVERGED = 0.005
#: Conjugate gradients stop once a step moves no node more than this (m): error ≲ 1 mm.
PCG_STEP = 5e-4
#: Conjugate-gradient iterations per solve before giving up (10–30 are needed).
MAX_PCG_ITERATIONS = 300
#: The multigrid preconditioner is rebuilt when a solve needed more conjugate-gradient steps than this.
REBUILD_AFTER = 12
#: Multigrid: levels are coarsened down to this many nodes, then solved directly.
COARSEST_NODES = 2500
#: Multigrid: l1-Jacobi sweeps before and after each coarse correction.
SMOOTHING_SWEEPS = 2


def fit_dtm(xyz: np.ndarray, crs, res: float, bounds: tuple[float, float, float, float] | None = None,
            smoothness: float = 2.0, above_tolerance: float = 0.5, iterations: int = 10,
            ) -> tuple[Terrain, dict]:
    """Fit a terrain grid under sparse 3D points, leaving out the points on roofs, trees and cars.

    ``xyz``: (3, N) float world points (E, N, height) in ``crs`` (metres), e.g. the sparse points of a
    bundle adjustment; non-finite points are dropped. The grid has square cells of ``res`` metres
    covering ``bounds`` (w, s, e, n), by default the points' bounds plus :data:`DTM_PAD_CELLS` cells;
    points outside it are ignored.

    The node heights h (one per cell centre, read bilinearly as :func:`height_at` does) minimise
    ``Σ w_p (z_p − h(e_p, n_p))² + μ Σ (h_xx² + 2 h_xy² + h_yy²)`` (thin plate), by multigrid-
    preconditioned conjugate gradients. ``smoothness`` (metres) sets μ: terrain wavelengths shorter
    than about 2π × ``smoothness`` are damped by more than half, whatever ``res`` and the point
    density. Cells without points are filled by the thin plate (minimum-curvature interpolation,
    linear extrapolation towards the borders): the heights are finite everywhere.

    The weights w are reweighted asymmetrically, the ground being the lower envelope: points more
    than ``above_tolerance`` metres above the surface get weight 0 (tapered from half of it), points
    below keep full weight up to a Tukey cap on outliers (:func:`_ground_weights`). The surface
    starts low, from seeds, and climbs the ground coarse to fine (:data:`SEED_CELL`,
    :data:`CLIMB_TOLERANCE`), at most ``iterations`` solves per grid. Known limits: roofs wider
    than ≈ SEED_CELL with no ground point under them, objects lower than ``above_tolerance`` and
    ground steeper than ≈ CLIMB_TOLERANCE × ``above_tolerance`` per PYRAMID_TOP_RES far from the
    seeds, sharp ridges and banks narrower than 2π × ``smoothness`` (cut).

    Returns the :class:`Terrain` (float32 heights) and a JSON-able report: ``points`` (columns of
    ``xyz``), ``points_used`` (finite, inside), ``rejected_above`` / ``rejected_below`` (of those,
    above the tolerance / below the cap at the end), ``rms_ground_m`` (residuals of the others),
    ``iterations`` (solves on the full grid), ``coarse_iterations`` (seeds, then coarser grids),
    ``converged``, ``grid_shape`` (rows, cols), ``res_m``.
    Raises ``ValueError`` for a bad array, :class:`InputError` for a bad parameter or grid,
    :class:`ReconstructionError` when fewer than :data:`MIN_DTM_POINTS` usable points remain.
    """
    for name, value in (("res", res), ("smoothness", smoothness), ("above_tolerance", above_tolerance)):
        if not 0 < value < np.inf:
            raise InputError(f"fit_dtm: {name}={value!r} should be a positive number")
    if iterations < 1:
        raise InputError(f"fit_dtm: iterations={iterations!r} should be at least 1")
    points = _finite_points(xyz)
    grid = _dtm_grid(crs, points, res, bounds)
    points = points[:, _inside(grid, points)]
    if points.shape[1] < MIN_DTM_POINTS:
        raise ReconstructionError(
            f"cannot fit a DTM: {points.shape[1]} usable 3D points (finite, inside the grid), "
            f"at least {MIN_DTM_POINTS} are needed")
    z0 = float(np.median(points[2]))            # solved for heights about z0: well scaled
    fits = _coarse_to_fine(grid, points[0], points[1], points[2] - z0, smoothness, above_tolerance, iterations)
    heights = (fits[-1].h.reshape(grid.shape) + z0).astype(np.float32)
    if not np.isfinite(heights).all():
        raise ReconstructionError("the DTM fit gave non-finite heights (degenerate points?)")
    return Terrain(heights, grid), _dtm_report(np.shape(xyz)[1], fits, above_tolerance, grid)


def _finite_points(xyz: np.ndarray) -> np.ndarray:
    """The finite columns of ``xyz`` as (3, M) float64; ``ValueError`` if it is not (3, N)."""
    xyz = check_points(xyz, "xyz", 3)
    return xyz[:, np.isfinite(xyz).all(axis=0)]


def _dtm_grid(crs, points: np.ndarray, res: float, bounds: tuple[float, float, float, float] | None) -> Grid:
    """The DTM grid over ``bounds``, or over the (3, N) ``points`` padded by :data:`DTM_PAD_CELLS` cells."""
    if bounds is None:
        if points.shape[1] == 0:
            raise ReconstructionError("cannot fit a DTM: no finite 3D points")
        pad = DTM_PAD_CELLS * res
        bounds = (points[0].min() - pad, points[1].min() - pad, points[0].max() + pad, points[1].max() + pad)
    grid = Grid.covering(crs, bounds, res)
    rows, cols = grid.shape
    if min(rows, cols) < 3:
        raise InputError(f"the DTM grid must be at least 3 × 3 cells, got {rows} × {cols} at res={res:g} m: "
                         "use a smaller res")
    if rows * cols > MAX_DTM_NODES:
        raise InputError(f"a {rows} × {cols} DTM grid (res={res:g} m) is too large for sparse points, more than "
                         f"{MAX_DTM_NODES:,} cells: use a coarser res")
    return grid


def _inside(grid: Grid, points: np.ndarray) -> np.ndarray:
    """(N,) bool: which of the (3, N) ``points`` fall inside ``grid``."""
    w, s, e, n = grid.bounds
    return (points[0] >= w) & (points[0] <= e) & (points[1] >= s) & (points[1] <= n)


@dataclass(frozen=True)
class _Bilinear:
    """Bilinear interpolation of flat node heights (rows × cols,) at N points, as :func:`height_at`.

    Point p reads the nodes ``corners[:, p]`` (upper left, upper right, lower left, lower right) with
    the weights ``weights[:, p]``.
    """

    corners: np.ndarray     # (4, N) int64 flat node indices
    weights: np.ndarray     # (4, N) float64, columns sum to 1
    nodes: int

    @classmethod
    def at(cls, grid: Grid, e: np.ndarray, n: np.ndarray) -> _Bilinear:
        """Interpolation at world points ``e``, ``n`` (N,) on ``grid`` (≥ 2 × 2; clamped at the borders)."""
        rows, cols = grid.shape
        fc = np.clip((e - grid.left) / grid.res - 0.5, 0.0, cols - 1.0)
        fr = np.clip((grid.top - n) / grid.res - 0.5, 0.0, rows - 1.0)
        c = np.minimum(fc.astype(np.int64), cols - 2)
        r = np.minimum(fr.astype(np.int64), rows - 2)
        a, b = fr - r, fc - c
        weights = np.stack([(1 - a) * (1 - b), (1 - a) * b, a * (1 - b), a * b])
        corners = r * cols + c + np.array([0, 1, cols, cols + 1])[:, None]
        return cls(corners, weights, rows * cols)

    @classmethod
    def centres(cls, grid: Grid, fine: Grid) -> _Bilinear:
        """Interpolation from ``grid`` at the (flattened) cell centres of ``fine``."""
        e, n = fine.centres()
        ee, nn = np.meshgrid(e, n)
        return cls.at(grid, ee.ravel(), nn.ravel())

    def __call__(self, h: np.ndarray) -> np.ndarray:
        """Heights (N,) at the points from flat node heights ``h`` (nodes,)."""
        return (h[self.corners] * self.weights).sum(axis=0)

    def normal_equations(self, w: np.ndarray, z: np.ndarray) -> tuple[Diagonals, np.ndarray]:
        """``(AᵀWA, AᵀWz)`` for point weights ``w`` and heights ``z`` (N,), A the (N, nodes) interpolation.

        AᵀWA couples each node with its 8 neighbours only and is summed diagonal by diagonal."""
        diagonals: Diagonals = {}
        rhs = np.zeros(self.nodes)
        for i in range(4):
            wi = w * self.weights[i]
            rhs += np.bincount(self.corners[i], wi * z, minlength=self.nodes)
            for j in range(i, 4):
                d = int(self.corners[j, 0] - self.corners[i, 0])
                entries = np.bincount(self.corners[i], wi * self.weights[j], minlength=self.nodes)
                diagonals[d] = diagonals.get(d, 0.0) + entries
        return diagonals, rhs


#: A symmetric (nodes, nodes) matrix M by its upper diagonals: offset d ≥ 0 → (nodes,) array of
#: M[i, i + d] at i (zero where i + d is outside).
Diagonals = dict[int, np.ndarray]


def _symmetric(diagonals: Diagonals) -> sparse.csr_matrix:
    """The CSR matrix of ``diagonals``."""
    nodes = len(diagonals[0])
    offsets = sorted(diagonals)
    values = [diagonals[d][: nodes - d] for d in offsets]
    return sparse.diags(values + values[1:], offsets + [-d for d in offsets[1:]], shape=(nodes, nodes),
                        format="csr")


def _kron(a: Diagonals, b: Diagonals, cols: int) -> Diagonals:
    """``a`` ⊗ ``b`` for banded symmetric matrices given by all their diagonals (negative offsets
    too); ``b`` is (cols, cols). Only the upper diagonals are returned."""
    out: Diagonals = {}
    for da, va in a.items():
        for db, vb in b.items():
            d = da * cols + db
            if d >= 0:
                out[d] = out.get(d, 0.0) + np.outer(va, vb).ravel()
    return out


def _banded(matrix: sparse.csr_matrix, width: int) -> Diagonals:
    """All diagonals −``width`` … ``width`` of a square ``matrix``, row-aligned and zero-padded."""
    k = matrix.shape[0]
    out: Diagonals = {}
    for d in range(-width, width + 1):
        values = np.zeros(k)
        values[max(-d, 0): k - max(d, 0)] = matrix.diagonal(d)
        out[d] = values
    return out


def _thin_plate(shape: tuple[int, int]) -> Diagonals:
    """The thin-plate energy ``Σ h_xx² + 2 h_xy² + h_yy²`` of flat node heights on a (rows, cols) grid
    as the matrix Q of ``hᵀQh``: second differences in node units, free borders.

    With D1, D2 the 1-D first and second differences, h_xx = (I ⊗ D2) h, h_yy = (D2 ⊗ I) h and
    h_xy = (D1 ⊗ D1) h, so Q = I ⊗ D2ᵀD2 + D2ᵀD2 ⊗ I + 2 D1ᵀD1 ⊗ D1ᵀD1."""
    rows, cols = shape

    def squared(k: int, order: int) -> Diagonals:
        d = sparse.diags([np.ones(k - order) * c for c in ([-1, 1], [1, -2, 1])[order - 1]],
                         list(range(order + 1)), shape=(k - order, k))
        return _banded((d.T @ d).tocsr(), 2)

    identity = {0: np.ones(rows)}, {0: np.ones(cols)}
    q: Diagonals = {}
    for a, b, scale in ((identity[0], squared(cols, 2), 1.0), (squared(rows, 2), identity[1], 1.0),
                        (squared(rows, 1), squared(cols, 1), 2.0)):
        for d, values in _kron(a, b, cols).items():
            q[d] = q.get(d, 0.0) + scale * values
    return q


def _point_density(e: np.ndarray, n: np.ndarray, res: float) -> float:
    """Points per m² over the convex hull of world ``e``, ``n`` (N,) (at least one cell of ``res``)."""
    try:
        area = ConvexHull(np.column_stack([e, n])).volume      # the "volume" of a 2-D hull is its area
    except QhullError:                                         # all on a line or a point
        area = 0.0
    return len(e) / max(area, res * res)


def _smoothness_weight(density: float, smoothness: float, res: float) -> float:
    """μ such that the thin plate damps wavelengths below ≈ 2π × ``smoothness`` metres by half.

    With ``density`` ρ points per m² and physical curvatures, the fit filters the heights by
    1 / (1 + (k ℓ)⁴), ℓ = (λ / ρ)^¼, k the wavenumber; with second differences in node units the
    weight is μ = ρ ℓ⁴ / res²."""
    return float(density * smoothness**4 / res**2)


@dataclass(frozen=True)
class _Fit:
    """A reweighted fit on one grid: flat node heights ``h`` (nodes,) about z0, point residuals
    ``r`` (N,) = z − surface (m) and their weights ``w`` (N,), the Tukey cap below (m), the solves
    made, convergence."""

    h: np.ndarray
    r: np.ndarray
    w: np.ndarray
    below_cap: float
    iterations: int
    converged: bool


def _pyramid(grid: Grid, top_res: float) -> list[Grid]:
    """``grid`` and its coarser copies (res × 2, × 4 …) up to cells of ``top_res`` metres or more,
    or :data:`PYRAMID_TOP_NODES` nodes or fewer, as far as :data:`PYRAMID_MIN_SIDE` allows; coarsest first."""
    grids = [grid]
    while True:
        top = grids[-1]
        wanted = top.res < top_res or top.shape[0] * top.shape[1] > PYRAMID_TOP_NODES
        if not wanted or min(top.shape) < 2 * PYRAMID_MIN_SIDE:
            return grids[::-1]
        grids.append(Grid.covering(grid.crs, grid.bounds, top.res * 2))


def _coarse_to_fine(grid: Grid, e: np.ndarray, n: np.ndarray, z: np.ndarray, smoothness: float,
                    tolerance: float, iterations: int) -> list[_Fit]:
    """The fits of heights ``z`` (N,) at world ``e``, ``n`` (N,) (see :data:`SEED_CELL`): of the
    seeds on the coarsest copy of ``grid``, of all points climbing from there on the same grid, then
    on each finer copy up to ``grid``, each from the heights and weights of the previous one."""
    levels = _pyramid(grid, PYRAMID_TOP_RES)
    density = _point_density(e, n, grid.res)
    cell = max(grid.res, DECLUSTER / np.sqrt(density))
    keep = (~_low_outliers(e, n, z, cell)).astype(np.float64)
    cells = _cells(e, n, cell)
    density *= (cells.max() + 1) / len(cells)      # occupied squares per m²: each weighs about 1
    top = levels[0]
    fits = [_seed_fit(top, e, n, z, keep, iterations)]
    obs, climb = _Bilinear.at(top, e, n), tolerance * CLIMB_TOLERANCE
    w = _declustered(_ground_weights(z - obs(fits[0].h), climb)[0] * keep, cells)
    fits.append(_reweighted_fit(obs, z, top.shape, _smoothness_weight(density, smoothness, top.res), climb,
                                CLIMB_ITERATIONS * iterations, (fits[0].h, w), keep, cells))
    for coarse, level in list(zip(levels, levels[1:])) or [(top, top)]:
        obs = _Bilinear.at(level, e, n)
        h = _Bilinear.centres(coarse, level)(fits[-1].h)
        fits.append(_reweighted_fit(obs, z, level.shape, _smoothness_weight(density, smoothness, level.res),
                                    tolerance, iterations, (h, fits[-1].w), keep, cells))
    return fits


def _seed_fit(grid: Grid, e: np.ndarray, n: np.ndarray, z: np.ndarray, keep: np.ndarray,
              iterations: int) -> _Fit:
    """The stiff fit of the seeds (:data:`SEED_CELL`) among the points ``e``, ``n``, ``z`` (N,) with
    ``keep`` (N,) non-zero on ``grid``; its residuals and weights are the seeds' only."""
    kept = np.flatnonzero(keep)
    seeds = kept[_seeds(e[kept], n[kept], z[kept], SEED_CELL)]
    density = _point_density(e[seeds], n[seeds], SEED_CELL)
    mu = _smoothness_weight(density, SEED_SMOOTHNESS, grid.res)
    return _reweighted_fit(_Bilinear.at(grid, e[seeds], n[seeds]), z[seeds], grid.shape, mu, SEED_TOLERANCE,
                           iterations, None)


def _low_outliers(e: np.ndarray, n: np.ndarray, z: np.ndarray, cell: float) -> np.ndarray:
    """(N,) bool: points more than :data:`LOW_STEP` metres below the second lowest other point of
    their ``cell`` square and the 8 squares around: gross matching errors, alone or in pairs (three
    low points together are a hollow, and ground beside a roof still has other ground near it)."""
    col = np.floor(e / cell).astype(np.int64)
    row = np.floor(n / cell).astype(np.int64)
    col, row = col - col.min() + 1, row - row.min() + 1           # a ring of empty squares around
    rows, cols = row.max() + 2, col.max() + 2
    key = row * cols + col
    order = np.lexsort((z, key))
    starts = np.flatnonzero(np.r_[True, key[order][1:] != key[order][:-1]])
    rank = np.arange(len(z)) - np.repeat(starts, np.diff(np.r_[starts, len(z)]))
    lowest = np.full((3, rows * cols), np.inf)                    # the three lowest of each square
    for k in range(3):
        pick = order[rank == k]
        lowest[k, key[pick]] = z[pick]
    lowest = lowest.reshape(3, rows, cols)
    block = np.concatenate([lowest[:, 1 + dr: rows - 1 + dr, 1 + dc: cols - 1 + dc]
                            for dr in (-1, 0, 1) for dc in (-1, 0, 1)])
    block = np.partition(block, 2, axis=0)                        # the three lowest of each 3 × 3 block
    second, third = block[1][row - 1, col - 1], block[2][row - 1, col - 1]
    # a point at most the block's second lowest has the third as the second lowest of the others
    return (z <= second) & (z < third - LOW_STEP)


def _seeds(e: np.ndarray, n: np.ndarray, z: np.ndarray, cell: float) -> np.ndarray:
    """Indices of one low point per ``cell`` × ``cell`` square of world ``e``, ``n`` (N,): the one at
    the :data:`SEED_QUANTILE` of the heights ``z`` (N,) there, the second lowest at least (so that a
    few low outliers missed by :func:`_low_outliers` are passed over)."""
    key = _cells(e, n, cell)
    order = np.lexsort((z, key))
    _, first, counts = np.unique(key[order], return_index=True, return_counts=True)
    rank = np.minimum(np.maximum(np.ceil(SEED_QUANTILE * counts).astype(np.int64) - 1, 1), counts - 1)
    return order[first + rank]


def _cells(e: np.ndarray, n: np.ndarray, size: float) -> np.ndarray:
    """(N,) int64: which ``size`` × ``size`` square (numbered from 0) each world point ``e``, ``n`` is in."""
    col = np.floor(e / size).astype(np.int64)
    row = np.floor(n / size).astype(np.int64)
    key = (row - row.min()) * (col.max() - col.min() + 1) + col - col.min()
    return np.unique(key, return_inverse=True)[1].ravel()


def _declustered(w: np.ndarray, cells: np.ndarray | None) -> np.ndarray:
    """Weights ``w`` (N,) scaled so that the points of no square of ``cells`` (N,) weigh more than 1 in all."""
    if cells is None:
        return w
    totals = np.bincount(cells, w)
    return w / np.maximum(totals, 1.0)[cells]


def _reweighted_fit(obs: _Bilinear, z: np.ndarray, shape: tuple[int, int], mu: float, tolerance: float,
                    iterations: int, start: tuple[np.ndarray, np.ndarray] | None,
                    keep: np.ndarray | None = None, cells: np.ndarray | None = None) -> _Fit:
    """Iteratively reweighted thin-plate fit of heights ``z`` (N,) on a ``shape`` node grid, from
    ``start`` = (flat node heights, point weights (N,)) or from an unweighted fit. The weights are
    :func:`_ground_weights` times ``keep`` (N,), declustered over ``cells`` (N,) if given."""
    regulariser = {d: mu * q for d, q in _thin_plate(shape).items()}
    regulariser[0] = regulariser[0] * (1 + 1e-12)         # pins the planes if the data cannot
    h, w = start if start is not None else (np.zeros(obs.nodes), np.ones_like(z))
    multigrid, steps = None, 0
    for done in range(1, iterations + 1):
        data, rhs = obs.normal_equations(w, z)
        matrix = _symmetric({d: q + data.get(d, 0.0) for d, q in regulariser.items()})
        if multigrid is None or steps > REBUILD_AFTER:      # the weights have drifted from it
            multigrid = _Multigrid(matrix, shape)
        h_new, steps = _pcg(matrix, rhs, h, multigrid)
        moved, h = float(np.abs(h_new - h).max()), h_new
        r = z - obs(h)
        w, cap = _ground_weights(r, tolerance)
        w = _declustered(w if keep is None else w * keep, cells)
        if moved < DTM_CONVERGED and done > 1:
            return _Fit(h, r, w, cap, done, True)
    return _Fit(h, r, w, cap, iterations, False)


def _ground_weights(r: np.ndarray, tolerance: float) -> tuple[np.ndarray, float]:
    """Asymmetric weights (N,) for residuals ``r`` = z − surface (m), and the cap below (m).

    Above: 1 up to ``tolerance`` / 2, a biweight taper to 0 at ``tolerance`` (roofs, trees, cars).
    Below: Tukey's biweight with cap c = max(BELOW_SIGMAS σ, BELOW_TOLERANCES × tolerance), σ the
    robust (median) scale of the residuals below the surface."""
    below = -r[r < 0]
    sigma = 1.4826 * float(np.median(below)) if below.size else tolerance
    cap = max(BELOW_SIGMAS * sigma, BELOW_TOLERANCES * tolerance)
    t_above = np.clip(2 * r / tolerance - 1, 0.0, 1.0)
    t_below = np.clip(-r / cap, 0.0, 1.0)
    return (1 - t_above**2) ** 2 * (1 - t_below**2) ** 2, cap


def _pcg(matrix: sparse.csr_matrix, b: np.ndarray, x: np.ndarray, multigrid: _Multigrid,
         ) -> tuple[np.ndarray, int]:
    """Solve the SPD system ``matrix`` x = ``b`` (nodes,) by preconditioned conjugate gradients from
    ``x``, until a step moves no node more than :data:`PCG_STEP` metres; also the steps taken."""
    x = x.copy()
    r = b - matrix @ x
    z = multigrid.cycle(r)
    p, rz = z, float(r @ z)
    for step in range(1, MAX_PCG_ITERATIONS + 1):
        if not rz > 0:                          # exact already
            return x, step
        q = matrix @ p
        alpha = rz / float(p @ q)
        x += alpha * p
        if abs(alpha) * np.abs(p).max() < PCG_STEP:
            return x, step
        r -= alpha * q
        z = multigrid.cycle(r)
        rz, rz_old = float(r @ z), rz
        p = z + (rz / rz_old) * p
    raise ReconstructionError(f"the DTM solve did not converge in {MAX_PCG_ITERATIONS} iterations")


class _Multigrid:
    """A symmetric V-cycle for an SPD (nodes, nodes) matrix on a (rows, cols) node grid, used as the
    conjugate-gradient preconditioner: Galerkin coarse levels PᵀMP from bilinear prolongation P,
    l1-Jacobi smoothing, a sparse LU on the coarsest level (≤ :data:`COARSEST_NODES` nodes)."""

    def __init__(self, matrix: sparse.csr_matrix, shape: tuple[int, int]):
        self.levels: list[tuple[sparse.csr_matrix, np.ndarray, sparse.csr_matrix]] = []
        while matrix.shape[0] > COARSEST_NODES and max(shape) >= 5:
            prolong, shape = _prolongation(shape)
            self.levels.append((matrix, 1.0 / np.asarray(abs(matrix).sum(axis=1)).ravel(), prolong))
            matrix = (prolong.T @ matrix @ prolong).tocsr()
        self.coarsest = splu(sparse.csc_matrix((matrix.data, matrix.indices, matrix.indptr)))  # symmetric

    def cycle(self, b: np.ndarray, level: int = 0) -> np.ndarray:
        """An approximate solution (nodes,) of M x = ``b`` on ``level``."""
        if level == len(self.levels):
            return self.coarsest.solve(b)
        matrix, scale, prolong = self.levels[level]
        x = scale * b
        for _ in range(SMOOTHING_SWEEPS - 1):
            x += scale * (b - matrix @ x)
        x += prolong @ self.cycle(prolong.T @ (b - matrix @ x), level + 1)
        for _ in range(SMOOTHING_SWEEPS):
            x += scale * (b - matrix @ x)
        return x


def _prolongation(shape: tuple[int, int]) -> tuple[sparse.csr_matrix, tuple[int, int]]:
    """Bilinear interpolation (fine nodes, coarse nodes) from every other node, and the coarse shape;
    a dimension under 5 nodes is kept as it is."""
    ones = [_prolongation_1d(k) if k >= 5 else sparse.identity(k, format="csr") for k in shape]
    return sparse.kron(ones[0], ones[1]).tocsr(), (ones[0].shape[1], ones[1].shape[1])


def _prolongation_1d(k: int) -> sparse.csr_matrix:
    """(k, k // 2 + 1): even nodes copy a coarse node, odd nodes average their two."""
    i = np.arange(k)
    odd = i[1::2]
    rows = np.concatenate([i[::2], odd, odd])
    cols = np.concatenate([i[::2] // 2, odd // 2, odd // 2 + 1])
    vals = np.concatenate([np.ones((k + 1) // 2), np.full(2 * odd.size, 0.5)])
    return sparse.csr_matrix((vals, (rows, cols)), shape=(k, k // 2 + 1))


def _dtm_report(points: int, fits: list[_Fit], tolerance: float, grid: Grid) -> dict:
    """The JSON-able summary of the fits (coarsest first) of ``points`` input columns."""
    fit = fits[-1]
    above = fit.r > tolerance
    below = fit.r < -fit.below_cap
    ground = fit.r[~(above | below)]
    return {
        "points": int(points),
        "points_used": int(fit.r.size),
        "rejected_above": int(above.sum()),
        "rejected_below": int(below.sum()),
        "rms_ground_m": float(np.sqrt(np.mean(ground**2))) if ground.size else None,
        "iterations": fit.iterations,
        "coarse_iterations": [f.iterations for f in fits[:-1]],
        "converged": fit.converged,
        "grid_shape": [int(k) for k in grid.shape],
        "res_m": float(grid.res),
    }
