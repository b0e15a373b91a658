"""Seamlines and multiband blending of one 1024 × 1024 window of four photos (5 levels).

Times :func:`aeromap.mosaic.seam_labels` and :func:`aeromap.mosaic.blend_window` (best of three,
after a warm-up that compiles the kernels) on a smooth textured scene with a hole in each photo.

    python benchmarks/blend.py
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from aeromap.mosaic import blend_window, seam_labels


def scene(rows: int = 1024, cols: int = 1024) -> tuple[list, list, list]:
    """Four overlapping photos' (valid, nadir cost, RGB patch) over one smooth textured scene."""
    rng = np.random.default_rng(1)
    coarse = rng.uniform(40, 200, (rows // 64 + 4, cols // 64 + 4, 3)).astype(np.float32)
    truth = cv2.resize(coarse, ((cols // 64 + 4) * 64, (rows // 64 + 4) * 64), interpolation=cv2.INTER_CUBIC)
    truth = truth[64:64 + rows, 64:64 + cols]
    truth = np.clip(truth + cv2.GaussianBlur(rng.normal(0, 10, truth.shape).astype(np.float32), (0, 0), 1.0), 40, 200)
    yy, xx = np.indices((rows, cols))
    valid, nadir, patches = [], [], []
    for cy, cx in [(300, 300), (300, 750), (750, 300), (750, 750)]:
        hole = np.hypot(yy - cy - 50, xx - cx + 60) <= 40
        v = (np.abs(yy - cy) < 420) & (np.abs(xx - cx) < 420) & ~hole
        valid.append(v)
        nadir.append(np.where(v, np.hypot(yy - cy, xx - cx).astype(np.float32) / 500, np.inf).astype(np.float32))
        patches.append(np.where(v[..., None], truth, 255).astype(np.uint8))
    return valid, nadir, patches


def best_of(fn, runs: int = 3) -> float:
    best = np.inf
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    valid, nadir, patches = scene()
    labels = seam_labels(valid, nadir, 64)
    blend_window(patches, valid, labels, 5)               # compile / warm up
    seams = best_of(lambda: seam_labels(valid, nadir, 64))
    blend = best_of(lambda: blend_window(patches, valid, labels, 5))
    print(f"1024 x 1024, 4 photos, 5 levels: seam_labels {seams * 1e3:.0f} ms, blend_window {blend * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
