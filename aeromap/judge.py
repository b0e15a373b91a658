"""How an orthophoto of a simulated survey compares with the truth the simulator wrote: ghosts
(wrong colour where some photo could not see the ground), roof outlines, block offsets, and
whether what no photo saw was filled anyway. Used by the true-orthophoto tests and benchmark."""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import rasterio
from rasterio.enums import Resampling
from rasterio.vrt import WarpedVRT
from scipy import ndimage
from skimage import measure

from aeromap.photos import scan
from aeromap.poses import frames_from_file
from aeromap.quality import measure_offsets
from aeromap.rasters import Grid
from aeromap.terrain import Terrain
from aeromap.visibility import blind_spot_counts

#: Surfaces this far above the DTM are roofs (taller than the simulator's trees).
ROOF_MIN_M = 12.0


def read_rgb_on(path, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """An RGB(A) raster resampled (area average) onto ``grid``: (rows, cols, 3) float32 and the
    (rows, cols) bool mask of pixels with data."""
    with rasterio.open(path) as src, WarpedVRT(src, crs=grid.crs, transform=grid.transform, width=grid.shape[1],
                                               height=grid.shape[0], resampling=Resampling.average) as vrt:
        data = vrt.read(masked=True)
        valid = ~np.ma.getmaskarray(data[:3]).any(axis=0)
        if vrt.count == 4:
            valid &= data[3].filled(0) >= 255
        return np.moveaxis(np.asarray(data[:3].filled(0), np.float32), 0, 2), valid


def colour_mismatch(image: np.ndarray, valid: np.ndarray, reference: np.ndarray, block: int = 40,
                    tolerance: float = 0.25) -> np.ndarray:
    """Pixels of ``image`` whose colour is not the ``reference``'s: (rows, cols) bool.

    ``image``, ``reference``: (rows, cols, 3) float on one grid; ``valid`` (rows, cols) bool.
    Both are smoothed over 3 × 3 pixels; each ``block`` × ``block`` block's brightness ratio
    (the median over its valid pixels) is divided out, so photo gains and vignetting are not
    mismatches; a pixel mismatches where the colour then differs by more than ``tolerance`` of
    the reference's brightness (the roof of one building and the grass beside it differ by ≥ 40 %).
    """
    a = cv2.blur(np.where(valid[..., None], image, 0).astype(np.float32), (3, 3))
    b = cv2.blur(reference.astype(np.float32), (3, 3))
    ratio = np.where(valid, a.sum(axis=2) / np.maximum(b.sum(axis=2), 1.0), np.nan)
    rows, cols = valid.shape
    br, bc = -(-rows // block), -(-cols // block)
    padded = np.full((br * block, bc * block), np.nan, np.float32)
    padded[:rows, :cols] = ratio
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        gain = np.nanmedian(padded.reshape(br, block, bc, block), axis=(1, 3))
    gain = np.nan_to_num(gain, nan=1.0).repeat(block, 0).repeat(block, 1)[:rows, :cols]
    error = np.linalg.norm(a / np.maximum(gain, 1e-3)[..., None] - b, axis=2)
    return valid & (error > tolerance * np.linalg.norm(b, axis=2) + 3.0)


def roof_shifts(image: np.ndarray, valid: np.ndarray, reference: np.ndarray, roofs: np.ndarray,
                margin: int = 20) -> np.ndarray:
    """Where each roof lies in ``image`` relative to ``reference``: (N, 2) shifts in pixels
    (columns, rows), one per labelled roof.

    ``roofs``: (rows, cols) int labels (0 = none) on the same grid as the (rows, cols, 3)
    images. Each roof's bounding box plus ``margin`` pixels is phase-correlated (grey gradient
    magnitude, Hann window; pixels without data take the window's mean), so the shift is that
    of the roof's outline. Roofs with more than a tenth of their own pixels without data (cut
    by the image's edge) are skipped.
    """
    def edges(rgb: np.ndarray, ok: np.ndarray) -> np.ndarray:
        grey = rgb.mean(axis=2).astype(np.float32)
        grey[~ok] = grey[ok].mean() if ok.any() else 0
        return cv2.magnitude(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))

    shifts = []
    for label, box in enumerate(ndimage.find_objects(roofs), start=1):
        if box is None or valid[box][roofs[box] == label].mean() < 0.9:
            continue
        win = tuple(slice(max(s.start - margin, 0), s.stop + margin) for s in box)
        ok = valid[win]
        hann = cv2.createHanningWindow(ok.shape[::-1], cv2.CV_32F)
        (dx, dy), _ = cv2.phaseCorrelate(edges(reference[win], np.ones_like(ok)), edges(image[win], ok), hann)
        shifts.append((dx, dy))
    return np.reshape(shifts, (-1, 2))


@dataclass
class SurveyTruth:
    """A simulated survey's truth on a map's grid, all (rows, cols): the heights above the
    ground, the true colours (rows, cols, 3), the pixels hidden from some photo that covers
    them (``occluded``) or from all that do (``unseen``), a band of ~0.2 m around every wall
    (resampling blurs it; the roof outlines judge it) and the roofs, labelled."""

    survey: Path
    gsd: float
    grid: Grid
    above: np.ndarray
    reference: np.ndarray
    occluded: np.ndarray
    unseen: np.ndarray
    walls: np.ndarray
    roofs: np.ndarray

    @classmethod
    def on(cls, survey: Path, ortho: Path) -> SurveyTruth:
        """The truth of the survey folder ``survey`` (:func:`aeromap.simulate.simulate`) on the
        grid of the orthophoto ``ortho``."""
        truth = survey / "truth"
        with rasterio.open(ortho) as src:
            grid = Grid(src.crs, src.bounds.left, src.bounds.top, src.res[0], (src.height, src.width))
        dsm = Terrain.from_dem(truth / "dsm.tif", grid.crs)
        above = dsm.sample(grid) - Terrain.from_dem(truth / "dtm.tif", grid.crs).sample(grid)
        _, frames = frames_from_file(scan(survey / "images").photos, truth / "poses.json", [])
        covering, hiding = blind_spot_counts(frames, grid, dsm)
        walls = ndimage.maximum_filter(above, 9) - ndimage.minimum_filter(above, 9) > 1.0
        roofs = measure.label(ndimage.binary_opening(above > ROOF_MIN_M, iterations=3))
        gsd = json.loads((truth / "survey.json").read_text())["gsd_m"]
        return cls(survey, gsd, grid, above, read_rgb_on(truth / "ortho.tif", grid)[0], hiding > 0,
                   (covering > 0) & (hiding == covering), walls, roofs)

    def score(self, ortho: Path) -> dict:
        """Ghosts (wrong colour on occluded ground or roofs, off the wall band) as a share of
        the occluded area, roof outline shifts and 64-pixel block offsets on bare ground and on
        roofs (in the photos' GSD), and the share of the unseen pixels that hold data."""
        image, valid = read_rgb_on(ortho, self.grid)
        ghosts = colour_mismatch(image, valid, self.reference) & self.occluded & ~self.walls
        shifts = np.hypot(*roof_shifts(image, valid, self.reference, self.roofs).T) * self.grid.res
        reference = self.survey / "truth" / "ortho.tif"
        ground = measure_offsets(ortho, reference, self.grid.res, 64, select=self._where(lambda h: abs(h) <= 0.1))
        roofs = measure_offsets(ortho, reference, self.grid.res, 64, select=self._where(lambda h: h >= ROOF_MIN_M))
        unseen = self.unseen & ~self.walls
        return {"ghost_share": ghosts.sum() / self.occluded.sum(), "roofs_judged": len(shifts),
                "roof_shift_max_gsd": (shifts.max() if len(shifts) else np.nan) / self.gsd,
                "ground_rmse_gsd": ground.rmse_m / self.gsd, "roof_rmse_gsd": roofs.rmse_m / self.gsd,
                "roof_blocks": len(roofs.shifts), "unseen_filled_share": (valid & unseen).sum() / max(unseen.sum(), 1)}

    def _where(self, test):
        """A ``select`` for :func:`measure_offsets`: blocks whose heights above the ground all pass ``test``."""
        def select(block: Grid) -> bool:
            part = self.grid.slices(block.bounds)
            return part is not None and bool(np.all(test(self.above[part])))
        return select


def mask_on(path, reference) -> np.ndarray:
    """A truth mask (uint8 GeoTIFF, 1 = set) resampled onto the grid of the open raster
    ``reference``: (rows, cols) bool, set where more than half of a cell is set."""
    from rasterio.vrt import WarpedVRT

    with rasterio.open(path) as src, WarpedVRT(src, crs=reference.crs, transform=reference.transform,
                                               width=reference.width, height=reference.height,
                                               resampling=Resampling.average, dtype="float32") as vrt:
        return vrt.read(1) > 0.5


def lasting_changes(epochs: list[Path], out: Path) -> Path:
    """The truth of a change that lasted, for simulated epochs each made of the one before
    (``aeromap simulate --epoch-of``): what changed into the second epoch and not again in any
    later one, written to ``out`` (uint8 GeoTIFF on the truth grid) from their
    ``truth/changes.tif``."""
    from aeromap.rasters import write_mask

    with rasterio.open(Path(epochs[1]) / "truth" / "changes.tif") as src:
        lasting = src.read(1) > 0
        grid = Grid(src.crs, src.transform.c, src.transform.f, src.transform.a, src.shape)
    for later in epochs[2:]:
        with rasterio.open(Path(later) / "truth" / "changes.tif") as src:
            lasting &= src.read(1) == 0
    write_mask(out, lasting, grid)
    return out


def change_scores(change_tif, truth_tif, shadow_tifs: tuple = ()) -> dict:
    """A change map (``aeromap change``'s change.tif) against the simulator's truth/changes.tif:
    precision, recall, F1 over the valid cells; with the two epochs' truth/shadow.tif also the
    share of the flagged area that only a moved shadow explains: flagged changes (connected
    components) that touch no true change, where one epoch is in shadow and the other is not.
    (A new building's own shadow is part of a true change, found or not.)"""
    from aeromap.change import scores

    with rasterio.open(change_tif) as ref:
        found = ref.read(1)
        truth = mask_on(truth_tif, ref)
        moved = mask_on(shadow_tifs[0], ref) ^ mask_on(shadow_tifs[1], ref) if shadow_tifs else None
    valid = found != 255
    flagged = (found == 1) & valid
    out = scores(flagged, truth, valid)
    if moved is not None:
        count, labels = cv2.connectedComponents(flagged.astype(np.uint8), connectivity=8)
        real = np.zeros(count, bool)
        real[np.unique(labels[flagged & truth])] = True
        false_alone = flagged & ~real[labels]
        out["shadow_share"] = float(np.sum(false_alone & moved)) / max(int(flagged.sum()), 1)
    return out
