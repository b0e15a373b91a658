"""Change detection between orthophotos of the same area on different dates.

The inputs (rasters in any CRS, or ``aeromap map`` output folders) are brought onto one grid over
their common area (rasterio ``WarpedVRT``; georeferenced ones no finer than ``finest_m``), and
each later epoch is co-registered to the first: a similarity from SIFT matches (two GPS-placed
maps differ by metres and a fraction of a degree), refined by phase correlation.

Four methods (``Method``):

* ``irmad`` (default) — IR-MAD (:mod:`aeromap.irmad`, Nielsen 2007) gives each pixel a
  chi-square that does not see a linear change of the light; a shadow come or gone
  (:func:`relit`) is set to what no change looks like; a graph cut (:class:`GraphCut`) decides
  each roof or field as a whole where the chi-square is improbable without change;
* ``learnt`` — the same, with a small network that learns the later date from the first on the
  pair's own unchanged majority in place of IR-MAD's linear transform;
* ``celik`` — the published one (Celik 2009): grey levels, histogram equalisation, a 5 × 5
  Gaussian blur, absolute difference, PCA on h × h blocks + k-means (the change class is the
  cluster with the highest mean difference), opening, closing, a minimum area;
* ``multiscale`` — the CIE Lab distance after histogram matching at three scales plus the
  difference of local contrast, then the same PCA + k-means; besides the highest cluster, any
  cluster far above the typical difference is change.

Their parameters, and the choice of the default, are made by leave-one-set-out over every
labelled set (``benchmarks/change.py --scores``). Everything runs window by window (with a margin
for the filters, two windows at a time), so memory does not grow with the rasters; the models
are fitted once on a sample of windows.
"""

from __future__ import annotations

import enum
import json
import logging
import numbers
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import rasterio
from rasterio.enums import Resampling
from rasterio.errors import NotGeoreferencedWarning
from rasterio.transform import Affine
from rasterio.vrt import WarpedVRT
from rasterio.windows import Window
from scipy.stats import chi2
from sklearn.cluster import KMeans
from sklearn.decomposition import PCA

from aeromap.errors import InputError
from aeromap.files import atomic_path
from aeromap.geodesy import geometry_to_lonlat
from aeromap.irmad import Mad, Regression, fit_mad, fit_regression
from aeromap.shadows import cast_shadows, find_sun, shadow_reach_m

log = logging.getLogger(__name__)

NODATA = 255
#: long side of the overlay pictures, px
OVERLAY_SIZE = 1600
#: pixels of context around each window for the filters
MARGIN = 32
#: multiscale: besides the highest cluster, clusters whose mean difference is this many times
#: the median difference are change too (where most of the scene is unchanged, k-means spends
#: its clusters on the noise and the highest alone misses the weaker changes)
CHANGE_RATIO = 3.5
#: a stand-in CRS for plain (not georeferenced) images: pixel (col, row) → (col, −row)
PLAIN_CRS = "EPSG:3857"
#: largest neighbourhood side: the PCA's h² features × 200 000 samples stay in memory, and the
#: filters' reach (h / 2) within MARGIN
MAX_H = 16
#: most k-means clusters
MAX_K = 16
#: relit pixels: added to every band before ratios are taken (dark pixels' noise stays small)
DARK_OFFSET = 8.0
#: relit pixels: most a band's log ratio departs from the mean of the three
SHADOW_TINT = 0.3
#: relit pixels: least local correlation of the texture
RELIT_NCC = 0.5
#: relit pixels: least excess of the red's log ratio over the blue's, in the direction of the
#: change of light (a shadow's light is the blue sky's)
SKYLIGHT = 0.1
#: relit pixels: least change of light
RELIT_FACTOR = 1.08
#: relit pixels: the shaded side is darker than this share of its epoch's median grey level
SHADOW_DARK = 0.75
#: relit pixels told by their colour alone: least change of light (a shadow halves the light or more)
SHADOW_FACTOR = 1.6
#: relit pixels told by the DSMs: how far (m) a cast shadow's edge may lie from where the DSM
#: puts it (its penumbra, the DSM's smoothed edges)
SHADOW_NEAR_M = 1.0
#: two DSMs agree on a surface within this (m), their medians aligned: a tree or roof come or
#: gone is not a shadow
SURFACE_SAME_M = 1.5
#: … and a surface that moved is wider than this (m, a DSM cell): narrower strips are two DSMs
#: placing one edge a cell apart
EDGE_JITTER_M = 0.5


class Method(str, enum.Enum):
    CELIK = "celik"
    MULTISCALE = "multiscale"
    IRMAD = "irmad"
    LEARNT = "learnt"

    @property
    def statistical(self) -> bool:
        """A chi-square of the pair decided by a graph cut (not PCA + k-means)."""
        return self in (Method.IRMAD, Method.LEARNT)


@dataclass(frozen=True, kw_only=True)
class ChangeConfig:
    """Options of ``aeromap change``."""

    method: Method = Method.IRMAD
    # irmad, learnt: bands blurred by ``sigma`` px; change where the chi-square's no-change
    # probability is below ``significance``, decided by a graph cut of ``smoothness``
    sigma: float = 1.0
    significance: float = 1e-2
    smoothness: float = 2.0
    shadows: bool = True        # irmad: a shadow come or gone (:func:`relit`) is not change
    # celik, multiscale: PCA on h × h blocks, k-means, morphology
    h: int = 4                  # side of the neighbourhood blocks for PCA
    k: int = 4                  # k-means clusters; change = the cluster of highest mean difference
    variance: float = 0.9       # fraction of the variance the principal components keep
    radius: int = 2             # opening then closing, disc radius in pixels
    min_area_px: int = 100      # changes smaller than this are dropped
    block: int = 2048           # window size (bounds memory)
    sample_windows: int = 4     # windows the PCA and k-means are fitted on …
    sample_size: int = 1024     # … of at most this many pixels a side
    coregister: bool = True     # measure and remove a residual shift
    # georeferenced inputs are compared on a grid no finer than this, metres: a car, a roof or
    # a field is plain at it, and what the two dates' orthorectification leaves (walls leaning
    # another way, centimetres of misregistration, crop rows) is not
    finest_m: float = 0.25

    def __post_init__(self) -> None:
        """Refuse options out of range: :class:`InputError` naming the field and its value."""
        try:
            object.__setattr__(self, "method", Method(self.method))
        except ValueError:
            raise InputError(f"method={self.method!r}: should be one of {', '.join(m.value for m in Method)}") from None
        ranges = {"h": (1, MAX_H), "k": (2, MAX_K), "radius": (0, MARGIN), "min_area_px": (0, None),
                  "block": (64, None), "sample_windows": (1, None), "sample_size": (64, None)}
        for name, (low, high) in ranges.items():
            value = getattr(self, name)
            if not isinstance(value, numbers.Integral) or value < low or (high is not None and value > high):
                expected = f"an integer from {low} to {high}" if high is not None else f"an integer ≥ {low}"
                raise InputError(f"{name}={value!r}: should be {expected}")
        if not 0 < self.variance <= 1:
            raise InputError(f"variance={self.variance!r}: should be a fraction in (0, 1]")
        for name, low, high in (("sigma", 0.0, MARGIN / 3), ("significance", 1e-12, 0.5), ("smoothness", 0.0, 100.0)):
            value = getattr(self, name)
            if not isinstance(value, numbers.Real) or not low <= value <= high:
                raise InputError(f"{name}={value!r}: should be a number from {low:g} to {high:g}")


