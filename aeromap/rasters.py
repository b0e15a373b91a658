"""Raster I/O shared by every stage: a north-up grid, float height rasters, windowed COG writing.

All writes go to a temporary name first and are renamed when complete (atomic artefacts).
"""

from __future__ import annotations

import contextlib
import os
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
import rasterio.errors
from rasterio.crs import CRS
from rasterio.shutil import copy as rio_copy
from rasterio.transform import Affine
from rasterio.windows import Window

from aeromap.errors import GeoError, InputError
from aeromap.files import atomic_path, full_disk_named, make_folder, temporary_path

NODATA_HEIGHT = -9999.0

#: GDAL's block cache while writing mosaics, MB (its default, 5 % of RAM, grows with the mosaic).
GDAL_CACHE_MB = 256


def check_raster(path: str | os.PathLike, label: str) -> None:
    """Fail before any work if ``path`` is missing, not a raster GDAL reads, or has no CRS;
    ``label`` names it in the message ("DEM", "orthophoto", …)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: {label} file not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)   # said below
            with rasterio.open(path) as src:
                crs = src.crs
    except rasterio.errors.RasterioIOError as exc:
        raise InputError(f"{path}: cannot read the {label} ({exc})") from exc
    if crs is None:
        raise GeoError(f"{path}: the {label} has no CRS, so it cannot be placed on the map")


@dataclass(frozen=True)
class Grid:
    """A north-up raster grid: ``(left, top)`` outer corner, square ``res`` metres, ``shape`` (rows, cols)."""

    crs: CRS
    left: float
    top: float
    res: float
    shape: tuple[int, int]

    @classmethod
    def covering(cls, crs, bounds: tuple[float, float, float, float], res: float) -> Grid:
        """The grid of pixel size ``res`` snapped to multiples of ``res`` covering ``(w, s, e, n)``."""
        w, s, e, n = bounds
        left, top = np.floor(w / res) * res, np.ceil(n / res) * res
        cols = int(np.ceil((e - left) / res))
        rows = int(np.ceil((top - s) / res))
        return cls(CRS.from_user_input(crs), float(left), float(top), float(res), (rows, cols))

    @property
    def transform(self) -> Affine:
        return Affine(self.res, 0.0, self.left, 0.0, -self.res, self.top)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        rows, cols = self.shape
        return (self.left, self.top - rows * self.res, self.left + cols * self.res, self.top)

    def window_grid(self, window: Window) -> Grid:
        """The sub-grid covered by ``window``."""
        return Grid(
            self.crs, self.left + window.col_off * self.res, self.top - window.row_off * self.res,
            self.res, (int(window.height), int(window.width)),
        )

    def slices(self, bounds: tuple[float, float, float, float]) -> tuple[slice, slice] | None:
        """Row and column slices of the pixels overlapping ``bounds`` (w, s, e, n), or None."""
        w, s, e, n = bounds
        c0 = max(int((w - self.left) // self.res), 0)
        c1 = min(int(np.ceil((e - self.left) / self.res)), self.shape[1])
        r0 = max(int((self.top - n) // self.res), 0)
        r1 = min(int(np.ceil((self.top - s) / self.res)), self.shape[0])
        return (slice(r0, r1), slice(c0, c1)) if r1 > r0 and c1 > c0 else None

    def part(self, rows: slice, cols: slice) -> Grid:
        """The sub-grid of the given row and column slices."""
        return self.window_grid(Window(cols.start, rows.start, cols.stop - cols.start, rows.stop - rows.start))

    def windows(self, size: int = 1024) -> Iterator[Window]:
        """Row-major blocks of at most ``size`` × ``size`` pixels."""
        rows, cols = self.shape
        for r in range(0, rows, size):
            for c in range(0, cols, size):
                yield Window(c, r, min(size, cols - c), min(size, rows - r))

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World E (cols,) and N (rows,) of the pixel centres."""
        rows, cols = self.shape
        e = self.left + (np.arange(cols) + 0.5) * self.res
        n = self.top - (np.arange(rows) + 0.5) * self.res
        return e, n


