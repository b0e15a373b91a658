"""``aeromap live``: the map grows photo by photo while the drone is still flying.

A folder is watched (polled, so SD cards and network shares work too). A photo counts as landed
once its size and modification time stay the same between two polls. Each landed photo is placed
with its GPS/IMU tags (quick mode) over a DEM or the level plane at the take-off height, and
projected straight into the web-map tiles of the highest zoom it touches: every tile pixel is
traced through the terrain into the photo (:func:`aeromap.frame.project_pixels`) and blended
with what the tile already holds, the nearer-to-nadir photo winning, feathered across seams as in
the batch quick-mode mosaic. The parents of the touched tiles are then merged from their four
children up the pyramid, and ``layers.js`` gets a new version so that an open viewer fetches the
visible tiles again without a reload.

Everything needed to go on is on disk: the tiles; for each top-zoom tile, its per-pixel score
(tan of the off-nadir angle it was taken at) and the photos blended into it (``live/scores``);
and ``live/state.json`` (the site, the photos done and rejected). Restarting on the same output
folder continues where it stopped: a photo cut short by a stop is done again, skipping the tiles
that already hold it.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import morecantile
import numba
import numpy as np
from pyproj import CRS, Transformer
from rasterio.warp import transform_bounds

from aeromap.align import SlidingWindow
from aeromap.errors import IncompletePhotoError, InputError, PhotoError
from aeromap.files import atomic_path
from aeromap.frame import Frame, PhotoCache, footprint, gsd, project_pixels, reduction_for
from aeromap.geodesy import crs_name, site_crs
from aeromap.photos import PHOTO_EXTENSIONS, Photo, read_photo
from aeromap.poses import frames_from_tags, takeoff_height
from aeromap.rasters import Grid, check_raster
from aeromap.terrain import Terrain
from aeromap.web.tiles import TILE, WEB_MERCATOR, parent_from_children, tile_res, tiles_to_cog, zoom_for
from aeromap.web.tilestore import LAYER, TileStore, blend, tile_affine
from aeromap.web.viewer import Layer, write_layers, write_viewer

log = logging.getLogger(__name__)

#: Levels of the pyramid below the top zoom (7: a tile of the lowest covers 128 × 128 top tiles).
PYRAMID_LEVELS = 7
#: Exact projections every this many tile pixels, bilinear in between (as the batch mosaic).
LATTICE_STEP = 8
#: A truncated photo written to less than this many seconds ago may still be being written.
WRITE_PAUSE_S = 5.0
#: Highest top zoom (the viewer's).
MAX_ZOOM = 30


@dataclass(frozen=True, kw_only=True)
class LiveConfig:
    """Options of ``aeromap live``."""

    dem: Path | None = None             # terrain heights (any CRS); default: a level plane
    ground_height: float | None = None  # that plane's height, for photos without relative altitude
    zoom: int | None = None             # top zoom; default: the one nearest the first photo's GSD
    feather_px: float = 12.0            # width of the blend across seams, tile pixels
    poll_s: float = 0.2                 # how often the folder is looked at
    ext: str = "png"
    cache_mb: float = 400.0             # decoded tiles kept in memory
    refine: bool = False                # shift each photo onto its neighbours (aeromap.align)

    def check(self) -> None:
        """Fail before any photo if the DEM is missing or an option is out of range."""
        if self.dem is not None:           # else each photo would be refused, one by one
            check_raster(self.dem, "DEM")
        if self.zoom is not None and not 0 <= self.zoom <= MAX_ZOOM:
            raise InputError(f"--zoom {self.zoom}: should be a web-map zoom from 0 to {MAX_ZOOM}")


@dataclass
class Site:
    """What the first photo fixes for the whole flight."""

    crs: str
    takeoff: float | None          # take-off height: camera heights are it + relative altitude
    plane_height: float | None     # the level ground's height (without a DEM)
    zoom: int

    @property
    def minzoom(self) -> int:
        return max(0, self.zoom - PYRAMID_LEVELS)


@dataclass
class State:
    """``live/state.json``: the site and the photos done (with their file's size and time, and their
    latitude and longitude for the orthophoto's UTM zone)."""

    site: Site | None = None
    done: dict[str, dict] = field(default_factory=dict)
    rejected: dict[str, dict] = field(default_factory=dict)
    bounds: list[float] | None = None         # lon/lat of everything mapped so far
    version: int = 0

    @classmethod
    def load(cls, path: Path) -> State:
        if not path.is_file():
            return cls()
        data = json.loads(path.read_text())
        site = Site(**data["site"]) if data.get("site") else None
        return cls(site, data["done"], data["rejected"], data.get("bounds"), data.get("version", 0))

    def save(self, path: Path) -> None:
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps({**asdict(self), "site": asdict(self.site) if self.site else None}, indent=1))

    def knows(self, path: Path, stamp: tuple[int, int]) -> bool:
        """Whether this very file (same size and modification time) was done or rejected."""
        entry = self.done.get(path.name) or self.rejected.get(path.name)
        return entry is not None and tuple(entry["stamp"]) == stamp


