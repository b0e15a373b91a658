"""An offline web viewer for the XYZ tile layers of an output folder.

:func:`write_viewer` writes, beside the tile folders (``OUT/ortho/{z}/{x}/{y}.png``, …)::

    OUT/index.html     the page: open it from the file system or serve OUT over HTTP
    OUT/layers.js      the configuration, a script: aeromapLayers({"version": …, "live": …, "layers": […]});
    OUT/viewer/        viewer.js, viewer.css and Leaflet 1.9.4 (vendored: no CDN, no network)

The configuration is a script rather than JSON because browsers block ``fetch`` on ``file://``.
With ``live=True`` the page loads ``layers.js`` again every 2 s; call :func:`write_layers` with a
higher ``version`` after tiles changed and the page fetches the visible tiles again (the version
goes into the tile URLs) and adds layers that appeared, without a reload.
"""

from __future__ import annotations

import html
import json
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

from aeromap.errors import InputError
from aeromap.files import write_text

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

#: The folder of the viewer's static files in the output folder (``aeromap/web/static/`` in the package).
STATIC_DIR = "viewer"
#: Tile file extensions the viewer accepts.
TILE_EXTENSIONS = ("png", "webp", "jpg")
#: Web-mercator latitude limit (degrees).
MAX_LATITUDE = 85.0511287798

_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")

_INDEX_HTML = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title}</title>
<link rel="stylesheet" href="viewer/leaflet/leaflet.css">
<link rel="stylesheet" href="viewer/viewer.css">
</head>
<body>
<div id="map"></div>
<script src="viewer/leaflet/leaflet.js"></script>
<script src="viewer/viewer.js"></script>
<script id="aeromap-layers" src="layers.js"></script>
</body>
</html>
"""


@dataclass(frozen=True)
class Layer:
    """One tile layer of the viewer: the tiles are ``OUT/{id}/{z}/{x}/{y}.{ext}``."""

    id: str  #: folder name under OUT: "ortho", "hillshade", "change", …
    name: str  #: label in the layer switcher: "Orthophoto", "Hillshade (DTM)", "Changes"
    minzoom: int
    maxzoom: int
    bounds: tuple[float, float, float, float]  #: lon/lat west, south, east, north
    overlay: bool = False  #: False: a base layer (radio button); True: an overlay (checkbox)
    ext: str = "png"  #: tile file extension ("png" or "webp")

    def __post_init__(self) -> None:
        """Check the fields; raise :class:`InputError` naming the wrong one."""
        if not _ID.match(self.id) or self.id == STATIC_DIR:
            raise InputError(f"layer id {self.id!r}: expected a folder name other than {STATIC_DIR!r}")
        if self.ext not in TILE_EXTENSIONS:
            raise InputError(f"layer {self.id!r}: tile extension {self.ext!r} is not one of "
                             f"{TILE_EXTENSIONS}")
        if not 0 <= self.minzoom <= self.maxzoom <= 30:
            raise InputError(f"layer {self.id!r}: zooms {self.minzoom}–{self.maxzoom} are not 0 ≤ min ≤ max ≤ 30")
        if len(self.bounds) != 4:
            raise InputError(f"layer {self.id!r}: bounds must be (west, south, east, north)")
        west, south, east, north = self.bounds
        if not (-180 <= west < east <= 180 and -MAX_LATITUDE <= south < north <= MAX_LATITUDE):
            raise InputError(f"layer {self.id!r}: bounds {self.bounds} are not lon/lat west < east, south < north")

    @property
    def url(self) -> str:
        """The tile URL template relative to OUT: ``"ortho/{z}/{x}/{y}.png"``."""
        return f"{self.id}/{{z}}/{{x}}/{{y}}.{self.ext}"

    def config(self) -> dict:
        """The layer's entry in ``layers.js``."""
        return {"id": self.id, "name": self.name, "url": self.url, "minzoom": self.minzoom,
                "maxzoom": self.maxzoom, "bounds": [float(v) for v in self.bounds], "overlay": self.overlay}

    @classmethod
    def from_tilejson(cls, path: Path, name: str, overlay: bool = False, ext: str = "png") -> Layer:
        """The layer described by a TileJSON file ``OUT/{id}/tilejson.json`` (its folder is the id)."""
        meta = json.loads(Path(path).read_text())
        return cls(id=Path(path).parent.name, name=name, minzoom=int(meta["minzoom"]),
                   maxzoom=int(meta["maxzoom"]), bounds=tuple(float(v) for v in meta["bounds"]),
                   overlay=overlay, ext=ext)


def layers_script(layers: list[Layer], live: bool = False, version: int = 0) -> str:
    """The text of ``layers.js``: ``aeromapLayers({...});``."""
    ids = [layer.id for layer in layers]
    if len(set(ids)) != len(ids):
        raise InputError(f"layer ids must be unique: {ids}")
    head = json.dumps({"version": int(version), "live": bool(live)})[:-1]
    entries = ",\n".join("  " + json.dumps(layer.config()) for layer in layers)
    body = f'{head}, "layers": [\n{entries}\n]}}' if layers else f'{head}, "layers": []}}'
    return f"// aeromap viewer configuration, written by aeromap.web.viewer.write_layers\naeromapLayers({body});\n"


def write_layers(out: Path, layers: list[Layer], live: bool = False, version: int = 0) -> None:
    """(Re)write only ``OUT/layers.js``, atomically (a temporary file, then a rename)."""
    write_text(Path(out) / "layers.js", layers_script(layers, live=live, version=version))


def write_viewer(out: Path, layers: list[Layer], title: str = "aeromap", live: bool = False,
                 version: int = 0) -> Path:
    """Write ``OUT/index.html``, ``OUT/layers.js`` and copy the static files into ``OUT/viewer/``.

    Returns the path of ``index.html``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _copy_tree(resources.files("aeromap.web").joinpath("static"), out / STATIC_DIR)
    write_layers(out, layers, live=live, version=version)
    index = out / "index.html"
    index.write_text(_INDEX_HTML.format(title=html.escape(title)), encoding="utf-8")
    return index


def _copy_tree(source: Traversable, dest: Path) -> None:
    """Copy the files of a package-data folder (works from a wheel or zip too)."""
    dest.mkdir(parents=True, exist_ok=True)
    for item in source.iterdir():
        if item.name.startswith((".", "__")):
            continue
        if item.is_dir():
            _copy_tree(item, dest / item.name)
        elif item.is_file():
            (dest / item.name).write_bytes(item.read_bytes())