def write_heights(path, heights: np.ndarray, grid: Grid) -> None:
    """Write a (rows, cols) float height raster (NaN → nodata) as a tiled, compressed GeoTIFF."""
    data = np.where(np.isfinite(heights), heights, NODATA_HEIGHT).astype(np.float32)
    with atomic_path(path) as tmp, rasterio.open(
        tmp, "w", driver="GTiff", width=grid.shape[1], height=grid.shape[0], count=1,
        dtype="float32", crs=grid.crs, transform=grid.transform, nodata=NODATA_HEIGHT,
        tiled=True, blockxsize=256, blockysize=256, compress="deflate", predictor=3,
    ) as dst:
        dst.write(data, 1)


def write_rgb(path, rgb: np.ndarray, grid: Grid) -> None:
    """Write a (rows, cols, 3) uint8 image as a tiled GeoTIFF."""
    with atomic_path(path) as tmp, open_rgba(tmp, grid, "deflate", bands=3) as dst:
        dst.write(np.moveaxis(rgb, 2, 0))


def write_mask(path, mask: np.ndarray, grid: Grid) -> None:
    """Write a (rows, cols) mask as a uint8 GeoTIFF (1 where ``mask`` is true, else 0), tiled, compressed."""
    with atomic_path(path) as tmp, rasterio.open(
        tmp, "w", driver="GTiff", width=grid.shape[1], height=grid.shape[0], count=1, dtype="uint8",
        crs=grid.crs, transform=grid.transform, tiled=True, blockxsize=256, blockysize=256, compress="deflate",
    ) as dst:
        dst.write(np.asarray(mask).astype(np.uint8), 1)


def open_rgba(path, grid: Grid, compress: str | None = None, bands: int = 4):
    """A tiled GeoTIFF on ``grid`` open for writing RGB(A) uint8 windows.

    ``compress="deflate"`` uses level 1 on all CPUs: files ≈ 2 % larger than level 6, written
    twice as fast (these are working files; the published COG is compressed harder)."""
    options = {"compress": compress, "num_threads": "ALL_CPUS"} if compress else {}
    if compress == "deflate":
        options["zlevel"] = 1
    return rasterio.open(
        path, "w", driver="GTiff", width=grid.shape[1], height=grid.shape[0], count=bands,
        dtype="uint8", crs=grid.crs, transform=grid.transform, tiled=True, blockxsize=512,
        blockysize=512, BIGTIFF="IF_SAFER", photometric="RGB", alpha="YES" if bands == 4 else "NO",
        interleave="band", SPARSE_OK="TRUE", **options,
    )


class CogWriter:
    """Write an RGBA uint8 mosaic window by window, then publish it as a Cloud-Optimised GeoTIFF.

    Only one window is in memory at a time; the COG driver builds the overviews from the file.
    """

    def __init__(self, path, grid: Grid, bands: int = 4):
        self.path = Path(path)
        self.grid = grid
        make_folder(self.path.parent)
        self._tmp = temporary_path(self.path.with_name(self.path.stem + "_blocks.tif"))
        with full_disk_named(self.path):
            self._dst = open_rgba(self._tmp, grid, bands=bands)
        self.publish_seconds = 0.0

    def write(self, window: Window, rgba: np.ndarray) -> None:
        """``rgba``: (bands, rows, cols) uint8 for ``window``."""
        with full_disk_named(self.path):
            self._dst.write(rgba, window=window)

    def close(self) -> None:
        """Finish the COG (DEFLATE, 512 px blocks, overviews) and remove the block file."""
        start = time.perf_counter()
        try:
            with full_disk_named(self.path):
                self._dst.close()
            with atomic_path(self.path) as tmp:
                rio_copy(
                    self._tmp, tmp, driver="COG", COMPRESS="DEFLATE", PREDICTOR="2", LEVEL="1",
                    BLOCKSIZE="512", OVERVIEWS="AUTO", RESAMPLING="AVERAGE", BIGTIFF="IF_SAFER",
                    NUM_THREADS="ALL_CPUS",
                )
        finally:
            self._tmp.unlink(missing_ok=True)
            self.publish_seconds = time.perf_counter() - start

    def __enter__(self) -> CogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            with contextlib.suppress(Exception):    # the error being raised says what went wrong
                self._dst.close()
            self._tmp.unlink(missing_ok=True)
