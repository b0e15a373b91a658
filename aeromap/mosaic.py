"""Seamless mosaic windows from ortho patches: seamlines, gain compensation, multiband blending.

The orthomosaic is built window by window. For one output window the caller has, for every photo
that sees it, the photo resampled onto the window (an *ortho patch*, ``(rows, cols, 3)``), the
mask of the pixels it sees and a per-pixel nadir cost. This module turns those into one seamless
RGBA window with three pure-array steps:

1. :func:`seam_labels` — which photo each output pixel comes from (distance-transform seamlines,
   ties broken by nearness to nadir);
2. :func:`overlap_stats` + :func:`solve_gains` — per-photo, per-channel gains that equalise the
   photos' brightness over their overlaps (Brown & Lowe 2007, as OpenCV's ``GainCompensator``);
3. :func:`blend_window` — Burt & Adelson multiresolution-spline (Laplacian pyramid) blending of
   the gain-corrected patches along the seams.

Every step is a deterministic function of the inputs in a bounded neighbourhood of each pixel,
so windows computed independently agree along their shared edges when they are padded:

* labels are exact on pixels at least :func:`label_pad` ``(edge_clip)`` (≈ 1.02 ``edge_clip``)
  from the padded window's border;
* the blend is exact (to ±1 grey level) on pixels at least :func:`pad_for` ``(levels)`` from the
  border, *provided the labels are exact there*, and provided the padded window's origin is a
  multiple of ``2**levels`` output pixels (pyramids subsample on even pixels: a shifted window
  has a different pyramid lattice);
* so a window that runs both steps itself needs ``label_pad(edge_clip) + pad_for(levels)``,
  rounded up so that its origin stays on the ``2**levels`` lattice (see :func:`window_pad`).

The per-pixel kernels are serial numba functions that release the GIL, and OpenCV releases it
too: parallelise over windows (threads), not inside one.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import shapely.geometry
from numba import njit
from rasterio import features
from rasterio.windows import Window
from skimage import measure

from aeromap.execute import SerialExecutor, trim_heap
from aeromap.files import atomic_path
from aeromap.frame import Frame, PhotoCache, decode_photo, project_grid, reduction_for, seen_frames
from aeromap.geodesy import geometry_to_lonlat
from aeromap.ortho import mosaic_report, write_windows
from aeromap.rasters import Grid
from aeromap.steps import StepTimes
from aeromap.terrain import Terrain
from aeromap.visibility import HeightPyramid, hidden

#: OpenCV's 5 × 5 chamfer distance is at least this fraction of the Euclidean distance.
CHAMFER_MIN_RATIO = 0.982

#: Default number of pyramid levels: a brightness step is spread over ≈ 3 · 2**5 ≈ 90 px.
DEFAULT_LEVELS = 5


# --------------------------------------------------------------------------------------------
# Seamlines
# --------------------------------------------------------------------------------------------

def edge_distance(valid: np.ndarray, edge_clip: float) -> np.ndarray:
    """Distance (pixels) of each valid pixel to the nearest non-valid one, clipped at ``edge_clip``.

    ``valid``: (rows, cols) bool. Returns (rows, cols) float32: ``min(d, edge_clip)`` on valid
    pixels, 0 elsewhere. ``d`` is OpenCV's 5 × 5 chamfer distance (−1.8 % to +1.9 % of
    Euclidean, 6× faster than the exact transform: 4 ms per megapixel). Pixels outside the window are
    *unknown*, not invalid: OpenCV's transform treats the image border as feature-free, which is
    what we want — the window border is not a photo edge (``tests/test_mosaic.py`` pins this
    down, so no padded copy of the mask is needed). Clipping makes the value depend only on the
    mask within :func:`label_pad` ``(edge_clip)`` of the pixel.
    """
    d = cv2.distanceTransform(np.ascontiguousarray(valid, bool).view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5)
    return np.minimum(d, np.float32(edge_clip), out=d)


@njit(cache=True, nogil=True)
def _take_better(labels, best_d, best_n, d, cost, mask, k):
    """Give pixels to photo ``k`` where it sees them farther from its edge, or as far and nearer nadir."""
    rows, cols = labels.shape
    for r in range(rows):
        for c in range(cols):
            if mask[r, c]:
                dd, bd = d[r, c], best_d[r, c]
                if dd > bd or (dd == bd and cost[r, c] < best_n[r, c]):
                    labels[r, c] = k
                    best_d[r, c] = dd
                    best_n[r, c] = cost[r, c]


def seam_labels(valid: Sequence[np.ndarray], nadir: Sequence[np.ndarray], edge_clip: float) -> np.ndarray:
    """Assign every output pixel to one photo: (rows, cols) int16 photo positions, -1 where none.

    ``valid[k]``: (rows, cols) bool, the pixels photo ``k`` sees (in true-ortho mode without its
    blind spots). ``nadir[k]``: (rows, cols) float32, a cost that is smaller nearer the photo's
    nadir (e.g. tan of the off-nadir angle); its values off ``valid[k]`` are ignored.

    The score is lexicographic: first the larger clipped edge distance
    ``d_k = min(distance to the nearest pixel photo k does not see, edge_clip)``
    (:func:`edge_distance`), then the smaller nadir cost, then the lower list position. Why
    lexicographic rather than ``nadir - alpha * d``: the two have unrelated units (pixels vs.
    tan), and ``alpha`` would have to change with resolution and altitude; the lexicographic
    order has a single, geometric parameter and a clean outcome. Where both photos are at least
    ``edge_clip`` inside, the nearest-to-nadir photo wins (best geometry, as the plain nadir
    mosaic); within ``edge_clip`` of an edge or blind spot the photo seen farther from its edge
    wins. In 1-D the seam is the nadir seam clamped to at least ``edge_clip`` from both photos'
    edges, or the middle of an overlap narrower than ``2 * edge_clip``; around a blind spot the
    other photo takes a margin of up to ``edge_clip``. Seams thus keep clear of edges and blind
    spots, which the blender needs (it reaches across seams).

    Keep the photo order consistent across windows (e.g. by global photo index): it only decides
    exact ties in both distance and nadir cost, but those must resolve the same way everywhere.
    Labels are exact on pixels at least :func:`label_pad` ``(edge_clip)`` from the window border.
    """
    if not valid:
        raise ValueError("seam_labels needs at least one photo")
    shape = valid[0].shape
    labels = np.full(shape, -1, np.int16)
    best_d = np.full(shape, -1.0, np.float32)
    best_n = np.full(shape, np.inf, np.float32)
    for k, (mask, cost) in enumerate(zip(valid, nadir)):
        mask = np.ascontiguousarray(mask, bool)
        if mask.any():
            _take_better(labels, best_d, best_n, edge_distance(mask, edge_clip),
                         np.ascontiguousarray(cost, np.float32), mask, k)
    return labels


# --------------------------------------------------------------------------------------------
# Gain compensation
# --------------------------------------------------------------------------------------------

def overlap_stats(patches: Sequence[np.ndarray], valid: Sequence[np.ndarray], index: Sequence[int],
                  out_sums: np.ndarray, out_counts: np.ndarray) -> None:
    """Accumulate pairwise overlap sums of one (low-resolution) window, in place.

    ``patches[k]``: (rows, cols, C) uint8/float, ``valid[k]``: (rows, cols) bool, for the photos
    with global indices ``index[k]`` (distinct). Adds to ``out_sums[i, j, c]`` (n, n, C) float64
    the sum of photo ``i``'s channel ``c`` over the pixels both ``i`` and ``j`` see, and to
    ``out_counts[i, j]`` (n, n, float or int) the number of those pixels (the diagonal gets each
    photo's own sums and counts; :func:`solve_gains` ignores it). Patch values off ``valid`` are
    never used (NaN is fine). Matrix products (BLAS) over all pixels, no loop over pairs.
    Means for :func:`solve_gains` are ``out_sums / out_counts[..., None]`` (see
    :func:`overlap_means`).
    """
    idx = np.asarray(index, np.intp)
    if len(set(idx.tolist())) != len(idx):
        raise ValueError("overlap_stats: index must not repeat a photo")
    if len(idx) == 0:
        return
    v = np.stack([m.reshape(-1) for m in valid]).astype(np.float64)                  # (P, m)
    sel = np.ix_(idx, idx)
    out_counts[sel] += (v @ v.T).astype(out_counts.dtype)
    for c in range(patches[0].shape[-1]):
        x = np.stack([np.where(m, p[..., c], 0).reshape(-1) for p, m in zip(patches, valid)])   # (P, m)
        out_sums[sel + (c,)] += x.astype(np.float64) @ v.T


def overlap_means(sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Mean intensities (n, n, C) float64 from :func:`overlap_stats` accumulators (0 where no overlap)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        means = sums / counts[..., None]
    return np.where(counts[..., None] > 0, means, 0.0)


def solve_gains(means: np.ndarray, counts: np.ndarray, sigma_n: float = 10.0,
                sigma_g: float = 0.1) -> np.ndarray:
    """Per-photo, per-channel gains (n, C) float64 that equalise overlapping photos.

    ``means[i, j, c]`` (n, n, C): mean of photo ``i`` over its overlap with photo ``j`` in grey
    levels (0–255 scale: ``sigma_n`` is in those units); ``counts[i, j]`` (n, n): overlap pixels
    (symmetric; the diagonal is ignored). Minimises, per channel, Brown & Lowe's

        e = Σ_{i≠j} N_ij ((g_i I_ij − g_j I_ji)² / σn² + (1 − g_i)² / σg²)

    by its normal equations (a dense n × n solve per channel). The prior pulls every gain towards
    1, which also shrinks the correction: with the defaults (OpenCV's) and means ≈ 100, photos
    ±20 % apart are left ≈ 5 % apart; ``sigma_g=1`` leaves < 0.1 %. Photos without overlaps get 1.
    """
    means = np.asarray(means, np.float64)
    n_ = np.array(counts, np.float64)
    np.fill_diagonal(n_, 0.0)
    alpha, beta = 1.0 / sigma_n**2, 1.0 / sigma_g**2
    gains = np.ones((means.shape[0], means.shape[2]))
    lonely = n_.sum(axis=1) == 0
    for c in range(means.shape[2]):
        i_ = np.where(n_ > 0, means[..., c], 0.0)
        a = -2.0 * alpha * n_ * i_ * i_.T
        a[np.diag_indices_from(a)] += (n_ * (2.0 * alpha * i_**2 + beta)).sum(axis=1)
        b = beta * n_.sum(axis=1)
        a[lonely] = 0.0
        a[lonely, lonely] = 1.0
        b[lonely] = 1.0
        gains[:, c] = np.linalg.solve(a, b)
    return gains


# --------------------------------------------------------------------------------------------
# Multiband blending
# --------------------------------------------------------------------------------------------

def pad_for(levels: int) -> int:
    """Padding (output pixels) that keeps a window's interior independent of its border.

    A level-``L`` Laplacian pyramid with OpenCV's 5-tap ``pyrDown``/``pyrUp`` kernels reaches
    ``2 (2^L − 1)`` pixels building the Gaussian pyramid and as far again collapsing it: the
    hard bound ``4 (2^L − 1)``, rounded up to ``4 · 2^L`` (a multiple of ``2^L``, which keeps
    padded windows on the pyramid lattice). Measured on a 2048-px scene cut in two (5 levels):
    pads of 96 and 128 give identical interiors, 64 agrees to ±1, 32 is off by 3.
    """
    return 4 * 2**levels


def levels_for(pad: int) -> int:
    """The most pyramid levels whose :func:`pad_for` fits in ``pad`` (at least 1)."""
    levels = 1
    while pad_for(levels + 1) <= pad:
        levels += 1
    return levels


def label_pad(edge_clip: float) -> int:
    """Padding (pixels) that makes :func:`seam_labels` exact on a window's interior.

    A pixel's clipped edge distance depends on the mask within ``edge_clip`` chamfer distance,
    i.e. at most ``edge_clip / CHAMFER_MIN_RATIO`` pixels (≈ 1.02 ``edge_clip``) away.
    """
    return int(np.ceil(edge_clip / CHAMFER_MIN_RATIO))


def window_pad(edge_clip: float, levels: int) -> int:
    """Padding for a window that computes its own labels and blend: ``label_pad + pad_for``,
    rounded up to a multiple of ``2**levels`` (so a window at ``i · size − pad`` stays aligned
    when ``size`` is a multiple of ``2**levels``)."""
    step = 2**levels
    return int(-(-(label_pad(edge_clip) + pad_for(levels)) // step) * step)


def _pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
    """Gaussian pyramid ``[image, pyrDown(image), …]`` of ``levels + 1`` float32 images."""
    pyr = [image]
    for _ in range(levels):
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


def _up(image: np.ndarray, like: np.ndarray) -> np.ndarray:
    """``pyrUp`` of ``image`` to the size of ``like``."""
    return cv2.pyrUp(image, dstsize=(like.shape[1], like.shape[0]))


def _max_levels(shape: tuple[int, ...]) -> int:
    """How many times an image of ``shape`` can be halved before a side drops below 2 pixels."""
    return max(int(np.floor(np.log2(max(min(shape[:2]), 1)))), 0)


# Fused per-pixel kernels (numpy would make a full-size temporary per operation); serial, as
# parallel kernels were 4× slower beside OpenCV's threads on 2 busy cores. Images are
# (rows, cols, channels) float32; 4-channel stacks hold three colour channels and a weight.

@njit(cache=True, nogil=True)
def _completed_stack(patch, valid, hard, mask):
    """(rows, cols, 4) float32: the patch where valid, else ``hard``; and ``mask`` as the weight."""
    rows, cols = valid.shape
    out = np.empty((rows, cols, 4), np.float32)
    for r in range(rows):
        for c in range(cols):
            if valid[r, c]:
                for ch in range(3):
                    out[r, c, ch] = np.float32(patch[r, c, ch])
            else:
                for ch in range(3):
                    out[r, c, ch] = hard[r, c, ch]
            out[r, c, 3] = np.float32(1.0) if mask[r, c] else np.float32(0.0)
    return out


@njit(cache=True, nogil=True)
def _paste(hard, taken, patch, known, mask):
    """Paste ``patch`` into the hard-seam mosaic where labelled ``mask``, and where it is
    ``known`` and nothing is ``taken`` yet (then mark it taken)."""
    rows, cols = mask.shape
    for r in range(rows):
        for c in range(cols):
            if mask[r, c] or (known[r, c] and not taken[r, c]):
                taken[r, c] = True
                for ch in range(3):
                    hard[r, c, ch] = np.float32(patch[r, c, ch])


@njit(cache=True, nogil=True)
def _add_band(num, den, g, up, top):
    """``num += w · (g − up)`` (``g`` alone at the top level) and ``den += w``, ``w = g[..., 3]``."""
    rows, cols = den.shape
    for r in range(rows):
        for c in range(cols):
            w = g[r, c, 3]
            if w == 0:
                continue
            den[r, c] += w
            for ch in range(3):
                band = g[r, c, ch] if top else g[r, c, ch] - up[r, c, ch]
                num[r, c, ch] += w * band


@njit(cache=True, nogil=True)
def _collapse_step(num, den, up, top):
    """Blended band ``num / den`` (0 where ``den`` is 0) plus the upsampled coarser result."""
    rows, cols = den.shape
    out = np.empty((rows, cols, 3), np.float32)
    for r in range(rows):
        for c in range(cols):
            d = den[r, c]
            for ch in range(3):
                band = num[r, c, ch] / d if d > 0 else np.float32(0.0)
                out[r, c, ch] = band if top else band + up[r, c, ch]
    return out


@njit(cache=True, nogil=True)
def _to_rgba(image, labels):
    """Rounded, clipped uint8 rgb (0 where ``labels < 0``) and alpha (255 where ``labels >= 0``)."""
    rows, cols = labels.shape
    rgb = np.zeros((rows, cols, 3), np.uint8)
    alpha = np.zeros((rows, cols), np.uint8)
    for r in range(rows):
        for c in range(cols):
            if labels[r, c] >= 0:
                alpha[r, c] = 255
                for ch in range(3):
                    rgb[r, c, ch] = np.uint8(min(max(image[r, c, ch] + np.float32(0.5), 0.0), 255.0))
    return rgb, alpha


def _rgb(patch: np.ndarray) -> np.ndarray:
    """Check a patch is (rows, cols, 3) and make it C-contiguous for the kernels."""
    if patch.ndim != 3 or patch.shape[2] != 3:
        raise ValueError(f"patches must be (rows, cols, 3), got {patch.shape}")
    return np.ascontiguousarray(patch)


def _accumulate(num: list[np.ndarray], den: list[np.ndarray], stack: np.ndarray, levels: int,
                box: tuple[slice, slice]) -> None:
    """Add one photo's weighted Laplacian pyramid to ``num`` and its weight pyramid to ``den``.

    ``stack`` (rows, cols, 4) float32: the completed patch and the photo's label mask over
    ``box`` of the window (see :func:`blend_box`), whose pyramid levels nest in the window's.
    """
    pyr = _pyramid(stack, levels)
    for level in range(levels + 1):
        top = level == levels
        up = pyr[level] if top else _up(pyr[level + 1], pyr[level])
        at = tuple(slice(b.start >> level, (b.start >> level) + n) for b, n in zip(box, pyr[level].shape[:2]))
        _add_band(num[level][at], den[level][at], pyr[level], up, top)


def blend_box(mask: np.ndarray, levels: int) -> tuple[slice, slice]:
    """Where a photo labelled ``mask`` (rows, cols, not empty) of a window enters the blend: the
    box around ``mask`` grown by :func:`pad_for` ``(levels)``, its start on the ``2**levels`` lattice and
    its end on it too or at the window's edge, so that its pyramid levels nest in the window's.

    A level-``L`` weight pyramid reaches ``2 (2^L − 1)`` pixels past the mask, and the bands
    there read the patch ``2 (2^L − 1) + 2^L`` pixels farther: within ``4 · 2^L``. Beyond the box
    the photo adds nothing, so blending over its box alone gives the same result as over the
    whole window, for a fraction of the pixels.
    """
    step, grow = 2**levels, pad_for(levels)
    box = []
    for axis in (1, 0):
        hit = np.flatnonzero(mask.any(axis=axis))
        size = mask.shape[1 - axis]
        start = max(0, (hit[0] - grow) // step * step)
        stop = -(-(hit[-1] + 1 + grow) // step) * step
        box.append(slice(start, size if stop >= size else stop))
    return box[0], box[1]


def _collapse(num: list[np.ndarray], den: list[np.ndarray]) -> np.ndarray:
    """Collapse the normalised blended pyramid ``num / den``: (rows, cols, 3) float32."""
    out = None
    for level in range(len(num) - 1, -1, -1):
        top = out is None
        up = num[level] if top else _up(out, num[level])
        out = _collapse_step(num[level], den[level], up, top)
    return out


def _hard_mosaic(patches: Sequence[np.ndarray], valid: Sequence[np.ndarray], labels: np.ndarray,
                 boxes: Sequence[tuple[slice, slice]]):
    """The hard-seam mosaic ``H`` (rows, cols, 3) float32 and the labelled photos' (patch, valid,
    mask, box)."""
    hard = np.zeros(labels.shape + (3,), np.float32)
    taken = labels >= 0
    work = []
    for k, (patch, box) in enumerate(zip(patches, boxes)):
        mask = labels == k
        known = np.ascontiguousarray(valid[k], bool)
        if known.shape != labels[box].shape or patch.shape[:2] != known.shape:
            raise ValueError(f"blend_window: photo {k}'s patch {patch.shape} and valid mask {known.shape} "
                             f"do not fill its box {labels[box].shape}")
        if mask.sum() != mask[box].sum() or (mask[box] & ~known).any():
            raise ValueError(f"blend_window: photo {k} is labelled where it is not valid")
        patch = _rgb(patch)
        _paste(hard[box], taken[box], patch, known, mask[box])
        if mask.any():
            work.append((patch, known, np.ascontiguousarray(mask[box]), box))
    return hard, work


def blend_window(patches: Sequence[np.ndarray], valid: Sequence[np.ndarray], labels: np.ndarray,
                 levels: int = DEFAULT_LEVELS, boxes: Sequence[tuple[slice, slice]] | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Multiband-blend ortho patches along the seams of ``labels``: (rgb, alpha).

    ``patches[k]``: (rows, cols, 3) uint8 or float32 (grey levels, gain-corrected);
    ``valid[k]``: (rows, cols) bool, where patch ``k`` holds real data (values elsewhere are
    never read and may be garbage, NaN included); ``labels``: (rows, cols) int16 from
    :func:`seam_labels`, -1 where no photo; ``labels == k`` must lie within ``valid[k]``.

    Near a seam each photo's pyramid reaches ≈ ``2 · 2^levels`` pixels past it, possibly into
    its own invalid area (an edge or a blind spot next to the seam). There each patch is
    completed with the hard-seam mosaic ``H`` (``patches[labels]``: what the other photos show
    there; where ``labels`` is -1, the first photo valid there, else 0), so only real data
    enters the pyramids. Each completed patch's Laplacian pyramid is weighted by the Gaussian
    pyramid of ``labels == k``; bands are summed and normalised by the summed weights level by
    level (as OpenCV's ``MultiBandBlender``, but with no epsilon: 0 only where no weight
    reaches) and collapsed. The result is linear: ``H`` plus the blend of each photo's
    difference to ``H`` on its valid area; the pyramid of a common image collapses back to it
    exactly wherever weight reaches, so values where no photo is valid never matter (no
    extrapolation is needed) and identical patches reproduce the input exactly, blind spots,
    gaps and seams notwithstanding. A brightness step is spread over ≈ ``3 · 2^levels`` pixels
    (1 to 19 of a 20 step: 87 px at 5 levels).

    ``boxes[k]`` (row and column slices of the window, default: all of it) is the part of the
    window that ``patches[k]`` and ``valid[k]`` cover; it must hold :func:`blend_box` of
    ``labels == k``, and then the result is the same as with whole-window patches.

    Returns rgb (rows, cols, 3) uint8 (0 where ``labels < 0``) and alpha (rows, cols) uint8
    (255 where ``labels >= 0``). Windows agree with each other to ±1 on pixels
    :func:`pad_for` ``(levels)`` inside their border if their origins are multiples of
    ``2**levels`` and their labels agree there.
    """
    labels = np.ascontiguousarray(labels)
    levels = min(levels, _max_levels(labels.shape))
    shapes = [labels.shape]
    for _ in range(levels):
        shapes.append(((shapes[-1][0] + 1) // 2, (shapes[-1][1] + 1) // 2))
    num = [np.zeros(s + (3,), np.float32) for s in shapes]
    den = [np.zeros(s, np.float32) for s in shapes]
    whole = (slice(0, labels.shape[0]), slice(0, labels.shape[1]))
    step = 2**levels
    for box in boxes or ():
        if any(b.start % step or (b.stop % step and b.stop != n) for b, n in zip(box, labels.shape)):
            raise ValueError(f"blend_window: box {box} is not on the {step}-pixel lattice of {levels} levels")
    hard, work = _hard_mosaic(patches, valid, labels, boxes or [whole] * len(patches))
    for patch, known, mask, box in work:
        _accumulate(num, den, _completed_stack(patch, known, hard[box], mask), levels, box)
    return _to_rgba(_collapse(num, den), labels)


# --------------------------------------------------------------------------------------------
# The mosaic, window by window
# --------------------------------------------------------------------------------------------

#: Photos are compared for gain compensation on a grid of at most this many pixels.
GAIN_GRID_PIXELS = 500_000


@dataclass(frozen=True, kw_only=True)
class BlendConfig:
    """How the seamless mosaic is made."""

    levels: int = DEFAULT_LEVELS    # pyramid levels: a seam's transition spans ≈ 3 · 2**levels px
    edge_clip: float = 64.0         # seams are kept this far (output px) from photo edges if they can be
    sigma_g: float = 0.25           # gain prior (1 sigma around gain 1)
    block: int = 1024               # output window size (px), before padding


@dataclass
class _Scene:
    """The photos that see the terrain, their :func:`~aeromap.frame.seen_bounds` and gains (n, 3);
    in true-ortho mode the max-height pyramid of the terrain (a DSM) for the blind spots."""

    frames: list[Frame]
    boxes: list[tuple]
    gains: np.ndarray
    occlusion: HeightPyramid | None = None


def blended_mosaic(frames: list[Frame], grid: Grid, terrain: Terrain, path, *, gsd: float,
                   config: BlendConfig = BlendConfig(), progress: Callable[[int, int], None] | None = None,
                   cache_mb: float = 1500.0, executor=None, occlusion: bool = False,
                   unseen_path: Path | None = None) -> dict:
    """Write the seamless mosaic of ``frames`` on ``grid`` as an RGBA COG at ``path``.

    Gains are solved once on a coarse grid; then every output window, padded by
    :func:`window_pad` so that it matches its neighbours, gets the photos' ortho patches, their
    seamlines (:func:`seam_labels`) and the multiband blend (:func:`blend_window`). Windows run on
    ``executor`` (:mod:`aeromap.execute`; default: in this process) and are written here as they
    arrive. Memory is bounded by the windows in flight and the photo caches, whatever the
    mosaic's size.

    With ``occlusion`` (true orthophoto: ``terrain`` is a DSM) each photo is valid only where
    the DSM does not hide the surface from it (:func:`aeromap.visibility.hidden`), so seams keep
    clear of blind spots and a pixel no photo sees stays no-data; the report's ``occlusion``
    says how much was hidden and how much no photo sees (:class:`_BlindSpots`), and
    ``unseen_path`` (GeoJSON) gets the outlines of the places no photo sees.
    """
    seen, boxes, unseen = seen_frames(frames, terrain)
    scene = _Scene(seen, boxes, np.ones((len(seen), 3)), HeightPyramid.of(terrain.heights) if occlusion else None)
    executor = executor or SerialExecutor()
    steps = StepTimes()
    with steps("gains"):
        scene.gains = photo_gains(scene, grid, terrain, gsd, config.sigma_g, executor)
        trim_heap()                          # the gains' decoded photos: the windows' workers need it
    reduction, pad = reduction_for(grid.res, gsd), window_pad(config.edge_clip, config.levels)
    windows = list(grid.windows(config.block))
    job = _Job(scene, grid, terrain, reduction, cache_budget(scene, grid, windows, pad, reduction,
                                                             cache_mb / executor.workers), pad, config)
    tasks = [(job, window) for window in windows]
    results = executor.map(_blend_task, tasks, progress=progress)
    failed: dict[str, str] = {}
    blind = _BlindSpots(grid, len(scene.frames)) if occlusion else None

    def mosaics():
        for window, (rgba, bad, counts, seconds) in zip(windows, results):
            failed.update(bad)
            steps.add(seconds)
            if blind is not None:
                blind.add(window, *counts)
            yield rgba

    filled = write_windows(path, grid, windows, mosaics(), steps)
    report = {**mosaic_report(grid, len(windows), filled, job.reduction, failed, unseen), "pad_px": job.pad,
              "cache_mb_per_worker": round(job.cache_mb),
              "gains": {f.name: [round(float(g), 4) for g in gains] for f, gains in zip(scene.frames, scene.gains)},
              "steps_s": steps.report()}
    if blind is not None:
        report["occlusion"] = blind.report([f.name for f in scene.frames])
        if unseen_path is not None:
            blind.write_geojson(unseen_path)
    return report


class _BlindSpots:
    """Blind-spot counts of a whole mosaic on its seam grid (:data:`SEAM_FACTOR` × coarser):
    in how many photos each cell is hidden, whether no photo sees it, and per-photo totals."""

    def __init__(self, grid: Grid, photos: int):
        shape = (-(-grid.shape[0] // SEAM_FACTOR), -(-grid.shape[1] // SEAM_FACTOR))
        self.grid = Grid(grid.crs, grid.left, grid.top, grid.res * SEAM_FACTOR, shape)
        self.cell_m2 = self.grid.res ** 2
        self.hidden_in = np.zeros(shape, np.uint8)
        self.unseen = np.zeros(shape, bool)
        self.by_photo = np.zeros(photos, np.int64)

    def add(self, window: Window, hidden_in: np.ndarray, unseen: np.ndarray, by_photo: dict[int, int]) -> None:
        """One window's counts (its seam-grid cells; ``window`` on multiples of SEAM_FACTOR)."""
        r, c = window.row_off // SEAM_FACTOR, window.col_off // SEAM_FACTOR
        self.hidden_in[r:r + hidden_in.shape[0], c:c + hidden_in.shape[1]] = hidden_in
        self.unseen[r:r + unseen.shape[0], c:c + unseen.shape[1]] = unseen
        for k, count in by_photo.items():
            self.by_photo[k] += count

    def report(self, names: list[str]) -> dict:
        """``occlusion`` of the report: areas in m², regions counted 8-connected."""
        occluded = self.hidden_in > 0
        regions = measure.label(self.unseen, connectivity=2).max()
        return {"occluded_area_m2": round(float(occluded.sum() * self.cell_m2), 2),
                "photos_hiding_mean": round(float(self.hidden_in[occluded].mean()), 2) if occluded.any() else 0.0,
                "unseen_area_m2": round(float(self.unseen.sum() * self.cell_m2), 2),
                "unseen_regions": int(regions),
                "hidden_m2_by_photo": {n: round(float(v * self.cell_m2), 2) for n, v in zip(names, self.by_photo)}}

    def write_geojson(self, path: Path) -> None:
        """The places no photo sees as lon/lat polygons with their areas (m²), a FeatureCollection."""
        polygons = [shapely.geometry.shape(g) for g, _ in features.shapes(
            self.unseen.view(np.uint8), mask=self.unseen, transform=self.grid.transform, connectivity=8)]
        lonlat = geometry_to_lonlat(polygons, self.grid.crs) if polygons else []
        items = [{"type": "Feature", "geometry": shapely.geometry.mapping(g),
                  "properties": {"area_m2": round(p.area, 2)}} for p, g in zip(polygons, lonlat)]
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps({"type": "FeatureCollection", "features": items}))


@dataclass(frozen=True)
class _Job:
    """What a worker needs to blend any window of the mosaic."""

    scene: _Scene
    grid: Grid
    terrain: Terrain
    reduction: int
    cache_mb: float
    pad: int
    config: BlendConfig


def cache_budget(scene: _Scene, grid: Grid, windows: list[Window], pad: int, reduction: int, most_mb: float) -> float:
    """Each worker's photo cache (MB): twice the decoded photos that the busiest window, padded
    by ``pad`` pixels, needs, and at most ``most_mb``.

    Consecutive windows share most of their photos, so the cache keeps those for the next
    window; a budget beyond that would only fill with photos of windows long done, and make the
    memory grow with the survey's size (up to ``most_mb``) rather than with its overlap.
    """
    if not windows or not scene.frames:
        return most_mb
    boxes = np.array(scene.boxes, float)                                  # (n, 4): w, s, e, n
    photo_mb = np.array([f.camera.width * f.camera.height * 3 for f in scene.frames]) / reduction ** 2 / 1e6
    offsets = np.array([(w.col_off, w.row_off, w.width, w.height) for w in windows], float)
    west = grid.left + (offsets[:, 0] - pad) * grid.res                   # (windows,) padded windows' bounds
    north = grid.top - (offsets[:, 1] - pad) * grid.res
    east = west + (offsets[:, 2] + 2 * pad) * grid.res
    south = north - (offsets[:, 3] + 2 * pad) * grid.res
    sees = ((boxes[None, :, 0] < east[:, None]) & (boxes[None, :, 2] > west[:, None])
            & (boxes[None, :, 1] < north[:, None]) & (boxes[None, :, 3] > south[:, None]))   # (windows, n)
    return float(min(most_mb, 2 * (sees @ photo_mb).max()))


#: Each worker process's decoded photos, by (reduction, budget), kept from one window to the next.
_CACHES: dict[tuple[int, float], PhotoCache] = {}


def _blend_task(task: tuple[_Job, Window]) -> tuple[np.ndarray | None, dict[str, str], tuple, dict]:
    """One window of the mosaic, in whichever process runs it: RGBA or None, the photos that
    could not be decoded, the window's blind-spot counts (see :class:`_BlindSpots`) and its
    seconds by step."""
    job, window = task
    cache = _CACHES.setdefault((job.reduction, job.cache_mb), PhotoCache(job.reduction, job.cache_mb))
    steps = StepTimes()
    rgba, counts = _blend_one(job.scene, job.grid, window, job.pad, job.terrain, cache, job.config, steps)
    return rgba, dict(cache.failed), counts, steps.seconds


def photo_gains(scene: _Scene, grid: Grid, terrain: Terrain, gsd: float, sigma_g: float, executor=None) -> np.ndarray:
    """Per-photo RGB gains (n, 3) from the photos' overlaps on a coarse copy of ``grid``; the
    photos each window needs are decoded on ``executor`` (default: in this process)."""
    n = len(scene.frames)
    rows, cols = grid.shape
    res = grid.res * max(1.0, np.sqrt(rows * cols / GAIN_GRID_PIXELS))
    coarse = Grid.covering(grid.crs, grid.bounds, res)
    cache = PhotoCache(reduction_for(res, gsd), budget_mb=300)
    sums, counts = np.zeros((n, n, 3)), np.zeros((n, n))
    for window in coarse.windows(_gain_window(scene, res)):
        sub = coarse.window_grid(window)
        needed = [f for f, box in zip(scene.frames, scene.boxes) if sub.slices(box) is not None and f not in cache]
        tasks = [(frame, cache.reduction) for frame in needed]
        for frame, decoded in zip(needed, (executor or SerialExecutor()).map(_decode_task, tasks)):
            cache.put(frame, *decoded)
        overlap_stats(*_patches(scene, sub, terrain, cache), sums, counts)
    return solve_gains(overlap_means(sums, counts), counts, sigma_g=sigma_g)


def _gain_window(scene: _Scene, res: float) -> int:
    """Side (pixels at ``res``) of the gain statistics' windows: about a photo's footprint, so
    that each holds a few dozen photos whatever the survey's size (their patches are stacked)."""
    sides = [min(east - west, north - south) for west, south, east, north in scene.boxes]
    return int(np.clip(np.median(sides) / res, 64, 512)) if sides else 512


def _decode_task(task: tuple[Frame, int]) -> tuple[np.ndarray | None, str | None]:
    """:func:`~aeromap.frame.decode_photo` in a worker."""
    return decode_photo(*task)


def _coverage(scene: _Scene, sub: Grid, terrain: Terrain, cache: PhotoCache) -> list[tuple]:
    """For the photos that see ``sub``: ``(scene index, part, map_x, map_y, cost, blind)`` (see
    :func:`_project`)."""
    seen = []
    for k in range(len(scene.frames)):
        projected = _project(scene, k, sub, terrain, cache)
        if projected is not None and (np.isfinite(projected[3]).any() or projected[4].any()):
            seen.append((k, *projected))
    return seen


def _project(scene: _Scene, k: int, sub: Grid, terrain: Terrain, cache: PhotoCache) -> tuple | None:
    """Photo ``k`` projected onto ``sub`` at the cache's reduction: ``(part, map_x, map_y, cost,
    blind)``, with ``part`` the (rows, cols) slices of ``sub`` its maps cover, ``cost`` (rows,
    cols) of ``sub``, the tan of the off-nadir angle (+inf where the photo does not see the
    surface), and ``blind`` (rows, cols) of ``sub``, the pixels hidden by the DSM (see
    :func:`_hide`); None if its seen bounds miss ``sub``."""
    part = sub.slices(scene.boxes[k])
    if part is None:
        return None
    frame = scene.frames[k]
    map_x, map_y, score = project_grid(frame, sub.part(*part), terrain, frame.camera.scaled(1 / cache.reduction))
    hidden_here = _hide(scene, k, sub.part(*part), terrain, score)
    cost = np.full(sub.shape, np.inf, np.float32)
    cost[part] = score
    blind = np.zeros(sub.shape, bool)
    blind[part] = hidden_here
    return part, map_x, map_y, cost, blind


def _hide(scene: _Scene, k: int, sub: Grid, terrain: Terrain, score: np.ndarray) -> np.ndarray:
    """In true-ortho mode, set ``score`` (rows, cols of ``sub``) to +inf where the DSM
    (``terrain``) hides the surface from photo ``k``; returns those pixels, (rows, cols) bool
    (none outside true-ortho mode)."""
    if scene.occlusion is None:
        return np.zeros(score.shape, bool)
    blind = np.isfinite(score)
    blind &= hidden(sub, scene.frames[k].pose.C, terrain.heights, terrain.grid, scene.occlusion)
    score[blind] = np.inf
    return blind


def _sample(scene: _Scene, k: int, part: tuple, map_x: np.ndarray, map_y: np.ndarray, shape: tuple,
            cache: PhotoCache, gain: bool = True) -> np.ndarray | None:
    """Photo ``k`` resampled onto a window of ``shape`` over ``part``: (rows, cols, 3) uint8,
    gain-corrected; None if the photo cannot be decoded."""
    image = cache.get(scene.frames[k])
    if image is None:
        return None
    patch = np.zeros(shape + (3,), np.uint8)
    sampled = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if gain:
        cv2.multiply(sampled, tuple(float(g) for g in scene.gains[k]) + (0.0,), dst=sampled)
    patch[part] = sampled
    return patch


def _patches(scene: _Scene, sub: Grid, terrain: Terrain, cache: PhotoCache
             ) -> tuple[list[np.ndarray], list[np.ndarray], list[int]]:
    """Uncorrected ortho patches (rows, cols, 3) uint8 of the photos that see ``sub``, their
    valid masks and scene indices (for the gain statistics)."""
    patches, valid, index = [], [], []
    for k, part, map_x, map_y, cost, _ in _coverage(scene, sub, terrain, cache):
        patch = _sample(scene, k, part, map_x, map_y, sub.shape, cache, gain=False)
        if patch is not None:
            patches.append(patch)
            valid.append(np.isfinite(cost))
            index.append(k)
    return patches, valid, index


def _blend_one(scene: _Scene, grid: Grid, window: Window, pad: int, terrain: Terrain, cache: PhotoCache,
               config: BlendConfig, steps: StepTimes) -> tuple[np.ndarray | None, tuple]:
    """One output window: (4, rows, cols) uint8 RGBA, or None where no photo sees it; and its
    blind-spot counts (see :func:`_coarse_seams`).

    Seamlines are placed among all the photos that see the padded window, on a grid
    :data:`SEAM_FACTOR` times coarser (seams need no finer detail, and the padded window's origin
    keeps that grid aligned from window to window); only the photos that win pixels are then
    projected at full resolution, resampled and blended.
    """
    padded = grid.window_grid(Window(window.col_off - pad, window.row_off - pad,
                                     window.width + 2 * pad, window.height + 2 * pad))
    inner = (slice(pad, pad + window.height), slice(pad, pad + window.width))
    with steps("decode"):
        for frame, box in zip(scene.frames, scene.boxes):
            if padded.slices(box) is not None:
                cache.get(frame)
    with steps("seams"):
        labels, winners, counts = _coarse_seams(scene, padded, inner, terrain, cache, config.edge_clip)
    if not winners:
        return None, counts
    with steps("projection"):
        boxes = [blend_box(labels == i, config.levels) for i in range(len(winners))]
        costs, patches = [], []
        for k, box in zip(winners, boxes):
            cost, patch = _project_box(scene, k, padded, box, terrain, cache)
            costs.append(cost)
            patches.append(patch)
        _settle(labels, costs, boxes)
    if not (labels[inner] >= 0).any():
        return None, counts
    with steps("blend"):
        rgb, alpha = blend_window(patches, [np.isfinite(c) for c in costs], labels, config.levels, boxes)
    return np.concatenate([np.moveaxis(rgb[inner], 2, 0), alpha[inner][None]]), counts


def _project_box(scene: _Scene, k: int, padded: Grid, box: tuple[slice, slice], terrain: Terrain,
                 cache: PhotoCache) -> tuple[np.ndarray, np.ndarray | None]:
    """Photo ``k`` projected over ``box`` of the ``padded`` window at full resolution: its cost
    (rows, cols) of the box (+inf where it does not see the surface) and its gain-corrected
    patch (rows, cols, 3) uint8 (None if it cannot be decoded)."""
    region = padded.part(*box)
    projected = _project(scene, k, region, terrain, cache)
    if projected is None:
        return np.full(region.shape, np.inf, np.float32), np.zeros(region.shape + (3,), np.uint8)
    part, map_x, map_y, cost, _ = projected
    return cost, _sample(scene, k, part, map_x, map_y, region.shape, cache)


def _settle(labels: np.ndarray, costs: list[np.ndarray], boxes: list[tuple[slice, slice]]) -> None:
    """Give the pixels of ``labels`` (rows, cols) whose photo does not see them at full resolution
    (coarse seam cells across a photo's edge or blind spot) to the photo nearest nadir that does
    (``costs[k]`` over ``boxes[k]`` of ``labels``, +inf where photo ``k`` does not see), or to
    none (-1); in place."""
    for k, (cost, box) in enumerate(zip(costs, boxes)):
        r, c = np.nonzero((labels[box] == k) & ~np.isfinite(cost))
        if not len(r):
            continue
        r, c = r + box[0].start, c + box[1].start
        best, label = np.full(len(r), np.inf, np.float32), np.full(len(r), -1, np.int16)
        for j, (other, (rows, cols)) in enumerate(zip(costs, boxes)):
            inside = (r >= rows.start) & (r < rows.stop) & (c >= cols.start) & (c < cols.stop)
            value = np.full(len(r), np.inf, np.float32)
            value[inside] = other[r[inside] - rows.start, c[inside] - cols.start]
            better = value < best
            best[better], label[better] = value[better], j
        labels[r, c] = label


#: Seamlines are placed on a grid this many times coarser than the mosaic's.
SEAM_FACTOR = 4


def _coarse_seams(scene: _Scene, padded: Grid, inner: tuple[slice, slice], terrain: Terrain, cache: PhotoCache,
                  edge_clip: float) -> tuple[np.ndarray, list[int], tuple]:
    """Seam labels (rows, cols) int16 of ``padded`` at full resolution, as positions in the
    returned list of scene indices (the photos that win pixels), -1 where no photo sees it; and
    the blind-spot counts of the seam grid's cells over ``inner`` (the window within
    ``padded``, on multiples of :data:`SEAM_FACTOR`): in how many photos each cell is hidden
    (uint8), whether a photo covers it but none sees it (bool), and hidden cells per photo."""
    rows, cols = padded.shape
    f = SEAM_FACTOR
    coarse = Grid(padded.crs, padded.left, padded.top, padded.res * f, (-(-rows // f), -(-cols // f)))
    seen = [s for s in _coverage(scene, coarse, terrain, cache) if cache.get(scene.frames[s[0]]) is not None]
    cells = tuple(slice(s.start // f, -(-s.stop // f)) for s in inner)
    hidden_in = np.zeros(coarse.shape, np.uint8)
    covered = np.zeros(coarse.shape, bool)
    by_photo = {}
    seen_any = np.zeros(coarse.shape, bool)
    for k, _, _, _, cost, blind in seen:
        hidden_in += blind
        covered |= blind
        seen_any |= np.isfinite(cost)
        by_photo[k] = int(blind[cells].sum())
    counts = (hidden_in[cells], (covered & ~seen_any)[cells], by_photo)
    if not seen:
        return np.full(padded.shape, -1, np.int16), [], counts
    costs = [cost for *_, cost, _ in seen]
    coarse_labels = seam_labels([np.isfinite(c) for c in costs], costs, edge_clip / f)
    used = np.unique(coarse_labels[coarse_labels >= 0])
    relabel = np.full(len(seen) + 1, -1, np.int16)
    relabel[used] = np.arange(len(used))
    labels = relabel[coarse_labels].repeat(f, axis=0).repeat(f, axis=1)[:rows, :cols]
    return np.ascontiguousarray(labels), [seen[i][0] for i in used], counts

