"""A task's map in the browser: the offline viewer of :mod:`aeromap.web.viewer` written into the
task's ``web/`` folder, its tiles rendered by the node when the viewer asks for them (as WebODM's
tiler does) and kept, so a task need not render a whole pyramid nobody may look at."""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from pathlib import Path

import morecantile

from aeromap.files import write_text
from aeromap.web.publish import write_change_overlay, write_hillshade
from aeromap.web.tiles import TileRenderer, encode, tile_path, tileset_of, write_tile
from aeromap.web.viewer import Layer, write_viewer

#: The file in ``web/`` naming each layer's source raster.
SOURCES = "sources.json"


def write_task_viewer(web: Path, ortho: Path, title: str, dtm: Path | None = None, change: Path | None = None) -> None:
    """``web/index.html`` with the orthophoto, a hillshade of ``dtm`` and the ``change`` overlay as
    layers, and ``web/sources.json`` saying which raster each layer's tiles come from."""
    sources = {"ortho": ("Orthophoto", Path(ortho), False)}
    if dtm is not None:
        sources["hillshade"] = ("Hillshade (DTM)", write_hillshade(dtm, web / "sources" / "hillshade.tif"), False)
    if change is not None:
        sources["change"] = ("Changes", write_change_overlay(change, web / "sources" / "change.tif"), True)
    layers = []
    for layer_id, (name, path, overlay) in sources.items():
        tiles = tileset_of(path)
        layers.append(Layer(layer_id, name, tiles.minzoom, tiles.maxzoom, tiles.bounds, overlay))
    write_text(web / SOURCES, json.dumps({k: str(path) for k, (_, path, _) in sources.items()}))
    write_viewer(web, layers, title=title)


class TileCache:
    """Tiles of the tasks' layers, rendered on request and written beside the viewer; the most
    recently used renderers (open rasters) kept, one lock each (a renderer is not thread-safe)."""

    def __init__(self, keep: int = 16):
        self.keep = keep
        self._renderers: OrderedDict[str, tuple[TileRenderer, threading.Lock]] = OrderedDict()
        self._lock = threading.Lock()

    def tile(self, web: Path, layer: str, z: int, x: int, y: int) -> bytes | None:
        """The PNG of tile ``z/x/y`` of ``layer``, or None where the layer has no data."""
        path = tile_path(web / layer, z, x, y)
        if path.is_file():
            return path.read_bytes()
        try:
            source = json.loads((web / SOURCES).read_text())[layer]
        except (OSError, ValueError, KeyError):
            return None
        if not 0 <= z <= 30 or not (0 <= x < 2**z and 0 <= y < 2**z):
            return None
        renderer, lock = self._renderer(source)
        tile = morecantile.Tile(x, y, z)
        with lock:
            rgba = renderer.render(tile)
        if not rgba[3].any():
            return None
        write_tile(web / layer, tile, rgba)
        return encode(rgba)

    def _renderer(self, source: str) -> tuple[TileRenderer, threading.Lock]:
        with self._lock:
            if source not in self._renderers:
                self._renderers[source] = (TileRenderer(source), threading.Lock())
                while len(self._renderers) > self.keep:
                    self._renderers.popitem(last=False)
            self._renderers.move_to_end(source)
            return self._renderers[source]
