"""The live map's tiles: kept on disk and in memory, and a photo's pixels blended into them.

Each top-zoom tile keeps beside it a per-pixel score (tan of the off-nadir angle its pixel was
taken at) and the names of the photos blended into it, so that the next photo can be blended
nearest-to-nadir and a photo is never blended twice into one tile.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import morecantile
import numpy as np
from numba import njit
from pyproj import Transformer

from aeromap.files import atomic_path
from aeromap.web.tiles import TILE, WEB_MERCATOR, decode, tile_path, write_tile

LAYER = "ortho"


class TileStore:
    """The tiles on disk (``OUT/ortho/{z}/{x}/{y}.png``), each top-zoom tile's scores and photos
    beside them (``OUT/live/scores/{x}/{y}.npz``), and the most recently used decoded in memory."""

    def __init__(self, out: Path, ext: str, cache_mb: float):
        self.folder = out / LAYER
        self.scores = out / "live" / "scores"
        self.ext = ext
        self.budget = cache_mb * 1e6
        self._cache: OrderedDict[tuple, np.ndarray | None] = OrderedDict()
        self._writer = ThreadPoolExecutor(max_workers=2)    # PNG encoding releases the GIL
        self._pending: list = []

    def _cached(self, key: tuple, load: Callable[[], np.ndarray | None]) -> np.ndarray | None:
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        value = load()
        self._remember(key, value)
        return value

    def _remember(self, key: tuple, value: np.ndarray | None) -> None:
        self._cache[key] = value
        self._cache.move_to_end(key)
        while len(self._cache) * 4 * TILE * TILE > self.budget:
            self._cache.popitem(last=False)

    def rgba(self, z: int, x: int, y: int) -> np.ndarray | None:
        """(4, 256, 256) RGBA, or None where there is no tile."""
        return self._cached(("rgba", z, x, y), lambda: decode(tile_path(self.folder, z, x, y, self.ext)))

    def top(self, x: int, y: int) -> tuple[np.ndarray, frozenset[str]]:
        """A top-zoom tile's (256, 256) float32 score (inf where nothing is mapped) and the
        photos already blended into it."""
        def load():
            path = self.scores / str(x) / f"{y}.npz"
            if not path.is_file():
                return np.full((TILE, TILE), np.inf, np.float32), frozenset()
            with np.load(path) as saved:
                return saved["score"].astype(np.float32), frozenset(saved["photos"].tolist())
        return self._cached(("top", x, y), load)

    def put(self, tile: morecantile.Tile, rgba: np.ndarray,
            top: tuple[np.ndarray, frozenset[str]] | None = None) -> None:
        """Keep a tile (and a top-zoom tile's score and photos) and start writing it;
        :meth:`flush` waits."""
        self._remember(("rgba", tile.z, tile.x, tile.y), rgba)
        if top is not None:
            self._remember(("top", tile.x, tile.y), top)
        self._pending.append(self._writer.submit(self._write, tile, rgba, top))

    def _write(self, tile: morecantile.Tile, rgba: np.ndarray, top: tuple | None) -> None:
        write_tile(self.folder, tile, rgba, self.ext, level=1)
        if top is not None:                     # after the tile: a photo listed is in the tile
            with atomic_path(self.scores / str(tile.x) / f"{tile.y}.npz") as tmp, open(tmp, "wb") as fh:
                np.savez(fh, score=top[0].astype(np.float16), photos=np.array(sorted(top[1]), dtype=str))

    def flush(self) -> None:
        """Return when every tile put so far is on disk (raising the first write error)."""
        pending, self._pending = self._pending, []
        for future in pending:
            future.result()

    def close(self) -> None:
        self._writer.shutdown()


def tile_affine(tile: morecantile.Tile, to_site: Transformer) -> np.ndarray:
    """``(e0, ec, er, n0, nc, nr)``: site-CRS position of the tile's pixel centre (row r, col c)
    as ``e0 + c·ec + r·er``, ``n0 + c·nc + r·nr`` (exact at three corners; the projection's
    curvature across one tile is far below a millimetre at the zooms of drone maps)."""
    b = WEB_MERCATOR.xy_bounds(tile)
    px = (b.right - b.left) / TILE
    far = TILE - 1
    x = b.left + px * np.array([0.5, far + 0.5, 0.5])
    y = b.top - px * np.array([0.5, 0.5, far + 0.5])
    e, n = to_site.transform(x, y)
    return np.array([e[0], (e[1] - e[0]) / far, (e[2] - e[0]) / far, n[0], (n[1] - n[0]) / far, (n[2] - n[0]) / far])


@njit(cache=True)
def blend(rgba: np.ndarray, score: np.ndarray, new_rgb: np.ndarray, new_score: np.ndarray,
          feather_tan: float) -> int:
    """Add a photo's pixels ``new_rgb`` (256, 256, 3) with scores ``new_score`` (inf where the
    photo does not see) to a tile ``rgba`` (4, 256, 256) and its ``score`` (256, 256), in place:
    the lower score wins, mixed evenly where the two are equal and fading to the winner over
    ``feather_tan`` (the two-photo case of the batch quick-mode mosaic's feathering). Returns
    how many pixels changed."""
    rows, cols = score.shape
    changed = 0
    for r in range(rows):
        for c in range(cols):
            s_new = new_score[r, c]
            if not np.isfinite(s_new):
                continue
            s_old = score[r, c]
            w = 1.0 if not np.isfinite(s_old) else min(max(0.5 + (s_old - s_new) / (2 * feather_tan), 0.0), 1.0)
            if w <= 0.0:
                continue
            for b in range(3):
                new = np.float32(new_rgb[r, c, b])
                old = np.float32(rgba[b, r, c]) if rgba[3, r, c] else new
                rgba[b, r, c] = np.uint8(old + (new - old) * w + 0.5)
            rgba[3, r, c] = 255
            score[r, c] = min(s_old, s_new)
            changed += 1
    return changed