# ------------------------------------------------------------------------------ alignment


@dataclass
class Stack:
    """The inputs on one grid: a reader per epoch, the grid's transform/CRS, measured shifts."""

    readers: list[WarpedVRT]
    transform: Affine
    crs: object | None           # None for plain images
    shape: tuple[int, int]
    shifts_px: list[tuple[float, float]] = field(default_factory=list)
    rotations_deg: list[float] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)    # GDAL handles are not thread-safe
    #: per epoch, its map's DSM on the grid (bilinear), or None (a plain raster, a map without one)
    surfaces: list[WarpedVRT | None] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.base_transforms = [r.transform for r in self.readers]     # the grid each reader was opened on
        self.surfaces = self.surfaces or [None] * len(self.readers)

    @property
    def pixel_area_m2(self) -> float:
        return abs(self.transform.a * self.transform.e) if self.crs is not None else 1.0

    def read(self, i: int, window: Window) -> tuple[np.ndarray, np.ndarray]:
        """RGB (rows, cols, 3) uint8 and validity (rows, cols) of epoch ``i`` in ``window``
        (which may reach beyond the grid: outside is invalid)."""
        bands = _three_bands(self._read_inside(self.readers[i], window))
        return np.moveaxis(bands.filled(0), 0, 2).astype(np.uint8), ~np.ma.getmaskarray(bands).any(axis=0)

    def heights(self, i: int, window: Window) -> np.ndarray:
        """Epoch ``i``'s DSM over ``window`` (which may reach beyond the grid): (rows, cols)
        float32 m; holes and the outside at the lowest height read."""
        data = self._read_inside(self.surfaces[i], window)[0]
        return np.asarray(data.filled(float(data.min()) if data.count() else 0.0), np.float32)

    def _read_inside(self, vrt: WarpedVRT, window: Window) -> np.ma.MaskedArray:
        """``vrt``'s bands over ``window`` of the grid, (bands, rows, cols), masked where the
        window reaches beyond the grid (a WarpedVRT reads no further)."""
        rows, cols = int(window.height), int(window.width)
        r0, c0 = max(int(window.row_off), 0), max(int(window.col_off), 0)
        r1 = min(int(window.row_off) + rows, self.shape[0])
        c1 = min(int(window.col_off) + cols, self.shape[1])
        values = np.zeros((vrt.count, rows, cols), vrt.dtypes[0])
        mask = np.ones(values.shape, bool)
        if r1 > r0 and c1 > c0:
            with self.lock:
                data = vrt.read(window=Window(c0, r0, c1 - c0, r1 - r0), masked=True)
            inner = (slice(None), slice(r0 - int(window.row_off), r1 - int(window.row_off)),
                     slice(c0 - int(window.col_off), c1 - int(window.col_off)))
            values[inner], mask[inner] = data.data, np.ma.getmaskarray(data)
        return np.ma.MaskedArray(values, mask)

    def close(self) -> None:
        for vrt in (*self.readers, *(s for s in self.surfaces if s is not None)):
            vrt.src_dataset.close()
            vrt.close()


def _three_bands(data: np.ma.MaskedArray) -> np.ma.MaskedArray:
    """The first three bands of a (bands, rows, cols) read, a single band repeated thrice."""
    return data[:3] if data.shape[0] >= 3 else np.repeat(data[:1], 3, axis=0)


def raster_of(path: Path) -> Path:
    """The raster an input names: itself, or the orthophoto of an ``aeromap map`` output folder."""
    if not path.is_dir():
        return path
    ortho = path / "orthophoto.tif"
    if not ortho.is_file():
        raise InputError(f"{path}: a folder without orthophoto.tif (give an image, or an aeromap map output folder)")
    return ortho


def surface_of(raster: Path) -> Path | None:
    """The DSM beside an ``aeromap map`` orthophoto (true mode writes one), or None."""
    dsm = raster.parent / "dsm.tif"
    return dsm if raster.name == "orthophoto.tif" and dsm.is_file() else None


def open_stack(paths: list[Path], finest: float = 0.0) -> Stack:
    """Open the rasters (or map folders' orthophotos) onto the grid of the first one over their
    common area, no finer than ``finest`` (CRS units, for georeferenced rasters)."""
    if len(paths) < 2:
        raise InputError("change detection needs at least two images")
    paths = [raster_of(p) for p in paths]
    sources = []
    for path in paths:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", NotGeoreferencedWarning)
                sources.append(rasterio.open(path))
        except rasterio.errors.RasterioIOError as exc:
            raise InputError(f"{path}: cannot read the image ({exc})") from exc
    georeferenced = [s.crs is not None for s in sources]
    if any(georeferenced) and not all(georeferenced):
        names = [p.name for p, g in zip(paths, georeferenced) if not g]
        raise InputError(f"{', '.join(names)}: not georeferenced, but the other images are")
    if all(georeferenced):
        return _georeferenced_stack(paths, sources, finest)
    rows = min(s.height for s in sources)
    cols = min(s.width for s in sources)
    flip = Affine(1, 0, 0, 0, -1, 0)
    readers = [WarpedVRT(s, src_crs=PLAIN_CRS, src_transform=flip, crs=PLAIN_CRS, transform=flip,
                         width=cols, height=rows, resampling=Resampling.bilinear) for s in sources]
    return Stack(readers, flip, None, (rows, cols))


