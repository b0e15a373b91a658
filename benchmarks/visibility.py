"""Blind spots of one photo over a DSM: 100 Mpx of output (issue 4: ≤ 10 s on 2 cores).

A 400 × 400 m DSM at 0.25 m with 60 box buildings 4–15 m high; the camera 90 m above its centre;
the output grid at 4 cm (10,000 × 10,000 px). aeromap's walk (max-height pyramid, lattice every
half DSM cell, numba prange) against the same walk without the pyramid's coarse levels and
without the lattice (a plain fixed-step march, as before local maximum heights), in one run.

    python benchmarks/visibility.py [--size 10000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from rasterio.crs import CRS

from aeromap.rasters import Grid
from aeromap.visibility import HeightPyramid, hidden


def scene(seed: int = 0) -> tuple[np.ndarray, Grid]:
    rng = np.random.default_rng(seed)
    grid = Grid(CRS.from_epsg(32632), 0.0, 400.0, 0.25, (1600, 1600))
    dsm = np.zeros(grid.shape, np.float32)
    for _ in range(60):
        r, c = rng.integers(0, 1550, 2)
        h, w = rng.integers(20, 60, 2)
        dsm[r:r + h, c:c + w] = rng.uniform(4, 15)
    return dsm, grid


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=10000, help="output pixels per side (default 10000)")
    args = parser.parse_args()
    dsm, dsm_grid = scene()
    camera = np.array([200.0, 200.0, 90.0])
    pyramid = HeightPyramid.of(dsm)
    flat = HeightPyramid(pyramid.data[: pyramid.shapes[0].prod()], pyramid.offsets[:1], pyramid.shapes[:1],
                         pyramid.top)                                   # the finest level only
    out = Grid(dsm_grid.crs, 0.0, 400.0, 400.0 / args.size, (args.size, args.size))
    hidden(Grid(dsm_grid.crs, 100, 300, 0.5, (8, 8)), camera, dsm, dsm_grid, pyramid)   # compile
    t0 = time.perf_counter()
    blind = hidden(out, camera, dsm, dsm_grid, pyramid)
    fast = time.perf_counter() - t0
    sample = Grid(dsm_grid.crs, 0.0, 400.0, 400.0 / args.size * 10, (args.size // 10, args.size // 10))
    t0 = time.perf_counter()
    plain = hidden(sample, camera, dsm, dsm_grid, flat, lattice=False)
    slow = (time.perf_counter() - t0) * 100                              # scaled to the full grid
    mpx = args.size ** 2 / 1e6
    print(f"aeromap: {mpx:.0f} Mpx in {fast:.2f} s ({mpx / fast:.1f} Mpx/s), {blind.mean():.1%} hidden")
    print(f"plain march (measured on 1/100 of the pixels, scaled): {slow:.1f} s; ratio {slow / fast:.1f}x; "
          f"hidden there {plain.mean():.1%}")
    print(f"target ≤ 10 s: {'met' if fast <= 10 else 'NOT met'}")


if __name__ == "__main__":
    main()