class LiveMap:
    """A live map in the folder ``out``: add photos one at a time (or :meth:`watch` a folder)."""

    def __init__(self, out, config: LiveConfig = LiveConfig()):
        config.check()
        self.out = Path(out)
        self.config = config
        self.state_path = self.out / "live" / "state.json"
        self.state = State.load(self.state_path)
        self.store = TileStore(self.out, config.ext, config.cache_mb)
        self._photos: list[Photo] = []          # the last photos, for the direction of travel
        self._terrain: Terrain | None = None
        self._cache = PhotoCache(budget_mb=0)
        self._window = SlidingWindow()             # after a restart it starts empty

    # ---------------------------------------------------------------------------- one photo

    def add(self, path: Path) -> dict:
        """Map one photo; returns what happened (``tiles``, ``seconds``, or ``rejected`` with the
        reason). A photo that cannot be used is recorded and skipped, never fatal."""
        start = time.perf_counter()
        stamp = _stamp(path)
        try:
            photo = read_photo(path)
            frame = self._frame(photo)
            image = self._cache.get(frame)
            if image is None:
                raise PhotoError(f"{path.name}: {self._cache.failed.pop(frame.name)}")
            aligned = {}
            if self.config.refine:
                frame, aligned = self._refine(frame, image)
            touched = self._render(frame, image)
        except IncompletePhotoError as exc:
            if time.time() - stamp[1] / 1e9 < WRITE_PAUSE_S:     # paused mid-write: try again later
                return {"image": path.name, "pending": str(exc)}
            return self._reject(path, stamp, exc)
        except (PhotoError, InputError) as exc:
            return self._reject(path, stamp, exc)
        parents = self._refresh_parents(touched)
        self.store.flush()
        self.state.done[path.name] = {"stamp": stamp, "tiles": len(touched), "at": time.time(),
                                      "lat": photo.lat, "lon": photo.lon, **aligned}
        self.state.version += 1
        self._publish()
        self.state.save(self.state_path)
        return {"image": path.name, "tiles": len(touched), "parents": parents, **aligned,
                "seconds": round(time.perf_counter() - start, 3)}

    def _refine(self, frame: Frame, image: np.ndarray) -> tuple[Frame, dict]:
        """The frame shifted onto the photos mapped just before it (see :mod:`aeromap.align`)."""
        terrain = self.terrain(self.state.site.crs, frame, self.state.site.plane_height)
        return self._window.align(frame, image, terrain, gsd(frame, terrain))

    def _reject(self, path: Path, stamp: tuple[int, int], exc: Exception) -> dict:
        """Record a photo that cannot be used (it is tried again only if the file changes)."""
        self.state.rejected[path.name] = {"stamp": stamp, "reason": str(exc)}
        self.state.save(self.state_path)
        log.warning("%s", exc)
        return {"image": path.name, "rejected": str(exc)}

    def _frame(self, photo: Photo) -> Frame:
        """The photo placed by its tags; the first photo fixes the site."""
        if not photo.has_gps:
            raise PhotoError(f"{photo.name}: no GPS position")
        if self.state.site is None:
            self.state.site = self._site(photo)
        site = self.state.site
        recent = [p for p in self._photos[-1:] if p.name != photo.name] + [photo]
        rejected: list = []
        frames = frames_from_tags(recent, CRS.from_user_input(site.crs), site.takeoff, rejected)
        if rejected:
            raise PhotoError(rejected[0].reason)
        self._photos = recent
        return frames[-1]

    def _site(self, photo: Photo) -> Site:
        crs = site_crs([photo.lat], [photo.lon])
        takeoff = takeoff_height([photo])
        plane = self.config.ground_height if self.config.ground_height is not None else takeoff
        if plane is None and self.config.dem is None:
            raise InputError(f"{photo.name}: no relative altitude, so the ground height is unknown: "
                             "give --dem FILE or --ground-height METRES")
        epsg = crs_name(crs)
        frame = frames_from_tags([photo], crs, takeoff, [])[0]
        terrain = self.terrain(epsg, frame, plane)
        photo_gsd = gsd(frame, terrain)
        if photo_gsd <= 0:
            raise InputError(f"{photo.name}: the camera is not above the ground ({terrain.ground_height:.1f} m)")
        zoom = self.config.zoom if self.config.zoom is not None else zoom_for(photo_gsd, photo.lat)
        return Site(epsg, takeoff, plane, zoom)

    def terrain(self, crs: str, frame: Frame, plane: float | None) -> Terrain:
        """The DEM in the site CRS, or the level plane at ``plane`` (read or made once)."""
        if self._terrain is None:
            self._terrain = (Terrain.from_dem(self.config.dem, crs) if self.config.dem is not None
                             else Terrain.level(crs, plane, tuple(frame.pose.C[:2])))
        return self._terrain

    def _render(self, frame: Frame, image: np.ndarray) -> list[morecantile.Tile]:
        """Blend the photo into the top-zoom tiles it sees; returns the tiles that changed."""
        site = self.state.site
        terrain = self.terrain(site.crs, frame, site.plane_height)
        box = footprint(frame, *terrain.z_range)
        lon_lat = transform_bounds(site.crs, "EPSG:4326", *box, densify_pts=5)
        to_site = Transformer.from_crs("EPSG:3857", site.crs, always_xy=True)
        lat = (lon_lat[1] + lon_lat[3]) / 2
        res = tile_res(site.zoom, lat)
        reduction = reduction_for(res, gsd(frame, terrain))
        if reduction > 1:
            image = cv2.resize(image, None, fx=1 / reduction, fy=1 / reduction, interpolation=cv2.INTER_AREA)
        camera = frame.camera.scaled(image.shape[1] / frame.camera.width)
        feather_tan = 2 * self.config.feather_px * res / max(frame.pose.C[2] - terrain.z_range[0], 1.0)
        touched = []
        with _one_numba_thread():       # tiles are small; the cores go to the PNG encoders
            for tile in WEB_MERCATOR.tiles(*lon_lat, zooms=[site.zoom]):
                if self._blend_tile(tile, frame, image, camera, terrain, to_site, feather_tan):
                    touched.append(tile)
        self._grow(lon_lat)
        return touched

    def _blend_tile(self, tile: morecantile.Tile, frame: Frame, image: np.ndarray, camera, terrain: Terrain,
                    to_site: Transformer, feather_tan: float) -> bool:
        """Blend the photo into one top-zoom tile; whether the photo is (now) in it."""
        map_x, map_y, score = project_pixels(frame, tile_affine(tile, to_site), (TILE, TILE), terrain,
                                             camera, LATTICE_STEP)
        if not np.isfinite(score).any():
            return False
        old_score, applied = self.store.top(tile.x, tile.y)
        if frame.name in applied:           # done before a stop cut the photo short
            return True
        sampled = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        old = self.store.rgba(tile.z, tile.x, tile.y)
        rgba = np.zeros((4, TILE, TILE), np.uint8) if old is None else old.copy()
        merged = old_score.copy()
        if not blend(rgba, merged, sampled, score, feather_tan):
            return False
        merged = merged.astype(np.float16).astype(np.float32)     # as stored, for resumes
        self.store.put(tile, rgba, (merged, applied | {frame.name}))
        return True

    def _refresh_parents(self, touched: list[morecantile.Tile]) -> int:
        """Merge the parents of ``touched`` from their children, zoom by zoom down the pyramid."""
        level, count = {(t.x, t.y) for t in touched}, 0
        for z in range(self.state.site.zoom - 1, self.state.site.minzoom - 1, -1):
            level = {(x // 2, y // 2) for x, y in level}
            for x, y in level:
                children = [self.store.rgba(z + 1, 2 * x + dx, 2 * y + dy) for dy in (0, 1) for dx in (0, 1)]
                self.store.put(morecantile.Tile(x, y, z), parent_from_children(children))
            count += len(level)
        return count

    def _grow(self, lon_lat: tuple[float, float, float, float]) -> None:
        b = self.state.bounds
        self.state.bounds = list(lon_lat) if b is None else [min(b[0], lon_lat[0]), min(b[1], lon_lat[1]),
                                                             max(b[2], lon_lat[2]), max(b[3], lon_lat[3])]

    def layers(self) -> list[Layer]:
        site = self.state.site
        return [Layer(LAYER, "Orthophoto (live)", site.minzoom, site.zoom, tuple(self.state.bounds),
                      ext=self.config.ext)] if site and self.state.bounds else []

    def _publish(self) -> None:
        if not (self.out / "index.html").is_file():
            write_viewer(self.out, self.layers(), title="aeromap live", live=True, version=self.state.version)
        else:
            write_layers(self.out, self.layers(), live=True, version=self.state.version)

    # ------------------------------------------------------------------------------ watching

    def watch(self, folder, stop: threading.Event | None = None, idle_exit_s: float | None = None,
              on_photo: Callable[[dict], None] | None = None) -> None:
        """Map each photo landing in ``folder`` until ``stop`` is set (or, with ``idle_exit_s``,
        once nothing new has landed for that long)."""
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError(f"{folder}: not a folder")
        if idle_exit_s is not None and not idle_exit_s >= 0:
            raise InputError(f"--idle-exit {idle_exit_s}: should be a number of seconds ≥ 0")
        stop = stop or threading.Event()
        idle_since = time.monotonic()
        for path in _landed(folder, self.state, self.config.poll_s, stop):
            if path is None:                     # a poll found nothing new
                if idle_exit_s is not None and time.monotonic() - idle_since > idle_exit_s:
                    return
                continue
            result = self.add(path)
            if "pending" in result:              # still being written: seen again next poll
                continue
            idle_since = time.monotonic()
            if on_photo:
                on_photo(result)

    def export(self, path) -> Path:
        """The top zoom's tiles warped window by window into one RGBA COG on :meth:`export_grid`
        (e.g. ``orthophoto.tif``), in the site's UTM CRS like ``aeromap map``'s orthophoto (the
        tiles themselves stay web mercator)."""
        return tiles_to_cog(self.out / LAYER, self.state.site.zoom, self.export_grid(), path, self.config.ext)

    def export_grid(self) -> Grid:
        """The exported orthophoto's grid: in the UTM zone of the mapped photos' mean position
        (:func:`aeromap.geodesy.site_crs`, as ``aeromap map`` chooses it), covering everything
        mapped, its pixels the top-zoom tiles' ground size at the map's centre latitude (to 2
        significant digits, as ``aeromap map`` rounds the GSD)."""
        site = self.state.site
        placed = [(d["lat"], d["lon"]) for d in self.state.done.values() if "lat" in d]
        # a state written before the positions were kept: the zone of the first photo
        crs = crs_name(site_crs(*zip(*placed))) if placed else site.crs
        w, s, e, n = self.state.bounds
        res = float(f"{tile_res(site.zoom, (s + n) / 2):.2g}")
        return Grid.covering(crs, transform_bounds("EPSG:4326", crs, w, s, e, n, densify_pts=21), res)

    def close(self) -> None:
        self.store.close()


def _stamp(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_size, st.st_mtime_ns


def _landed(folder: Path, state: State, poll_s: float, stop: threading.Event) -> Iterator[Path | None]:
    """Photos in ``folder`` whose size and time did not change since the previous poll and that
    are not done yet, oldest first; None after a poll that found none."""
    last: dict[Path, tuple[int, int]] = {}
    while not stop.is_set():
        now: dict[Path, tuple[int, int]] = {}
        for path in folder.iterdir():
            if path.suffix.lower() in PHOTO_EXTENSIONS and not path.name.startswith("."):
                try:
                    now[path] = _stamp(path)
                except FileNotFoundError:      # moved away meanwhile
                    continue
        ready = sorted((p for p, s in now.items() if last.get(p) == s and s[0] > 0 and not state.knows(p, s)),
                       key=lambda p: (now[p][1], p.name))
        last = now
        for path in ready:
            if stop.is_set():
                return
            yield path
        if not ready:
            yield None
        stop.wait(poll_s)


@contextmanager
def _one_numba_thread() -> Iterator[None]:
    previous = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(previous)


@contextmanager
def stop_on_interrupt() -> Iterator[threading.Event]:
    """An event set by the first Ctrl-C (the photo being mapped is finished first); a second
    Ctrl-C interrupts at once."""
    stop = threading.Event()

    def handler(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)