def _georeferenced_stack(paths, sources, finest: float) -> Stack:
    from rasterio.warp import transform_bounds

    crs = sources[0].crs
    bounds = [transform_bounds(s.crs, crs, *s.bounds) for s in sources]
    w, s_, e, n = (max(b[0] for b in bounds), max(b[1] for b in bounds),
                   min(b[2] for b in bounds), min(b[3] for b in bounds))
    if w >= e or s_ >= n:
        raise InputError(f"{', '.join(p.name for p in paths)}: the images do not overlap")
    native = max(abs(sources[0].res[0]), abs(sources[0].res[1]))
    res = max(native, finest if sources[0].crs.is_projected else 0.0)
    resampling = Resampling.average if res > 1.5 * native else Resampling.bilinear
    left, top = sources[0].bounds.left, sources[0].bounds.top      # snap to the first one's pixels
    w = left + np.ceil((w - left) / res - 1e-6) * res
    n = top - np.ceil((top - n) / res - 1e-6) * res
    cols, rows = int((e - w) / res + 1e-6), int((n - s_) / res + 1e-6)
    transform = Affine(res, 0, w, 0, -res, n)
    readers = [WarpedVRT(src, crs=crs, transform=transform, width=cols, height=rows,
                         resampling=resampling) for src in sources]
    surfaces = [_open_surface(surface_of(p), crs, transform, (rows, cols)) for p in paths]
    return Stack(readers, transform, crs, (rows, cols), surfaces=surfaces)


def _open_surface(path: Path | None, crs, transform: Affine, shape: tuple[int, int]) -> WarpedVRT | None:
    """A map's DSM on the grid, or None (with a warning naming it if it cannot be read: the
    shadows are then told by their colour alone)."""
    if path is None:
        return None
    try:
        return WarpedVRT(rasterio.open(path), crs=crs, transform=transform, width=shape[1], height=shape[0],
                         resampling=Resampling.bilinear)
    except rasterio.errors.RasterioError as exc:
        log.warning("%s: cannot read the DSM (%s); shadows are told by their colour alone", path, exc)
        return None


def coregister(stack: Stack, size: int = 1024) -> None:
    """Measure how each later epoch sits against the first and re-open it so that it lines up.

    Two GPS-placed maps differ by a similarity (metres of shift, a fraction of a degree of
    rotation, a little scale): it is estimated from SIFT matches over the whole common area read
    at most 2 × ``size`` px a side (RANSAC), or, with too few matches, by phase correlation
    there. Then phase correlation (sub-pixel) on the central window at full resolution refines
    the shift."""
    rows, cols = stack.shape
    factor = max(1.0, max(rows, cols) / (2 * size))
    coarse = (max(1, round(rows / factor)), max(1, round(cols / factor)))
    side = min(size, rows, cols)
    centre = Window((cols - side) // 2, (rows - side) // 2, side, side)
    stack.shifts_px, stack.rotations_deg = [(0.0, 0.0)], [0.0]
    ref = _grey(stack, 0, None, coarse)
    for i in range(1, len(stack.readers)):
        img = _grey(stack, i, None, coarse)
        to_grid = Affine.scale(cols / coarse[1], rows / coarse[0])
        moved = to_grid * _similarity(ref, img) * ~to_grid           # grid px of the first → of epoch i
        _reopen(stack, i, moved)
        fx, fy = _shift(_grey(stack, 0, centre), _grey(stack, i, centre), side / 8, side / 8)
        moved = moved * Affine.translation(fx, fy)
        _reopen(stack, i, moved)
        stack.shifts_px.append((float(moved.c), float(moved.f)))
        stack.rotations_deg.append(float(np.degrees(np.arctan2(moved.d, moved.a))))


def _similarity(ref: np.ndarray, img: np.ndarray, least: int = 12) -> Affine:
    """The similarity that takes pixel (col, row) of grey ``ref`` to the same ground in grey
    ``img`` (both (rows, cols) float32): SIFT, ratio test, RANSAC; failing that the phase
    correlation's shift (or none)."""
    sift = cv2.SIFT_create(4000)
    k1, d1 = sift.detectAndCompute(np.clip(ref, 0, 255).astype(np.uint8), None)
    k2, d2 = sift.detectAndCompute(np.clip(img, 0, 255).astype(np.uint8), None)
    if d1 is not None and d2 is not None and len(k1) >= least and len(k2) >= least:
        pairs = cv2.BFMatcher().knnMatch(d1, d2, k=2)
        good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < 0.8 * n.distance]
        if len(good) >= least:
            a = np.float32([k1[m.queryIdx].pt for m in good])
            b = np.float32([k2[m.trainIdx].pt for m in good])
            m, inliers = cv2.estimateAffinePartial2D(a, b, ransacReprojThreshold=2.0)
            if m is not None and int(inliers.sum()) >= least:
                return Affine(*m[0], *m[1])
    dx, dy = _shift(ref, img, ref.shape[0] / 4, ref.shape[1] / 4)
    return Affine.translation(dx, dy)


def _reopen(stack: Stack, i: int, moved: Affine) -> None:
    """Re-open epoch ``i`` so that grid pixel (col, row) shows what was at ``moved`` · (col, row)."""
    def moved_vrt(old: WarpedVRT) -> WarpedVRT:
        new = WarpedVRT(old.src_dataset, src_crs=old.src_crs, src_transform=old.src_transform, crs=old.crs,
                        transform=stack.base_transforms[i] * moved, width=stack.shape[1], height=stack.shape[0],
                        resampling=old.resampling)
        old.close()
        return new

    stack.readers[i] = moved_vrt(stack.readers[i])
    if stack.surfaces[i] is not None:
        stack.surfaces[i] = moved_vrt(stack.surfaces[i])


def _grey(stack: Stack, i: int, window: Window | None, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Epoch ``i`` in grey (rows, cols) float32: a window, or the whole grid read at ``shape``."""
    if window is not None:
        rgb = stack.read(i, window)[0]
    else:
        with stack.lock:
            data = stack.readers[i].read(out_shape=(stack.readers[i].count, *shape),
                                         resampling=Resampling.average, masked=True)
        rgb = np.ascontiguousarray(np.moveaxis(_three_bands(data).filled(0), 0, 2)).astype(np.uint8)
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)


def _shift(ref: np.ndarray, img: np.ndarray, max_dy: float, max_dx: float) -> tuple[float, float]:
    """Phase-correlation shift (dx, dy) px of ``img`` against ``ref``; (0, 0) if unsure."""
    hann = cv2.createHanningWindow((ref.shape[1], ref.shape[0]), cv2.CV_32F)
    (dx, dy), response = cv2.phaseCorrelate(ref, img, hann)
    if response < 0.05 or abs(dx) > max_dx or abs(dy) > max_dy:
        return 0.0, 0.0
    return dx, dy


# ---------------------------------------------------------------------------- difference


def histogram_lut(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """Per band (3, 256) lookup tables that map ``after``'s histograms onto ``before``'s."""
    luts = np.empty((3, 256), np.uint8)
    for b in range(3):
        h_ref = np.bincount(before[..., b].ravel(), minlength=256).cumsum()
        h_src = np.bincount(after[..., b].ravel(), minlength=256).cumsum()
        luts[b] = np.searchsorted(h_ref / h_ref[-1], h_src / h_src[-1]).clip(0, 255)
    return luts


def apply_lut(image: np.ndarray, luts: np.ndarray) -> np.ndarray:
    return np.dstack([luts[b][image[..., b]] for b in range(3)])


def difference(before: np.ndarray, after: np.ndarray, method: Method) -> np.ndarray:
    """The difference image (rows, cols) float32 of two aligned, normalised RGB windows."""
    if method is Method.CELIK:
        grey = [cv2.GaussianBlur(cv2.equalizeHist(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)), (5, 5), 0)
                for x in (before, after)]
        return np.abs(grey[0].astype(np.float32) - grey[1].astype(np.float32))
    la, lb = (cv2.cvtColor(x, cv2.COLOR_RGB2LAB).astype(np.float32) for x in (before, after))
    parts = [_colour_distance(cv2.GaussianBlur(la, (0, 0), s), cv2.GaussianBlur(lb, (0, 0), s)) for s in (1, 2)]
    half = [cv2.GaussianBlur(cv2.pyrDown(x), (0, 0), 2) for x in (la, lb)]    # σ = 4 at half resolution
    parts.append(cv2.resize(_colour_distance(*half), (la.shape[1], la.shape[0]), interpolation=cv2.INTER_LINEAR))
    parts.append(np.abs(_local_contrast(la[..., 0]) - _local_contrast(lb[..., 0])))
    d = sum(p / (np.median(p[::4, ::4]) + 1e-3) for p in parts) / len(parts)
    return cv2.GaussianBlur(d.astype(np.float32), (0, 0), 3)


def _colour_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance over the channels of two (rows, cols, 3) float32 images."""
    d = cv2.subtract(a, b)
    return cv2.sqrt(cv2.transform(cv2.multiply(d, d), np.ones((1, 3), np.float32)))


def _local_contrast(grey: np.ndarray, sigma: float = 3.0) -> np.ndarray:
    mean = cv2.GaussianBlur(grey, (0, 0), sigma)
    return np.sqrt(np.maximum(cv2.GaussianBlur(grey * grey, (0, 0), sigma) - mean * mean, 0))


def neighbourhoods(diff: np.ndarray, h: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """The h × h neighbourhoods (N, h²) of the pixels ``(rows, cols)``, mirrored at the borders;
    a pixel's neighbourhood starts h // 2 before it, as ``cv2.filter2D``'s anchor does."""
    pad = np.pad(diff, ((h // 2, h - 1 - h // 2),) * 2, mode="reflect")
    du, dv = np.divmod(np.arange(h * h), h)
    return pad[rows[:, None] + du, cols[:, None] + dv]


@dataclass
class Classifier:
    """Celik's PCA + k-means, fitted on a sample of difference images.

    Projecting every pixel's neighbourhood onto a principal component is a correlation with
    that component's h × h kernel, so :meth:`predict` runs as image filters, never building the
    (pixels × h²) matrix.
    """

    pca: PCA
    kmeans: KMeans
    change: list[int]
    h: int

    @classmethod
    def fit(cls, diffs: list[np.ndarray], config: ChangeConfig, seed: int = 0) -> Classifier:
        h = config.h
        rng = np.random.default_rng(seed)
        blocks = np.vstack([d[: d.shape[0] // h * h, : d.shape[1] // h * h]
                            .reshape(d.shape[0] // h, h, d.shape[1] // h, h).swapaxes(1, 2).reshape(-1, h * h)
                            for d in diffs])
        pca = PCA(config.variance, random_state=seed).fit(blocks)
        per = 200_000 // len(diffs)
        vectors = np.vstack([neighbourhoods(d, h, rng.integers(0, d.shape[0], per), rng.integers(0, d.shape[1], per))
                             for d in diffs])
        kmeans = KMeans(config.k, n_init=3, random_state=seed).fit(pca.transform(vectors))
        means = np.array([vectors[kmeans.labels_ == c].mean() if np.any(kmeans.labels_ == c) else -np.inf
                          for c in range(config.k)])
        typical, top = float(np.median(vectors)), int(np.argmax(means))
        if means[top] <= typical:                    # a flat difference (the same image twice): nothing changed
            change = []
        elif config.method is Method.CELIK:          # the published rule: the highest cluster only
            change = [top]
        else:              # and every other cluster far above the image's typical difference
            far = means >= max(CHANGE_RATIO * typical, np.nextafter(typical, np.inf))
            change = sorted({top} | {int(c) for c in np.flatnonzero(far)})
        return cls(pca, kmeans, change, h)

    def features(self, diff: np.ndarray) -> np.ndarray:
        """PCA coordinates of every pixel's neighbourhood: (rows, cols, components) float32."""
        h = self.h
        out = np.empty(diff.shape + (self.pca.n_components_,), np.float32)
        offset = self.pca.components_ @ self.pca.mean_
        for j, component in enumerate(self.pca.components_):
            kernel = component.reshape(h, h).astype(np.float32)
            out[..., j] = cv2.filter2D(diff, cv2.CV_32F, kernel, anchor=(h // 2, h // 2),
                                       borderType=cv2.BORDER_REFLECT_101) - offset[j]
        return out

    def predict(self, diff: np.ndarray) -> np.ndarray:
        """Change mask (rows, cols) of a difference image: nearest cluster centre in change."""
        features = self.features(diff.astype(np.float32))
        centres = self.kmeans.cluster_centers_.astype(np.float32)
        distance = np.stack([np.sum((features - c) ** 2, axis=-1) for c in centres])
        return np.isin(np.argmin(distance, axis=0), self.change)


def mad_bands(rgb: np.ndarray, sigma: float, grey: bool) -> np.ndarray:
    """The bands IR-MAD compares, (rows, cols, p) float32: the RGB (p = 3) or, for grey images
    (SAR, panchromatic), one band, blurred by ``sigma`` px."""
    bands = rgb[..., :1] if grey else rgb
    x = bands.astype(np.float32)
    if sigma > 0:
        x = cv2.GaussianBlur(x, (0, 0), sigma)
    return x.reshape(rgb.shape[0], rgb.shape[1], -1)


def context_bands(rgb: np.ndarray, sigma: float, grey: bool) -> np.ndarray:
    """What the learnt model sees of the first date, (rows, cols, 2p + 1) float32: the bands
    blurred by ``sigma`` and by 3 ``sigma`` + 2 px, and the grey levels' local contrast."""
    near, far = mad_bands(rgb, sigma, grey), mad_bands(rgb, 3 * sigma + 2, grey)
    contrast = _local_contrast(near.mean(axis=2), 3 * sigma + 2)
    return np.dstack([near, far, contrast])


def log_chi_square(model: Mad | Regression, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """log(χ² + ε) of two windows' features (rows, cols, ·) → (rows, cols) float32."""
    z = model.chi_square(x.reshape(-1, x.shape[-1]), y.reshape(-1, y.shape[-1]))
    return np.log(z + 1e-3 * model.bands).reshape(x.shape[:2])


@dataclass
class CastShadows:
    """What two epochs' DSMs say of a window, all (rows, cols) bool: where each casts a shadow
    under its own sun, where each may (within SHADOW_NEAR_M of those), and where the surface
    itself stayed (heights within SURFACE_SAME_M)."""

    before: np.ndarray
    after: np.ndarray
    near_before: np.ndarray
    near_after: np.ndarray
    steady: np.ndarray

    @classmethod
    def of(cls, first: tuple[np.ndarray, np.ndarray], second: tuple[np.ndarray, np.ndarray], rise: float,
           res: float) -> CastShadows:
        """From each epoch's (heights, cast shadows) on a grid of ``res`` m; the second DSM's
        median lies ``rise`` m above the first's."""
        (ha, sa), (hb, sb) = first, second
        moved = (np.abs(hb - ha - rise) >= SURFACE_SAME_M).astype(np.uint8)
        moved = cv2.morphologyEx(moved, cv2.MORPH_OPEN, _disc(EDGE_JITTER_M / res))
        near = _disc(SHADOW_NEAR_M / res)
        return cls(sa, sb, cv2.dilate(sa.astype(np.uint8), near) > 0, cv2.dilate(sb.astype(np.uint8), near) > 0,
                   moved == 0)


def _disc(radius_px: float) -> np.ndarray:
    r = max(1, round(radius_px))
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def relit(a: np.ndarray, b: np.ndarray, gains: np.ndarray, medians: tuple[float, float] | None = None,
          shade: CastShadows | None = None, window: int = 9) -> np.ndarray:
    """Pixels (rows, cols) bool where the later RGB window ``b`` shows the ground of ``a``
    under other light, a shadow come or gone.

    Always, after the global per-band ``gains`` (3,), the bands' log ratios move together, by
    more than RELIT_FACTOR (each within SHADOW_TINT of their mean). Then either the DSMs say so —
    where the surface stayed (``shade.steady``), the darker side lies near its epoch's cast
    shadows and the brighter side outside its own — or, without
    them or elsewhere, the colours do: the darker of the two is dark — below SHADOW_DARK × its
    epoch's median grey level (``medians``; default: each window's own) — and either the change
    has the strength and colour of a shadow — more than SHADOW_FACTOR, and as the shaded side is
    lit by the open sky alone, its red falls further than its blue, by SKYLIGHT in log ratio —
    or the local texture still correlates (normalised cross-correlation over ``window``² of the
    grey levels above RELIT_NCC). New paint or a new roof changes the colour or the texture in
    another way."""
    x, y = (cv2.GaussianBlur(v.astype(np.float32), (0, 0), 1.0) + DARK_OFFSET for v in (a, b))
    ratios = np.log(y / x) - np.log(gains)
    level = ratios.mean(axis=2)
    tint = np.max(np.abs(ratios - level[..., None]), axis=2)
    together = (np.abs(level) > np.log(RELIT_FACTOR)) & (tint < SHADOW_TINT)
    ga, gb = x.mean(axis=2), y.mean(axis=2)
    ma, mb = medians if medians is not None else (float(np.median(ga)), float(np.median(gb)))
    shaded = np.where(level < 0, gb / mb, ga / ma)
    skylight = (np.sign(level) * (ratios[..., 0] - ratios[..., 2]) > SKYLIGHT) & (np.abs(level) > np.log(SHADOW_FACTOR))
    box = lambda v: cv2.boxFilter(v, -1, (window, window))        # noqa: E731
    mean_a, mean_b = box(ga), box(gb)
    cov = box(ga * gb) - mean_a * mean_b
    ncc = cov / np.sqrt(np.maximum(box(ga * ga) - mean_a**2, 1e-3) * np.maximum(box(gb * gb) - mean_b**2, 1e-3))
    coloured = (shaded < SHADOW_DARK) & (skylight | (ncc > RELIT_NCC))
    if shade is None:
        return together & coloured
    cast = np.where(level < 0, shade.near_after & ~shade.before, shade.near_before & ~shade.after) & shade.steady
    return together & (cast | coloured)


@dataclass
class GraphCut:
    """Change where the pair's chi-square is improbable without change, decided as a whole: a
    minimum cut of the pixel grid (PyMaxflow) whose data term is log(χ² / t), with t the
    chi-square's ``significance`` quantile (the statistics are calibrated on the unchanged
    majority, so one t holds for any site), and whose smoothness term joins 4-neighbours, so a
    roof or a field flips as one and isolated pixels stay put. In place of k-means plus
    morphology."""

    log_threshold: float
    smoothness: float

    @classmethod
    def fit(cls, model: Mad | Regression, config: ChangeConfig) -> GraphCut:
        return cls(float(np.log(chi2.isf(config.significance, model.bands))), config.smoothness)

    def predict(self, score: np.ndarray) -> np.ndarray:
        """Change mask (rows, cols) of a log chi-square window."""
        import maxflow

        data = score - self.log_threshold
        if data.max() <= 0:                  # nothing above the threshold: nothing to cut
            return np.zeros(score.shape, bool)
        graph = maxflow.Graph[float]()
        nodes = graph.add_grid_nodes(score.shape)
        graph.add_grid_edges(nodes, self.smoothness)
        graph.add_grid_tedges(nodes, np.maximum(data, 0), np.maximum(-data, 0))
        graph.maxflow()
        return ~graph.get_grid_segments(nodes)


def clean(mask: np.ndarray, radius: int, min_area_px: int) -> np.ndarray:
    """Opening then closing with a disc, then components smaller than ``min_area_px`` dropped."""
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    out = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, disc)
    out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, disc)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(out, connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_area_px
    keep[0] = False
    return keep[labels]


# ----------------------------------------------------------------------------------- run


def _windows(shape: tuple[int, int], block: int):
    rows, cols = shape
    for r in range(0, rows, block):
        for c in range(0, cols, block):
            yield Window(c, r, min(block, cols - c), min(block, rows - r))


def _sample_windows(shape: tuple[int, int], count: int, size: int) -> list[Window]:
    """Up to ``count`` windows of at most ``size`` px spread evenly over the grid."""
    rows, cols = shape
    h, w = min(size, rows), min(size, cols)
    per_side = max(1, int(np.ceil(np.sqrt(count))))
    offsets_r = np.linspace(0, rows - h, per_side).round().astype(int)
    offsets_c = np.linspace(0, cols - w, per_side).round().astype(int)
    windows = {(int(r), int(c)) for r in offsets_r for c in offsets_c}
    return [Window(c, r, w, h) for r, c in sorted(windows)][:count]


def _padded(window: Window) -> Window:
    return Window(window.col_off - MARGIN, window.row_off - MARGIN, window.width + 2 * MARGIN,
                  window.height + 2 * MARGIN)


def epoch_pairs(epochs: int) -> list[tuple[int, int]]:
    """The pairs of epochs compared: each later one against the first, then each later one
    against the next (a change that lasted does not change again)."""
    return [(0, i) for i in range(1, epochs)] + [(i, i + 1) for i in range(1, epochs - 1)]


class Detector:
    """Change maps of pairs of epochs (:func:`epoch_pairs`), window by window; models, gains and
    classifiers are per pair."""

    def __init__(self, stack: Stack, config: ChangeConfig):
        self.stack, self.config = stack, config
        self.pairs = epoch_pairs(len(stack.readers))
        samples = _sample_windows(stack.shape, config.sample_windows, config.sample_size)
        reads = [[stack.read(e, _padded(w)) for w in samples] for e in range(len(stack.readers))]
        self.grey = all(_is_grey(x) for epoch in reads for x, _ in epoch)
        self.models, self.gains, self.medians, self.luts, self.classifiers = [], [], [], [], []
        for k, (i, j) in enumerate(self.pairs):
            pairs = [(*a, *b) for a, b in zip(reads[i], reads[j])]
            if config.method.statistical:
                self.models.append(self._fit_model(pairs))
                self.gains.append(_gains(pairs))
                self.medians.append(_median_greys(pairs))
                self.classifiers.append(GraphCut.fit(self.models[k], config))
            else:
                self.luts.append(_lut(pairs))
                self.classifiers.append(Classifier.fit([self._difference(*pair, k)[0] for pair in pairs], config))
        self.suns = self._suns() if config.method.statistical and config.shadows and not self.grey else None

    def _suns(self, cell_m: float = 1.0, size: int = 512) -> list[tuple[float, float]] | None:
        """Each epoch's sun, found from its DSM (the highest of each cell, as the casters are)
        and orthophoto read whole at ≥ ``cell_m`` (at most ``size`` px a side); None unless
        every epoch has a DSM that casts shadows. Sets ``self.reach``, how far (grid px) a
        shadow falls from its caster at the lowest sun, and ``self.levels``, each DSM's median
        height (two flights' GPS heights differ by metres)."""
        stack = self.stack
        if stack.crs is None or not stack.crs.is_projected or any(s is None for s in stack.surfaces):
            return None
        res = abs(stack.transform.a)
        factor = max(cell_m / res, max(stack.shape) / size, 1.0)
        shape = (max(1, round(stack.shape[0] / factor)), max(1, round(stack.shape[1] / factor)))
        suns, relief, self.levels = [], 0.0, []
        for i, surface in enumerate(stack.surfaces):
            with stack.lock, WarpedVRT(surface.src_dataset, crs=surface.crs, resampling=Resampling.max,
                                       transform=surface.transform * Affine.scale(stack.shape[1] / shape[1],
                                                                                  stack.shape[0] / shape[0]),
                                       width=shape[1], height=shape[0]) as coarse:
                dsm = coarse.read(1, masked=True)
            if not dsm.count():
                return None
            dsm = np.asarray(dsm.filled(float(dsm.min())), np.float32)
            grey = _grey(stack, i, None, shape)
            sun = find_sun(dsm, grey, grey > 0, res * factor)
            if sun is None:
                return None
            suns.append(sun)
            relief = max(relief, float(np.ptp(dsm)))
            self.levels.append(float(np.median(dsm)))
        self.reach = int(np.ceil(shadow_reach_m(relief, min(el for _, el in suns)) / res))
        return suns

    def shaded(self, i: int, window: Window) -> tuple[np.ndarray, np.ndarray]:
        """Epoch ``i``'s DSM over ``window`` and where it casts a shadow under the epoch's sun:
        (rows, cols) float32 m and (rows, cols) bool."""
        reach, res = self.reach, abs(self.stack.transform.a)
        around = Window(window.col_off - reach, window.row_off - reach, window.width + 2 * reach,
                        window.height + 2 * reach)
        heights = self.stack.heights(i, around)
        inner = (slice(reach, reach + int(window.height)), slice(reach, reach + int(window.width)))
        return heights[inner], cast_shadows(heights, res, self.suns[i], reach * res)[inner]

    def _features(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's inputs of two RGB windows: (rows, cols, ·) each."""
        sigma = self.config.sigma
        first = context_bands if self.config.method is Method.LEARNT else mad_bands
        return first(a, sigma, self.grey), mad_bands(b, sigma, self.grey)

    def _fit_model(self, pairs: list[tuple], count: int = 50_000, seed: int = 0) -> Mad | Regression:
        """IR-MAD, or the learnt model, of a later epoch against the first on a sample of the
        sample windows' valid pixels (``pairs``: first RGB, its validity, later RGB, its
        validity)."""
        features = [self._features(a, b) for a, _, b, _ in pairs]
        x = np.concatenate([fa[va & vb] for (fa, _), (_, va, _, vb) in zip(features, pairs)])
        y = np.concatenate([fb[va & vb] for (_, fb), (_, va, _, vb) in zip(features, pairs)])
        if len(x) == 0:
            raise InputError("the images have no valid pixels in common")
        pick = np.random.default_rng(seed).choice(len(x), min(len(x), count), replace=False)
        fit = fit_regression if self.config.method is Method.LEARNT else fit_mad
        return fit(x[pick], y[pick])

    def _difference(self, a, va, b, vb, k: int, shade: CastShadows | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Pair ``k``'s difference of two RGB windows (rows, cols, 3) with their validity: the
        log chi-square or the classifier's difference image, and the common validity."""
        valid = va & vb
        b = b.copy()
        b[~valid] = a[~valid]                       # no-data does not look like change
        if self.config.method.statistical:
            model = self.models[k]
            score = log_chi_square(model, *self._features(a, b))
            if self.config.shadows and not self.grey:      # relit: what no change looks like, χ² = p
                score[relit(a, b, self.gains[k], self.medians[k], shade)] = np.log(model.bands)
            return score, valid
        return difference(a, apply_lut(b, self.luts[k]), self.config.method), valid

    def decide(self, diff: np.ndarray, valid: np.ndarray, k: int) -> np.ndarray:
        """Change mask of pair ``k``'s difference window: the graph cut (IR-MAD) or the
        classifier, then morphology."""
        return clean(self.classifiers[k].predict(diff) & valid, self.config.radius, self.config.min_area_px)

    def window_maps(self, window: Window, scale: float) -> tuple[list, list, list, tuple]:
        """Per pair of epochs: change mask, validity and difference over ``window`` (cropped),
        and thumbnails of the first and last epochs at ``scale``."""
        padded = _padded(window)
        inner = (slice(MARGIN, MARGIN + window.height), slice(MARGIN, MARGIN + window.width))
        reads = [self.stack.read(e, padded) for e in range(len(self.stack.readers))]
        surfaces = [self.shaded(e, padded) for e in range(len(reads))] if self.suns else None
        masks, valids, diffs = [], [], []
        for k, (i, j) in enumerate(self.pairs):
            shade = None
            if surfaces:
                shade = CastShadows.of(surfaces[i], surfaces[j], self.levels[j] - self.levels[i],
                                       abs(self.stack.transform.a))
            diff, valid = self._difference(*reads[i], *reads[j], k, shade)
            masks.append(self.decide(diff, valid, k)[inner])
            valids.append(valid[inner])
            diffs.append(diff[inner])
        size = (max(1, round(window.width * scale)), max(1, round(window.height * scale)))
        thumbs = tuple(cv2.resize(x[inner], size, interpolation=cv2.INTER_AREA) for x in (reads[0][0], reads[-1][0]))
        return masks, valids, diffs, thumbs


def _is_grey(rgb: np.ndarray) -> bool:
    return bool(np.array_equal(rgb[..., 0], rgb[..., 1]) and np.array_equal(rgb[..., 1], rgb[..., 2]))


def _gains(pairs: list[tuple]) -> np.ndarray:
    """Median ratio (3,) of each band of the later epoch to the first's over the valid pixels
    of ``pairs`` (first RGB, validity, later RGB, validity): the global change of light that
    :func:`relit` discounts."""
    ratios = np.concatenate([(b[va & vb] + DARK_OFFSET) / (a[va & vb] + DARK_OFFSET) for a, va, b, vb in pairs])
    return np.median(ratios, axis=0) if len(ratios) else np.ones(3)


def _median_greys(pairs: list[tuple]) -> tuple[float, float]:
    """The median grey level (+ DARK_OFFSET, as :func:`relit` sees it) of the first and the
    later epoch over the valid pixels of ``pairs``."""
    greys = [np.concatenate([p[k][p[1] & p[3]].mean(axis=1) for p in pairs]) for k in (0, 2)]
    return tuple(float(np.median(g)) + DARK_OFFSET if len(g) else 128.0 for g in greys)


def _lut(pairs: list[tuple]) -> np.ndarray:
    """Histogram matching of the later epoch onto the first over the valid pixels of ``pairs``."""
    first = np.concatenate([a[va & vb] for a, va, b, vb in pairs])
    later = np.concatenate([b[va & vb] for a, va, b, vb in pairs])
    return histogram_lut(first[None], later[None])


def _write_mask(dst, window: Window, mask: np.ndarray, valid: np.ndarray) -> None:
    dst.write(np.where(valid, mask.astype(np.uint8), NODATA)[None], window=window)


def _open_map(path: Path, stack: Stack):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        return _create_map(path, stack)


def _create_map(path: Path, stack: Stack):
    return rasterio.open(path, "w", driver="GTiff", width=stack.shape[1], height=stack.shape[0], count=1,
                         dtype="uint8", nodata=NODATA, crs=stack.crs,
                         transform=stack.transform if stack.crs is not None else Affine.identity(),
                         tiled=True, blockxsize=256, blockysize=256, compress="deflate")


def _window_polygons(mask: np.ndarray, diff: np.ndarray, transform: Affine) -> list[tuple]:
    """(polygon, pixel count, summed difference, touches the window's edge) of each change
    component in a window."""
    import shapely.geometry
    from rasterio.features import shapes

    count, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if count <= 1:
        return []
    sums = np.bincount(labels.ravel(), weights=diff.ravel(), minlength=count)
    sizes = np.bincount(labels.ravel(), minlength=count)
    edge = np.zeros(count, bool)
    edge[np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])] = True
    return [(shapely.geometry.shape(geom), int(sizes[int(v)]), float(sums[int(v)]), bool(edge[int(v)]))
            for geom, v in shapes(labels.astype(np.int32), mask=mask, transform=transform, connectivity=8)]


def _merge_polygons(parts: list[tuple], pixel_area: float) -> list[dict]:
    """Each change as one polygon with its area and mean difference: pieces cut by window edges
    are united, the others pass through."""
    import shapely

    whole = [{"geometry": g, "area_m2": n * pixel_area, "mean_difference": total / max(n, 1)}
             for g, n, total, edge in parts if not edge]
    cut = [p for p in parts if p[3]]
    if not cut:
        return whole
    merged = shapely.union_all([p[0] for p in cut])
    tree = shapely.STRtree([p[0] for p in cut])
    for piece in getattr(merged, "geoms", [merged]):
        members = [cut[j] for j in tree.query(piece, predicate="intersects")]
        pixels = sum(m[1] for m in members)
        whole.append({"geometry": piece, "area_m2": pixels * pixel_area,
                      "mean_difference": sum(m[2] for m in members) / max(pixels, 1)})
    return whole


def _ordered(pool: ThreadPoolExecutor, fn, items: list, ahead: int = 2):
    """``pool.map(fn, items)`` with at most ``ahead`` results waiting: memory stays bounded
    however many items there are."""
    pending = [pool.submit(fn, item) for item in items[:ahead]]
    for k in range(len(items)):
        result = pending.pop(0).result()
        if k + ahead < len(items):
            pending.append(pool.submit(fn, items[k + ahead]))
        yield result


def lasting(masks: list[np.ndarray], later: int) -> np.ndarray:
    """What changed from the first epoch to every one of the ``later`` epochs and not between
    them: ``masks`` (rows, cols) bool of :func:`epoch_pairs`'s pairs, in its order."""
    final = np.logical_and.reduce(masks[:later])
    for again in masks[later:]:
        final &= ~again
    return final


def run_change(paths: list[str | Path], out: str | Path, config: ChangeConfig = ChangeConfig(),
               progress=None) -> dict:
    """Detect changes between ``paths`` (first = reference) and write OUT/change.tif,
    changes.geojson, overlays and report.json. Returns the report.

    With three or more epochs each later one is compared with the first, written as
    ``change_<i>.tif``, and each with the next; ``change.tif`` is what :func:`lasting` keeps: a
    change must persist in every later epoch and not change again between them, so a shadow or
    a car seen once on a later date drops out, and so does what looks different every time (a
    pitched roof's faces under each sun, a field's texture). What only the first epoch shows
    cannot be told from a change that lasted.
    """
    paths = [raster_of(Path(p)) for p in paths]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    stack = open_stack(paths, config.finest_m)
    if config.coregister:
        coregister(stack)
    detector = Detector(stack, config)
    epochs = len(paths) - 1
    single = [out / f"change_{i}.tif" for i in range(1, epochs + 1)] if epochs > 1 else []
    writers = [_open_map(p, stack) for p in [out / "change.tif", *single]]
    parts, changed, valid_px = [], 0, 0
    windows = list(_windows(stack.shape, config.block))
    try:
        scale = min(1.0, OVERLAY_SIZE / max(stack.shape))
        overlays = [np.zeros((round(stack.shape[0] * scale), round(stack.shape[1] * scale), 3), np.uint8)
                    for _ in range(2)]
        with ThreadPoolExecutor(max_workers=2) as pool:    # OpenCV and numpy release the GIL
            results = _ordered(pool, lambda w: detector.window_maps(w, scale), windows)
            for n, (window, (masks, valids, diffs, thumbs)) in enumerate(zip(windows, results)):
                r, c = round(window.row_off * scale), round(window.col_off * scale)
                for canvas, thumb in zip(overlays, thumbs):
                    part = canvas[r:r + thumb.shape[0], c:c + thumb.shape[1]]
                    part[:] = thumb[: part.shape[0], : part.shape[1]]
                final, valid = lasting(masks, epochs), np.logical_and.reduce(valids)
                _write_mask(writers[0], window, final, valid)
                for w, m, v in zip(writers[1:], masks, valids):
                    _write_mask(w, window, m, v)
                changed += int(final.sum())
                valid_px += int(valid.sum())
                transform = stack.transform * Affine.translation(window.col_off, window.row_off)
                parts += _window_polygons(final, np.mean(diffs[:epochs], axis=0), transform)
                if progress:
                    progress(n + 1, len(windows))
    finally:
        for w in writers:
            w.close()
    polygons = _merge_polygons(parts, stack.pixel_area_m2)
    _write_geojson(out / "changes.geojson", polygons, stack)
    write_overlays(overlays, out)
    res = abs(stack.transform.a)
    report = {
        "inputs": [str(p) for p in paths], "method": config.method.value,
        "config": {k: (v.value if isinstance(v, enum.Enum) else v) for k, v in asdict(config).items()},
        "georeferenced": stack.crs is not None, "crs": str(stack.crs) if stack.crs else None,
        "shape": list(stack.shape), "pixel_size": res,
        "shifts_px": stack.shifts_px, "shifts_m": [(dx * res, dy * res) for dx, dy in stack.shifts_px],
        "rotations_deg": stack.rotations_deg,
        "suns": detector.suns,       # per epoch (azimuth, elevation) found from its DSM, or None
        "pixels_valid": valid_px, "pixels_changed": changed,
        "changed_area_m2": changed * stack.pixel_area_m2, "changes": len(polygons),
        "seconds": round(time.perf_counter() - start, 2),
    }
    with atomic_path(out / "report.json") as tmp:
        tmp.write_text(json.dumps(report, indent=1))
    stack.close()
    return report


def _write_geojson(path: Path, polygons: list[dict], stack: Stack) -> None:
    import shapely
    import shapely.geometry

    geometries = [p["geometry"] for p in polygons]
    if stack.crs is not None and geometries:
        geometries = geometry_to_lonlat(geometries, stack.crs)
    features = []
    for p, geom in zip(polygons, geometries):
        features.append({"type": "Feature", "geometry": shapely.geometry.mapping(geom),
                         "properties": {"area_m2": round(p["area_m2"], 2),
                                        "mean_difference": round(p["mean_difference"], 3)}})
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({"type": "FeatureCollection", "features": features}))


def write_overlays(overlays: list[np.ndarray], out: Path) -> None:
    """``before.png`` and ``after.png``: the first and last epochs (RGB thumbnails) with the
    changes outlined in red."""
    with rasterio.open(out / "change.tif") as src:
        mask = src.read(1, out_shape=overlays[0].shape[:2], resampling=Resampling.nearest) == 1
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    for name, rgb in zip(("before.png", "after.png"), overlays):
        image = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        cv2.drawContours(image, contours, -1, (0, 0, 255), 2)
        cv2.imwrite(str(out / name), image)


def scores(predicted: np.ndarray, truth: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """Precision, recall, F1 and Cohen's kappa of a change mask against the truth, and the counts."""
    valid = np.ones_like(truth, bool) if valid is None else valid
    p, t = predicted[valid].astype(bool), truth[valid].astype(bool)
    tp, fp, fn = int(np.sum(p & t)), int(np.sum(p & ~t)), int(np.sum(~p & t))
    tn = int(p.size - tp - fp - fn)
    return {"tp": tp, "fp": fp, "fn": fn, "tn": tn, **metrics(tp, fp, fn, tn)}


def metrics(tp: int, fp: int, fn: int, tn: int) -> dict:
    n = tp + fp + fn + tn
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    observed = (tp + tn) / n
    expected = ((tp + fp) * (tp + fn) + (fn + tn) * (fp + tn)) / n**2
    kappa = (observed - expected) / (1 - expected) if expected < 1 else 0.0
    return {"precision": precision, "recall": recall, "f1": f1, "kappa": kappa}
