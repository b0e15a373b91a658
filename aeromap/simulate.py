"""Synthetic surveys with exact ground truth: the embedded demo and the tests' oracle.

A scene is a procedural texture (fields, roads, roofs, trees: the true orthophoto) over a DSM of
smooth terrain plus buildings and trees. A lawnmower flight of photos is ray-cast into the height
field with lens distortion, exposure, vignetting and noise; the photos carry EXIF GPS and DJI XMP
tags with realistic noise. Everything is deterministic for a seed.

The scene's objects (roads, buildings, trees, field cells, parked cars) are a :class:`Layout` drawn
from the seed; the texture and the DSM are drawn from the layout, each object with noise of its own,
so that editing the layout (:mod:`aeromap.epochs`) changes the rasters only at the objects edited.
Under a sun (``SurveySpec.sun``) the DSM's shadows darken the texture.

Written to ``OUT``: ``images/SIM_0001.JPG …`` and ``truth/{poses.json, dsm.tif, dtm.tif, ortho.tif,
tags.json, survey.json}`` (``tags.json``: the noise-free and the tagged attitude per photo); under a
sun also ``truth/albedo.tif`` (the unshaded ortho) and ``truth/shadow.tif`` (uint8, 1 in shadow).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timedelta
from pathlib import Path

import cv2
import numpy as np
from numba import njit, prange
from PIL import Image

from aeromap.camera import Camera, Pose, save_cameras
from aeromap.errors import InputError
from aeromap.geodesy import crs_name, grid_convergence, lla_to_world, utm_crs, world_to_lla, ypr_to_R_wc
from aeromap.rasters import Grid, write_heights, write_mask, write_rgb
from aeromap.shadows import shadow_heights

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class SurveySpec:
    """What to simulate. Distances in metres, angles in degrees, image sizes in pixels."""

    seed: int = 0
    lat: float = 47.0                  # scene centre (east of the UTM central meridian: γ ≈ −0.66°)
    lon: float = 9.9
    ground: float = 420.0              # mean terrain height, as GPS altitudes report it
    relief: float = 3.0                # amplitude of the smooth terrain
    altitude: float = 60.0             # flight height above the take-off point
    lines: int = 3                     # flight lines (south → north, north → south, …)
    photos_per_line: int = 10
    front_overlap: float = 0.75
    side_overlap: float = 0.6
    image_width: int = 1600
    image_height: int = 1200
    focal_35mm: int = 27               # 35 mm equivalent focal length → fx = 27 / 36 × width
    k1: float = -0.02                  # true lens distortion (not in the tags)
    k2: float = 0.005
    p1: float = 0.0003
    p2: float = -0.0002
    buildings: int = 14
    building_height: tuple[float, float] = (4.0, 10.0)
    trees: int = 60
    texture_res: float = 0.04          # true orthophoto resolution
    dsm_res: float = 0.25
    gps_sigma: float = 1.5             # tag noise: horizontal and vertical GPS error
    gps_sigma_v: float | None = None   # vertical GPS error if not gps_sigma
    gps_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)   # a constant error of every tag (E, N, up)
    gps_tags: bool = True              # False: photos without GPS and XMP (a kite's, a balloon's)
    gcps: int = 0                      # ground control targets painted and clicked: gcp_list.txt
    click_sigma: float = 0.7           # their click noise, pixels
    baro_sigma: float = 0.3            # tag noise: relative (barometric) altitude
    angle_sigma: float = 1.5           # tag noise: gimbal yaw, pitch, roll
    noise_dn: float = 2.0              # image noise, digital numbers
    margin: float = 12.0               # scene beyond the footprints
    sun: tuple[float, float] | None = None   # sun azimuth (from north, clockwise) and elevation: shadows
    vehicles: int = 0                  # cars parked along the roads

    def __post_init__(self) -> None:
        """Refuse what cannot be simulated: :class:`InputError` naming the field and its value."""
        for name, least in (("seed", 0), ("lines", 1), ("photos_per_line", 1), ("buildings", 0), ("trees", 0),
                            ("vehicles", 0)):
            if getattr(self, name) < least:
                raise InputError(f"{name}={getattr(self, name)}: should be at least {least}")
        for name in ("altitude", "focal_35mm", "texture_res", "dsm_res"):
            if not 0 < getattr(self, name) < math.inf:
                raise InputError(f"{name}={getattr(self, name)}: should be a positive number")
        for name in ("front_overlap", "side_overlap"):
            if not 0 <= getattr(self, name) < 1:
                raise InputError(f"{name}={getattr(self, name)}: should be in [0, 1)")
        low, high = self.building_height
        if not 0 <= low <= high < self.altitude:
            raise InputError(f"building_height={tuple(self.building_height)}: should be MIN MAX with "
                             f"0 ≤ MIN ≤ MAX < the altitude ({self.altitude:g} m)")
        if self.sun is not None and not (len(self.sun) == 2 and 0 < self.sun[1] <= 90):
            raise InputError(f"sun={tuple(self.sun)}: should be AZIMUTH ELEVATION (degrees) with "
                             "0 < ELEVATION ≤ 90")

    @property
    def camera(self) -> Camera:
        """The true camera (with distortion)."""
        w, h = self.image_width, self.image_height
        f = self.focal_35mm / 36.0 * max(w, h)
        return Camera(w, h, f, f, (w - 1) / 2, (h - 1) / 2, self.k1, self.k2, self.p1, self.p2)

    @property
    def footprint(self) -> tuple[float, float]:
        """Ground footprint (across track = image width, along track = image height) at altitude."""
        cam = self.camera
        return self.gsd * cam.width, self.gsd * cam.height

    @property
    def gsd(self) -> float:
        """At the take-off plane."""
        return self.camera.gsd(self.altitude)


#: DSM cells per block of the ray-caster's max-height grid.
COARSE_BLOCK = 8
#: Largest true orthophoto (texture pixels) a simulation draws: ≈ 3.6 GB of RGB.
MAX_SCENE_PIXELS = 1_200_000_000


@dataclass(frozen=True)
class Scene:
    """Truth rasters: ``texture`` (rows, cols, 3) uint8 on ``texture_grid``; heights on ``dsm_grid``.

    Under a sun (:func:`light`), ``texture`` is the shaded ground, ``albedo`` (same shape) the
    unshaded one and ``shade`` (rows, cols) uint8 the shadows' depth, 0 (sunlit) … 255; else None.
    """

    texture: np.ndarray
    texture_grid: Grid
    dsm: np.ndarray
    dtm: np.ndarray
    dsm_grid: Grid
    albedo: np.ndarray | None = None
    shade: np.ndarray | None = None

    @property
    def coarse(self) -> np.ndarray:
        """:func:`max_heights` of the DSM, computed once."""
        if "_coarse" not in self.__dict__:
            object.__setattr__(self, "_coarse", max_heights(self.dsm, COARSE_BLOCK))
        return self.__dict__["_coarse"]


# ----------------------------------------------------------------------------------- scene


def _noise_knots(shape: tuple[int, int], cell: float, rng: np.random.Generator) -> np.ndarray:
    """The random knots, in [−1, 1], of value noise varying over ``cell`` pixels of a (rows, cols)
    raster (:func:`_noise_rows` draws it), float32."""
    small = (max(2, int(shape[0] / cell) + 2), max(2, int(shape[1] / cell) + 2))
    return rng.uniform(-1, 1, small).astype(np.float32)


def _noise_rows(knots: np.ndarray, shape: tuple[int, int], rows: slice) -> np.ndarray:
    """``rows`` of the (rows, cols) noise that ``knots`` span, float32: the knots stretched
    bicubically over the whole raster (as one resize would), so strips join seamlessly."""
    sy, sx = knots.shape[0] / shape[0], knots.shape[1] / shape[1]
    to_knots = np.float32([[sx, 0, 0.5 * sx - 0.5], [0, sy, (rows.start + 0.5) * sy - 0.5]])
    return cv2.warpAffine(knots, to_knots, (shape[1], rows.stop - rows.start),
                          flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)


def _terrain(e: np.ndarray, n: np.ndarray, spec: SurveySpec, rng: np.random.Generator) -> np.ndarray:
    """Smooth terrain heights at world ``e`` (cols,) × ``n`` (rows,): Gaussian hills plus a tilt."""
    ee, nn = np.meshgrid(e - e.mean(), n - n.mean())
    z = spec.ground + 0.004 * ee * rng.uniform(-1, 1) + 0.004 * nn * rng.uniform(-1, 1)
    for _ in range(6):
        ce, cn = rng.uniform(ee.min(), ee.max()), rng.uniform(nn.min(), nn.max())
        width = rng.uniform(30, 90)
        z = z + spec.relief * rng.uniform(-1, 1) * np.exp(-((ee - ce) ** 2 + (nn - cn) ** 2) / (2 * width**2))
    return z.astype(np.float32)


#: A road: its centre line through ``(e0, n0)`` at ``angle`` (radians from east, anticlockwise), ``width`` m.
Road = tuple[float, float, float, float]

#: Roof colours of the buildings; body colours of the parked cars (bright and dark).
ROOFS = [(150, 60, 50), (120, 120, 125), (90, 70, 60), (170, 90, 70), (70, 80, 95)]
CAR_COLOURS = [(200, 35, 30), (235, 235, 238), (35, 70, 165), (215, 190, 40), (200, 200, 205),
               (25, 25, 30), (60, 62, 68), (40, 48, 70), (85, 30, 35)]
#: A parked car: half length, half width, height (m).
CAR_SIZE = (2.25, 0.9, 1.5)
#: Field (Voronoi) cells of the texture, and the colours of their crops.
FIELD_CELLS = 40
FIELD_PALETTE = np.array([(95, 130, 60), (140, 150, 70), (180, 160, 90), (120, 100, 70), (80, 115, 55),
                          (160, 140, 100), (105, 140, 85)], np.float32)
#: Seed-sequence tags of the scene's own random streams (beside the layout's ``default_rng(seed)``).
LEAF_STREAM, VEHICLE_STREAM = 2, 3


@dataclass(frozen=True)
class _Box:
    """A building or a parked car: centre ``(e, n)``, half sizes along ``angle`` (radians from east)
    and across, flat top ``height`` m above the highest ground under it, its ``roof`` colour."""

    e: float
    n: float
    half_l: float
    half_w: float
    angle: float
    height: float
    roof: tuple[int, int, int]
    uid: int = 0

    def local(self, ee: np.ndarray, nn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(self.angle), np.sin(self.angle)
        de, dn = ee - self.e, nn - self.n
        return de * c + dn * s, -de * s + dn * c

    def inside(self, ee: np.ndarray, nn: np.ndarray) -> np.ndarray:
        u, v = self.local(ee, nn)
        return (np.abs(u) <= self.half_l) & (np.abs(v) <= self.half_w)

    @property
    def radius(self) -> float:
        """Of the circle around it."""
        return float(np.hypot(self.half_l, self.half_w))


@dataclass(frozen=True)
class Tree:
    """A tree: crown centre ``(e, n)``, crown ``radius`` and ``height`` (m); ``uid`` seeds its leaves."""

    e: float
    n: float
    radius: float
    height: float
    uid: int


@dataclass(frozen=True)
class Fields:
    """The Voronoi field cells: ``seeds`` (K, 2) E, N; per cell ``colour`` (K, 3), crop-row ``angle``
    (K,, radians) and ``period`` (K,, m), float32."""

    seeds: np.ndarray
    colour: np.ndarray
    angle: np.ndarray
    period: np.ndarray


@dataclass(frozen=True)
class Layout:
    """The objects of a site, in world metres of the grids' CRS, drawn from ``seed``; the texture and
    the DSM are drawn from it (:func:`make_scene`). Editing one object changes the rasters only at it.

    ``dtm`` (rows, cols) float32 on ``dsm_grid``; ``noise`` is the state of the scene generator after
    the layout's draws, the start of the texture's background noise (fields' grain, asphalt).
    """

    seed: int
    texture_grid: Grid
    dsm_grid: Grid
    dtm: np.ndarray
    roads: tuple[Road, ...]
    buildings: tuple[_Box, ...]
    trees: tuple[Tree, ...]
    fields: Fields
    vehicles: tuple[_Box, ...]
    noise: dict

    @property
    def inner(self) -> tuple[float, float, float, float]:
        """Where objects are placed: the texture's bounds 15 m in."""
        w, s, e, n = self.texture_grid.bounds
        return w + 15, s + 15, e - 15, n - 15


def _place_buildings(spec: SurveySpec, bounds, roads, rng) -> list[_Box]:
    w, s, e, n = bounds
    boxes: list[_Box] = []
    for _ in range(spec.buildings * 20):
        if len(boxes) == spec.buildings:
            break
        half_l, half_w = rng.uniform(5, 11), rng.uniform(4, 7)
        ce, cn = rng.uniform(w + 15, e - 15), rng.uniform(s + 15, n - 15)
        radius = np.hypot(half_l, half_w)
        if any(np.hypot(ce - b.e, cn - b.n) < radius + np.hypot(b.half_l, b.half_w) + 3 for b in boxes):
            continue
        if any(_line_distance(ce, cn, road) < radius + road[3] / 2 + 2 for road in roads):
            continue
        boxes.append(_Box(ce, cn, half_l, half_w, rng.uniform(0, np.pi), rng.uniform(*spec.building_height),
                          ROOFS[rng.integers(len(ROOFS))], uid=len(boxes)))
    return boxes


def place_vehicles(count: int, layout: Layout, rng: np.random.Generator, uids: list[int] | None = None,
                   colours: list[tuple[int, int, int] | None] | None = None,
                   avoid: tuple[_Box, ...] = ()) -> list[_Box]:
    """Up to ``count`` cars parked along the edges of the layout's roads (inside :attr:`Layout.inner`),
    clear of its vehicles, of ``avoid``, of each other and of the crossings; ``uids`` and ``colours``
    (per car; a None colour: drawn) are drawn when not given."""
    w, s, e, n = layout.inner
    reach = float(np.hypot(e - w, n - s))
    hl, hw, height = CAR_SIZE
    cars: list[_Box] = []
    for k in range(count):
        for _ in range(100):
            road = layout.roads[rng.integers(len(layout.roads))]
            along, side = rng.uniform(-reach, reach), rng.choice([-1.0, 1.0])
            offset = side * (road[3] / 2 - hw - 0.25)
            ce = road[0] + along * np.cos(road[2]) - offset * np.sin(road[2])
            cn = road[1] + along * np.sin(road[2]) + offset * np.cos(road[2])
            colour = CAR_COLOURS[rng.integers(len(CAR_COLOURS))]
            if colours and colours[k] is not None:
                colour = colours[k]
            car = _Box(float(ce), float(cn), hl, hw, float(road[2] + rng.choice([0.0, np.pi])), height,
                       tuple(int(c) for c in colour), uids[k] if uids else int(rng.integers(2**31)))
            if not (w < ce < e and s < cn < n):
                continue
            if any(np.hypot(ce - b.e, cn - b.n) < 2 * hl + 0.8 for b in (*layout.vehicles, *avoid, *cars)):
                continue
            if any(r is not road and _line_distance(ce, cn, r) < r[3] / 2 + hl + 1 for r in layout.roads):
                continue
            cars.append(car)
            break
    return cars


def _line_distance(e, n, road) -> np.ndarray:
    """Distance from points to a road's centre line ``(e0, n0, angle, width)``."""
    e0, n0, angle, _ = road
    return np.abs(-(e - e0) * np.sin(angle) + (n - n0) * np.cos(angle))


def draw_layout(spec: SurveySpec, bounds: tuple[float, float, float, float], crs) -> Layout:
    """The site's objects and terrain over ``bounds`` (w, s, e, n) in ``crs``, from ``spec.seed``."""
    rng = np.random.default_rng(spec.seed)
    tex_grid = Grid.covering(crs, bounds, spec.texture_res)
    dsm_grid = Grid.covering(crs, tex_grid.bounds, spec.dsm_res)
    te, tn = tex_grid.centres()
    de, dn = dsm_grid.centres()
    dtm = _terrain(de, dn, spec, rng)
    w, s, e, n = tex_grid.bounds
    roads = (
        (rng.uniform(w + 30, e - 30), (s + n) / 2, np.pi / 2 + rng.uniform(-0.3, 0.3), rng.uniform(5, 7)),
        ((w + e) / 2, rng.uniform(s + 30, n - 30), rng.uniform(-0.3, 0.3), rng.uniform(5, 7)),
    )
    boxes = _place_buildings(spec, tex_grid.bounds, roads, rng)
    trees = [Tree(rng.uniform(w, e), rng.uniform(s, n), rng.uniform(1.5, 3.5), rng.uniform(3, 8), k)
             for k in range(spec.trees)]
    seeds = np.column_stack([rng.uniform(te.min(), te.max(), FIELD_CELLS),
                             rng.uniform(tn.min(), tn.max(), FIELD_CELLS)])
    colour = FIELD_PALETTE[rng.integers(len(FIELD_PALETTE), size=FIELD_CELLS)]
    angle = rng.uniform(0, np.pi, FIELD_CELLS).astype(np.float32)
    period = rng.uniform(0.8, 3.0, FIELD_CELLS).astype(np.float32)
    layout = Layout(spec.seed, tex_grid, dsm_grid, dtm, roads, tuple(boxes), tuple(trees),
                    Fields(seeds, colour, angle, period), (), rng.bit_generator.state)
    if spec.vehicles:
        vehicle_rng = np.random.default_rng([spec.seed, VEHICLE_STREAM])
        layout = replace(layout, vehicles=tuple(place_vehicles(spec.vehicles, layout, vehicle_rng)))
    return layout


def make_scene(spec: SurveySpec, bounds: tuple[float, float, float, float], crs,
               layout: Layout | None = None) -> Scene:
    """Build the truth texture and heights over ``bounds`` (w, s, e, n) in ``crs``: from ``layout``
    if given (then ``bounds`` and ``crs`` are its own), else from :func:`draw_layout`; lit by
    ``spec.sun`` if set (:func:`light`)."""
    layout = layout or draw_layout(spec, bounds, crs)
    scene = Scene(_texture(layout), layout.texture_grid, _heights(layout), layout.dtm, layout.dsm_grid)
    return light(scene, spec.sun) if spec.sun else scene


def _heights(layout: Layout) -> np.ndarray:
    """The DSM (rows, cols) float32 on the layout's DSM grid: terrain, boxes (flat tops), tree domes."""
    de, dn = layout.dsm_grid.centres()
    dtm = layout.dtm
    dsm = dtm.copy()
    dee, dnn = np.meshgrid(de, dn)
    for box in (*layout.buildings, *layout.vehicles):
        inside = box.inside(dee, dnn)
        dsm[inside] = np.max(dtm[inside]) + box.height if inside.any() else 0
    for tree in layout.trees:
        d2 = ((dee - tree.e) ** 2 + (dnn - tree.n) ** 2) / tree.radius**2
        crown = np.where(d2 < 1, dtm + tree.height * np.sqrt(np.clip(1 - d2, 0, 1)), -np.inf)
        dsm = np.maximum(dsm, crown.astype(np.float32))
    return dsm


def _around(grid: Grid, e: float, n: float, radius: float) -> tuple[slice, slice]:
    """Row and column slices of ``grid`` covering a disc of ``radius`` around ``(e, n)``."""
    r0 = max(int((grid.top - n - radius) / grid.res), 0)
    c0 = max(int((e - radius - grid.left) / grid.res), 0)
    r1 = int((grid.top - n + radius) / grid.res) + 2
    c1 = int((e + radius - grid.left) / grid.res) + 2
    return slice(r0, r1), slice(c0, c1)


def _window_coords(grid: Grid, win: tuple[slice, slice]) -> tuple[np.ndarray, np.ndarray]:
    """World E and N (float32, the window's shape) of the pixel centres in ``win`` of ``grid``."""
    e, n = grid.centres()
    return np.meshgrid(e.astype(np.float32)[win[1]], n.astype(np.float32)[win[0]])


def box_footprint(grid: Grid, box: _Box) -> tuple[tuple[slice, slice], np.ndarray, np.ndarray, np.ndarray]:
    """The window of ``grid`` around ``box``, the box's local coordinates ``u`` (along), ``v``
    (across) there, and the pixels inside it, each of the window's shape."""
    win = _around(grid, box.e, box.n, box.radius)
    u, v = box.local(*_window_coords(grid, win))
    return win, u, v, (np.abs(u) <= box.half_l) & (np.abs(v) <= box.half_w)


def crown_footprint(grid: Grid, tree: Tree) -> tuple[tuple[slice, slice], np.ndarray, np.ndarray]:
    """The window of ``grid`` around ``tree``, the distance from its centre in crown radii there,
    and the pixels of its crown (``d < 1``)."""
    win = _around(grid, tree.e, tree.n, tree.radius)
    ee, nn = _window_coords(grid, win)
    d = np.hypot(ee - tree.e, nn - tree.n) / tree.radius
    return win, d, d < 1


def field_labels(layout: Layout) -> np.ndarray:
    """The field cell of every texture pixel, (rows, cols) uint8 (found on a grid 8 × coarser)."""
    grid = layout.texture_grid
    rows, cols = grid.shape
    e, n = grid.centres()
    step = 8
    seeds = layout.fields.seeds
    coarse_e, coarse_n = e.astype(np.float32)[::step], n.astype(np.float32)[::step]
    coarse = np.empty((len(coarse_n), len(coarse_e)), np.uint8)
    for r0 in range(0, len(coarse_n), STRIP_ROWS):       # nearest seed, a strip at a time
        ce, cn = np.meshgrid(coarse_e, coarse_n[r0:r0 + STRIP_ROWS])
        d2 = (ce[..., None] - seeds[:, 0]) ** 2 + (cn[..., None] - seeds[:, 1]) ** 2
        coarse[r0:r0 + STRIP_ROWS] = np.argmin(d2, axis=-1)
    return cv2.resize(coarse, (cols, rows), interpolation=cv2.INTER_NEAREST)


def road_mask(layout: Layout) -> np.ndarray:
    """The asphalt, (rows, cols) bool on the texture grid."""
    e, n = layout.texture_grid.centres()
    ee, nn = np.meshgrid(e.astype(np.float32), n.astype(np.float32))
    return np.any([_line_distance(ee, nn, road) < road[3] / 2 for road in layout.roads], axis=0)


#: Texture rows drawn at a time (bounds the memory of a large scene's drawing).
STRIP_ROWS = 256


def _texture(layout: Layout) -> np.ndarray:
    """The true orthophoto of ``layout``, (rows, cols, 3) uint8 on its texture grid, drawn strip
    by strip: fields, noise and roads, then the objects painted window by window."""
    grid = layout.texture_grid
    shape = grid.shape
    rng = np.random.default_rng()
    rng.bit_generator.state = layout.noise
    shading = [(_noise_knots(shape, cell, rng), amp) for cell, amp in [(2, 0.10), (12, 0.10), (60, 0.12), (400, 0.15)]]
    asphalt = [_noise_knots(shape, 3, rng) for _ in layout.roads]
    label = field_labels(layout)
    e, n = (c.astype(np.float32) for c in grid.centres())
    out = np.empty((*shape, 3), np.uint8)
    for r0 in range(0, shape[0], STRIP_ROWS):
        rows = slice(r0, min(r0 + STRIP_ROWS, shape[0]))
        ee, nn = np.meshgrid(e, n[rows])
        out[rows] = _ground_rows(layout, label[rows], ee, nn, shading, asphalt, shape, rows)
    for box in layout.buildings:          # the painters' colours stay within 0…255
        _paint_roof(out, grid, box)
    for car in layout.vehicles:
        _paint_car(out, grid, car)
    for tree in layout.trees:
        _paint_crown(out, grid, tree, layout.seed)
    return out


def _ground_rows(layout: Layout, label: np.ndarray, ee: np.ndarray, nn: np.ndarray, shading: list, asphalt: list,
                 shape: tuple[int, int], rows: slice) -> np.ndarray:
    """``rows`` of the ground without objects, (len(rows), cols, 3) uint8: field colours and crop
    rows by ``label``, the ``shading`` noise (knots, amplitude), the roads with their ``asphalt``
    noise knots; ``ee``, ``nn`` the pixels' world coordinates."""
    fields = layout.fields
    colour, angle, period = fields.colour[label], fields.angle[label], fields.period[label]
    rows_pattern = np.sin(np.float32(2 * np.pi) * (ee * np.cos(angle) + nn * np.sin(angle)) / period)
    img = colour * (1 + 0.12 * rows_pattern[..., None])
    for knots, amp in shading:
        img *= 1 + amp * _noise_rows(knots, shape, rows)[..., None]
    for road, knots in zip(layout.roads, asphalt):
        dist = _line_distance(ee, nn, road)
        along = (ee - road[0]) * np.cos(road[2]) + (nn - road[1]) * np.sin(road[2])
        paved = dist < road[3] / 2
        img[paved] = (75 + 10 * _noise_rows(knots, shape, rows))[paved, None]
        img[(dist < 0.08) & ((along % 6.0) < 3.0)] = 230
    return np.clip(img, 0, 255).astype(np.uint8)


def _paint_roof(img: np.ndarray, grid: Grid, box: _Box) -> None:
    """A gabled roof (two shades, tiles, a dark rim) into ``img`` (rows, cols, 3)."""
    win, u, v, inside = box_footprint(grid, box)
    shade = np.where(v > 0, 1.1, 0.85) * (1 + 0.05 * np.sin(2 * np.pi * u / 0.4))
    roof = np.array(box.roof, np.float32) * shade[..., None]
    edge = (box.half_l - np.abs(u) < 0.25) | (box.half_w - np.abs(v) < 0.25)
    roof[edge] *= 0.6
    img[win][inside] = roof[inside]


def _paint_car(img: np.ndarray, grid: Grid, car: _Box) -> None:
    """A car seen from above (body colour, dark windscreen and rear window, a darker rim)."""
    win, u, v, inside = box_footprint(grid, car)
    body = np.broadcast_to(np.array(car.roof, np.float32), (*u.shape, 3)).copy()
    glass = (np.abs(v) < car.half_w - 0.15) & (((u > 0.35) & (u < 1.05)) | ((u > -1.6) & (u < -1.15)))
    body[glass] = (35, 40, 48)
    body[(car.half_l - np.abs(u) < 0.08) | (car.half_w - np.abs(v) < 0.08)] *= 0.7
    img[win][inside] = body[inside]


def _paint_crown(img: np.ndarray, grid: Grid, tree: Tree, seed: int) -> None:
    """A tree crown with leaf noise of its own (from ``seed`` and the tree's uid)."""
    win, d, crown = crown_footprint(grid, tree)
    rng = np.random.default_rng([seed, LEAF_STREAM, tree.uid])
    leaf = 0.55 + 0.35 * np.sqrt(np.clip(1 - d, 0, 1)) + 0.15 * rng.uniform(-1, 1, d.shape)
    img[win][crown] = np.array([40, 85, 35], np.float32) * leaf[crown, None]


# ----------------------------------------------------------------------------------- sun

#: How a shadow tints the ground (R, G, B gains): darker, a little blue (the sky's light).
SHADOW_TINT = np.array([0.45, 0.5, 0.6], np.float32)
#: Height (m) over which a shadow's edge fades: a few cm on the ground.
SHADOW_SOFTNESS = 0.04


def _to_texture_grid(raster: np.ndarray, src: Grid, dst: Grid, rows: slice) -> np.ndarray:
    """``raster`` (on ``src``) sampled bilinearly at the pixel centres of ``rows`` of ``dst``, float32."""
    scale = dst.res / src.res
    x0 = (dst.left - src.left) / src.res + 0.5 * scale - 0.5
    y0 = (src.top - dst.top) / src.res + (rows.start + 0.5) * scale - 0.5
    to_src = np.float32([[scale, 0, x0], [0, scale, y0]])
    return cv2.warpAffine(raster, to_src, (dst.shape[1], rows.stop - rows.start),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)


def shade_weights(dsm: np.ndarray, dsm_grid: Grid, texture_grid: Grid, sun: tuple[float, float]) -> np.ndarray:
    """How deep each texture pixel lies in a shadow of the DSM, (rows, cols) uint8, 0 (sunlit) to 255.

    The shadow tops (:func:`shadow_heights`) and the DSM, both sampled bilinearly at the texture's
    pixel centres, are compared there: the edges follow the casters finer than the DSM's cells and
    fade over :data:`SHADOW_SOFTNESS` of height.
    """
    top = shadow_heights(dsm, dsm_grid.res, sun)
    top = np.where(np.isfinite(top), top, np.float32(dsm.min() - 1)).astype(np.float32)
    out = np.empty(texture_grid.shape, np.uint8)
    for r0 in range(0, texture_grid.shape[0], 1024):
        rows = slice(r0, min(r0 + 1024, texture_grid.shape[0]))
        depth = _to_texture_grid(top, dsm_grid, texture_grid, rows) - _to_texture_grid(dsm, dsm_grid, texture_grid, rows)
        out[rows] = np.round(255 * np.clip(depth / SHADOW_SOFTNESS + 0.5, 0, 1)).astype(np.uint8)
    return out


def shaded(albedo: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``albedo`` (rows, cols, 3) uint8 darkened by shadow ``weights`` (rows, cols) uint8, uint8."""
    out = np.empty_like(albedo)
    for r0 in range(0, albedo.shape[0], 1024):
        w = weights[r0:r0 + 1024, :, None].astype(np.float32) / 255
        out[r0:r0 + 1024] = np.clip(albedo[r0:r0 + 1024] * (1 - w * (1 - SHADOW_TINT)) + 0.5, 0, 255).astype(np.uint8)
    return out


def light(scene: Scene, sun: tuple[float, float]) -> Scene:
    """``scene`` under ``sun`` (azimuth, elevation, degrees): its texture shaded where the DSM casts
    shadows; the unshaded texture kept as ``albedo``, the weights as ``shade``."""
    weights = shade_weights(scene.dsm, scene.dsm_grid, scene.texture_grid, sun)
    return replace(scene, texture=shaded(scene.texture, weights), albedo=scene.texture, shade=weights)


# ---------------------------------------------------------------------------------- flight


@dataclass(frozen=True)
class Shot:
    """One simulated photo: its true pose and attitude, and the noisy values its tags carry."""

    name: str
    time: datetime
    pose: Pose
    attitude: tuple[float, float, float]          # true gimbal yaw, pitch, roll (yaw from true north)
    tag_lat: float
    tag_lon: float
    tag_alt: float
    tag_relative_alt: float
    tag_attitude: tuple[float, float, float]


def covering(spec: SurveySpec, width: float, height: float) -> SurveySpec:
    """``spec`` with as many flight lines and photos per line as cover an area ``width`` (east)
    × ``height`` (north) metres with its overlaps: the fewest whose footprints, at the flight
    height, reach across it."""
    if not (0 < width < math.inf and 0 < height < math.inf):
        raise InputError(f"area {width:g} × {height:g} m: should be two positive numbers of metres")
    across, along = spec.footprint
    lines = 1 + math.ceil(max(width - across, 0) / (across * (1 - spec.side_overlap)))
    photos = 1 + math.ceil(max(height - along, 0) / (along * (1 - spec.front_overlap)))
    return replace(spec, lines=lines, photos_per_line=photos)


def lawnmower(spec: SurveySpec, centre_en: np.ndarray) -> np.ndarray:
    """Photo stations (N, 3): E, N and true heading of a flight centred on ``centre_en``, lines
    south → north, then back, stepping east."""
    across, along = spec.footprint
    line_spacing = across * (1 - spec.side_overlap)
    photo_spacing = along * (1 - spec.front_overlap)
    stations = []
    for line in range(spec.lines):
        e = centre_en[0] + (line - (spec.lines - 1) / 2) * line_spacing
        offsets = (np.arange(spec.photos_per_line) - (spec.photos_per_line - 1) / 2) * photo_spacing
        heading = 0.0 if line % 2 == 0 else 180.0
        stations += [(e, centre_en[1] + off, heading) for off in (offsets[::-1] if line % 2 else offsets)]
    return np.array(stations)


#: When the simulated flights start (an epoch's: later).
FLIGHT_START = datetime(2026, 6, 1, 10, 0, 0)


def plan_shots(spec: SurveySpec, crs, stations: np.ndarray, takeoff_z: float, rng,
               start: datetime = FLIGHT_START) -> list[Shot]:
    """Photos at ``stations`` (N, 3: E, N, true heading) with flight jitter and tag noise, 3 s apart."""
    shots = []
    for index, (e, n, heading) in enumerate(stations):
        true_c = np.array([e, n, takeoff_z + spec.altitude]) + rng.normal(0, [0.5, 0.5, 0.3])
        lat, lon, _ = world_to_lla(crs, true_c[:, None])
        gamma = grid_convergence(crs, float(lat[0]), float(lon[0]))
        attitude = (heading + rng.normal(0, 2.0), -90.0 + rng.normal(0, 1.0), rng.normal(0, 1.0))
        pose = Pose(true_c, ypr_to_R_wc(*attitude, convergence=gamma))
        sigma_v = spec.gps_sigma if spec.gps_sigma_v is None else spec.gps_sigma_v
        tag_c = true_c + rng.normal(0, [spec.gps_sigma, spec.gps_sigma, sigma_v], 3) + np.array(spec.gps_bias)
        tag_lat, tag_lon, _ = world_to_lla(crs, tag_c[:, None])
        tag_att = tuple(float(a + rng.normal(0, spec.angle_sigma)) for a in attitude)
        shots.append(Shot(
            f"SIM_{index + 1:04d}.JPG", start + timedelta(seconds=3 * index), pose,
            tuple(float(a) for a in attitude), float(tag_lat[0]), float(tag_lon[0]), float(tag_c[2]),
            float(true_c[2] - takeoff_z + rng.normal(0, spec.baro_sigma)), tag_att,
        ))
    return shots


# -------------------------------------------------------------------------------- rendering


@njit(cache=True, inline="always")
def _bilinear(grid: np.ndarray, fr: float, fc: float) -> float:
    rows, cols = grid.shape
    fr = min(max(fr, 0.0), rows - 1.001)
    fc = min(max(fc, 0.0), cols - 1.001)
    r, c = int(fr), int(fc)
    a, b = fr - r, fc - c
    return ((1 - a) * ((1 - b) * grid[r, c] + b * grid[r, c + 1])
            + a * ((1 - b) * grid[r + 1, c] + b * grid[r + 1, c + 1]))


@njit(parallel=True, cache=True)
def _ray_cast(dirs_c, R, C, dsm, dsm_geo, coarse, block, zmax, texture, tex_geo, out):
    """Intersect each pixel's ray with the DSM and sample the texture there.

    ``dirs_c`` (3, P) camera-frame rays; ``*_geo`` = (left, top, res); ``coarse`` holds, per
    ``block`` × ``block`` DSM cells, the highest surface within one block around it, so that the
    march can leap wherever the ray is above it; ``out`` (P, 3) float32.
    """
    n = dirs_c.shape[1]
    left, top, res = dsm_geo
    reach = block * res
    for i in prange(n):
        d0 = R[0, 0] * dirs_c[0, i] + R[0, 1] * dirs_c[1, i] + R[0, 2] * dirs_c[2, i]
        d1 = R[1, 0] * dirs_c[0, i] + R[1, 1] * dirs_c[1, i] + R[1, 2] * dirs_c[2, i]
        d2 = R[2, 0] * dirs_c[0, i] + R[2, 1] * dirs_c[1, i] + R[2, 2] * dirs_c[2, i]
        if d2 >= -1e-6:
            out[i, :] = 0.0
            continue
        horizontal = max(np.hypot(d0, d1), 1e-9)
        t = max((C[2] - zmax) / -d2, 0.0)
        step = min(res / horizontal, 1.0 / -d2)
        t_prev = t
        for _ in range(100000):
            e, nn, z = C[0] + t * d0, C[1] + t * d1, C[2] + t * d2
            br = min(max(int((top - nn) / reach), 0), coarse.shape[0] - 1)
            bc = min(max(int((e - left) / reach), 0), coarse.shape[1] - 1)
            if z > coarse[br, bc]:            # nothing within reach rises above the ray: leap
                t_prev = t
                t += max(min(reach / horizontal, (z - coarse[br, bc]) / -d2), 1e-3)
                continue
            if z <= _bilinear(dsm, (top - nn) / res - 0.5, (e - left) / res - 0.5):
                break
            t_prev = t
            t += step
        lo, hi = t_prev, t
        for _ in range(14):
            mid = 0.5 * (lo + hi)
            z = C[2] + mid * d2
            h = _bilinear(dsm, (top - (C[1] + mid * d1)) / res - 0.5, (C[0] + mid * d0 - left) / res - 0.5)
            if z <= h:
                hi = mid
            else:
                lo = mid
        e, nn = C[0] + hi * d0, C[1] + hi * d1
        fr = (tex_geo[1] - nn) / tex_geo[2] - 0.5
        fc = (e - tex_geo[0]) / tex_geo[2] - 0.5
        for b in range(3):
            out[i, b] = _bilinear(texture[:, :, b], fr, fc)


def max_heights(dsm: np.ndarray, block: int) -> np.ndarray:
    """Per ``block`` × ``block`` cells, the highest height within one block around (dilated)."""
    rows, cols = -(-dsm.shape[0] // block), -(-dsm.shape[1] // block)
    padded = np.full((rows * block, cols * block), -np.inf, np.float32)
    padded[: dsm.shape[0], : dsm.shape[1]] = dsm
    blocks = padded.reshape(rows, block, cols, block).max(axis=(1, 3))
    return cv2.dilate(blocks, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE) + 0.01


def render(scene: Scene, camera: Camera, pose: Pose, gain: float | np.ndarray, vignette: float,
           noise_dn: float, rng, dirs_c: np.ndarray | None = None) -> np.ndarray:
    """Ray-cast one photo, (height, width, 3) uint8, with exposure ``gain`` (one, or per channel
    R, G, B (3,)), vignetting and noise."""
    if dirs_c is None:
        dirs_c = pixel_rays(camera)
    out = np.empty((dirs_c.shape[1], 3), np.float32)
    geo = lambda g: np.array([g.left, g.top, g.res])  # noqa: E731
    _ray_cast(dirs_c, pose.R_wc, pose.C, scene.dsm, geo(scene.dsm_grid), scene.coarse, COARSE_BLOCK,
              float(scene.dsm.max()) + 0.5, scene.texture, geo(scene.texture_grid), out)
    img = out.reshape(camera.height, camera.width, 3)
    jj, ii = np.meshgrid(np.linspace(-1, 1, camera.width), np.linspace(-1, 1, camera.height))
    falloff = 1 - vignette * (jj**2 + ii**2) / 2
    img = img * (gain * falloff)[..., None] if np.ndim(gain) == 0 else img * (falloff[..., None] * gain)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    img += noise_dn * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def pixel_rays(camera: Camera) -> np.ndarray:
    """Camera-frame unit rays through every pixel centre, (3, height × width), row-major."""
    jj, ii = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
    return np.ascontiguousarray(camera.rays(np.vstack([jj.ravel(), ii.ravel()])))


# ---------------------------------------------------------------------------------- writing


def _dms(value: float) -> tuple[float, float, float]:
    value = abs(value)
    d = int(value)
    m = int((value - d) * 60)
    return float(d), float(m), round((value - d - m / 60) * 3600, 6)


def _xmp(shot: Shot) -> bytes:
    y, p, r = shot.tag_attitude
    return (
        '<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
        '<rdf:Description rdf:about="" xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"'
        f' drone-dji:AbsoluteAltitude="{shot.tag_alt:+.3f}" drone-dji:RelativeAltitude="{shot.tag_relative_alt:+.3f}"'
        f' drone-dji:GimbalRollDegree="{r:+.2f}" drone-dji:GimbalYawDegree="{y:+.2f}"'
        f' drone-dji:GimbalPitchDegree="{p:+.2f}" drone-dji:FlightRollDegree="{r:+.2f}"'
        f' drone-dji:FlightYawDegree="{y:+.2f}" drone-dji:FlightPitchDegree="{p + 90:+.2f}"/>'
        "</rdf:RDF></x:xmpmeta>"
    ).encode()


def write_photo(path: Path, image: np.ndarray, shot: Shot, spec: SurveySpec) -> None:
    """Save a JPEG with EXIF (make, model, time, focal lengths, GPS) and DJI XMP attitude tags."""
    exif = Image.Exif()
    exif[271], exif[272] = "aeromap", "SIMCAM"
    exif[306] = shot.time.strftime("%Y:%m:%d %H:%M:%S")
    sub = exif.get_ifd(0x8769)
    sub[36867] = exif[306]
    sub[37386] = 4.8
    sub[41989] = spec.focal_35mm
    if not spec.gps_tags:
        Image.fromarray(image).save(path, "JPEG", quality=92, exif=exif)
        return
    gps = exif.get_ifd(0x8825)
    gps[1], gps[2] = ("N" if shot.tag_lat >= 0 else "S"), _dms(shot.tag_lat)
    gps[3], gps[4] = ("E" if shot.tag_lon >= 0 else "W"), _dms(shot.tag_lon)
    gps[5], gps[6] = b"\x00", round(shot.tag_alt, 3)
    Image.fromarray(image).save(path, "JPEG", quality=92, exif=exif, xmp=_xmp(shot))


@dataclass(frozen=True)
class Flight:
    """How a survey is flown: ``stations`` (N, 3: E, N, true heading) in the scene's CRS; ``rng`` for
    the flight jitter, the tags' and the photos' noise; the ``start`` time; ``gains`` (R, G, B) the
    epoch's exposure and season tint on every photo (None: 1); ``targets_over`` the stations the GCP
    targets spread over (None: ``stations``)."""

    stations: np.ndarray
    rng: np.random.Generator
    start: datetime = FLIGHT_START
    gains: tuple[float, float, float] | None = None
    targets_over: np.ndarray | None = None


def flight_stations(spec: SurveySpec, stations_lla: np.ndarray | None = None) -> tuple[object, np.ndarray]:
    """The CRS and the stations (N, 3: E, N, true heading) of the spec's lawnmower, or of ``stations_lla``."""
    if stations_lla is None:
        crs = utm_crs(spec.lat, spec.lon)
        return crs, lawnmower(spec, lla_to_world(crs, spec.lat, spec.lon, 0.0)[:2, 0])
    crs = utm_crs(float(np.mean(stations_lla[:, 0])), float(np.mean(stations_lla[:, 1])))
    en = lla_to_world(crs, stations_lla[:, 0], stations_lla[:, 1], 0.0)[:2].T
    return crs, np.column_stack([en, stations_lla[:, 2]])


def scene_bounds(spec: SurveySpec, crs, stations: np.ndarray) -> tuple[float, float, float, float]:
    """The scene's (w, s, e, n): the stations' box, half a footprint diagonal and the margin around;
    :class:`InputError` if its texture would be too large."""
    reach = max(spec.footprint) * 0.75 + spec.margin            # half a diagonal, and the margin
    bounds = (stations[:, 0].min() - reach, stations[:, 1].min() - reach,
              stations[:, 0].max() + reach, stations[:, 1].max() + reach)
    rows, cols = Grid.covering(crs, bounds, spec.texture_res).shape
    if rows * cols > MAX_SCENE_PIXELS:
        raise InputError(f"{len(stations)} photos: the scene would be {rows} × {cols} px at texture_res="
                         f"{spec.texture_res:g} m, more than {MAX_SCENE_PIXELS:,}; simulate fewer lines or "
                         "photos per line")
    return bounds


def simulate(out, spec: SurveySpec = SurveySpec(), progress: Callable[[int, int], None] | None = None,
             stations_lla: np.ndarray | None = None) -> dict:
    """Render the survey into ``out`` (images/ and truth/); returns a summary dict.

    ``stations_lla`` (N, 3: lat, lon, true heading), e.g. from a flight plan, replaces the
    spec's own lawnmower (``lat``, ``lon``, ``lines``, ``photos_per_line`` are then unused).
    """
    crs, stations = flight_stations(spec, stations_lla)
    bounds = scene_bounds(spec, crs, stations)
    layout = draw_layout(spec, bounds, crs)
    return fly(out, spec, layout, bounds, Flight(stations, np.random.default_rng(spec.seed + 1)), progress)


def fly(out, spec: SurveySpec, layout: Layout, bounds: tuple[float, float, float, float], flight: Flight,
        progress: Callable[[int, int], None] | None = None) -> dict:
    """Render ``flight`` over the scene of ``layout`` (under ``spec.sun``) into ``out``; returns the summary.

    Writes ``images/SIM_*.JPG`` and ``truth/``: ``poses.json``, ``dsm.tif``, ``dtm.tif`` (float32 on the
    DSM grid), ``ortho.tif`` (RGB uint8 on the texture grid: the shaded ground), ``tags.json``,
    ``survey.json``; under a sun also ``albedo.tif`` (RGB uint8, unshaded) and ``shadow.tif`` (uint8,
    1 in shadow), both on the texture grid; with GCPs ``gcp_list.txt`` and ``truth/gcps.json``.
    """
    out = Path(out)
    crs = layout.texture_grid.crs
    stations, rng = flight.stations, flight.rng
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "truth").mkdir(parents=True, exist_ok=True)
    scene = make_scene(spec, bounds, crs, layout)
    takeoff_z = float(_sample_heights(scene, stations[0, 0], stations[0, 1]))
    shots = plan_shots(spec, crs, stations, takeoff_z, rng, flight.start)
    camera = spec.camera
    over = stations if flight.targets_over is None else flight.targets_over
    targets = place_targets(scene, over, spec) if spec.gcps else []
    dirs = pixel_rays(camera)
    for i, shot in enumerate(shots):
        gain = rng.uniform(0.85, 1.15)
        if flight.gains is not None:
            gain = gain * np.asarray(flight.gains, np.float32)
        image = render(scene, camera, shot.pose, gain, rng.uniform(0.15, 0.35), spec.noise_dn, rng, dirs)
        write_photo(out / "images" / shot.name, image, shot, spec)
        if progress:
            progress(i + 1, len(shots))
    epsg = crs_name(crs)
    if targets:
        write_gcp_list(out, epsg, targets, shots, scene, spec)
    save_cameras(out / "truth" / "poses.json", epsg, [(s.name, camera, s.pose) for s in shots])
    write_heights(out / "truth" / "dsm.tif", scene.dsm, scene.dsm_grid)
    write_heights(out / "truth" / "dtm.tif", scene.dtm, scene.dsm_grid)
    write_rgb(out / "truth" / "ortho.tif", scene.texture, scene.texture_grid)
    if scene.albedo is not None:
        write_rgb(out / "truth" / "albedo.tif", scene.albedo, scene.texture_grid)
        write_mask(out / "truth" / "shadow.tif", scene.shade >= 128, scene.texture_grid)
    summary = {"crs": epsg, "photos": len(shots), "gsd_m": spec.gsd, "bounds": list(bounds),
               "takeoff_height": takeoff_z, "spec": asdict(spec)}
    tags = [{"image": s.name, "attitude": s.attitude, "tag_attitude": s.tag_attitude} for s in shots]
    (out / "truth" / "tags.json").write_text(json.dumps(tags, indent=1))
    (out / "truth" / "survey.json").write_text(json.dumps(summary, indent=1))
    return summary


def _sample_heights(scene: Scene, e: float, n: float) -> float:
    g = scene.dsm_grid
    r = int((g.top - n) / g.res)
    c = int((e - g.left) / g.res)
    return float(scene.dtm[min(max(r, 0), g.shape[0] - 1), min(max(c, 0), g.shape[1] - 1)])


# ----------------------------------------------------------------------------- ground control

#: Side of a painted ground control target (m): a 2 × 2 checker whose centre is the point.
TARGET_SIZE = 0.8
#: How many photos each target is clicked in (those that see it nearest their centre).
CLICKS_PER_TARGET = 6


def place_targets(scene: Scene, stations: np.ndarray, spec: SurveySpec) -> list[np.ndarray]:
    """``spec.gcps`` points (3,) on open ground spread over the flight's area (a jittered grid),
    each painted into the scene's texture as a black and white checker."""
    rng = np.random.default_rng(spec.seed + 7)               # its own stream: the photos' noise stays
    (e0, n0), (e1, n1) = stations[:, :2].min(axis=0), stations[:, :2].max(axis=0)
    cols = max(1, round(math.sqrt(spec.gcps * (e1 - e0 + 1) / (n1 - n0 + 1))))
    rows = math.ceil(spec.gcps / cols)
    targets = []
    for k in range(spec.gcps):
        r, c = divmod(k, cols)
        for _ in range(50):                                   # somewhere open in the cell
            e = e0 + (c + rng.uniform(0.2, 0.8)) * (e1 - e0) / cols
            n = n0 + (r + rng.uniform(0.2, 0.8)) * (n1 - n0) / rows
            if _open_ground(scene, e, n, 2.0):
                break
        e, n = _paint_target(scene, e, n)
        targets.append(np.array([e, n, _surface_height(scene, e, n)]))
    return targets


def _open_ground(scene: Scene, e: float, n: float, radius: float) -> bool:
    win = _around(scene.dsm_grid, e, n, radius)
    return bool(np.all(scene.dsm[win] - scene.dtm[win] < 0.05))


def _paint_target(scene: Scene, e: float, n: float) -> tuple[float, float]:
    """Paint a target near ``(e, n)``; returns its centre, on a texture pixel corner."""
    g = scene.texture_grid
    half = int(round(TARGET_SIZE / 2 / g.res))
    r, c = int(round((g.top - n) / g.res)), int(round((e - g.left) / g.res))
    rows, cols = np.mgrid[-half:half, -half:half]
    white = (rows < 0) == (cols < 0)
    patch = (slice(r - half, r + half), slice(c - half, c + half))
    scene.texture[patch] = np.where(white[..., None], 245, 15).astype(np.uint8)
    if scene.albedo is not None:                              # under a sun: shaded like the ground
        scene.albedo[patch] = scene.texture[patch]
        scene.texture[patch] = shaded(scene.albedo[patch], scene.shade[patch])
    return g.left + c * g.res, g.top - r * g.res


def _visible(scene: Scene, xyz: np.ndarray, C: np.ndarray) -> bool:
    """No surface of the DSM between the point (just above it) and the camera centre."""
    for t in np.linspace(0.02, 0.98, 60):
        e, n, z = xyz + 0.05 * np.array([0, 0, 1]) + t * (C - xyz)
        if _surface_height(scene, e, n) > z:
            return False
    return True


def write_gcp_list(out: Path, epsg: str, targets: list[np.ndarray], shots: list[Shot], scene: Scene,
                   spec: SurveySpec) -> None:
    """``OUT/gcp_list.txt`` in ODM's form (the clicks: true projections from the photo's top-left
    corner plus ``spec.click_sigma`` of noise) and ``truth/gcps.json`` (the true points)."""
    rng = np.random.default_rng(spec.seed + 11)
    camera = spec.camera
    lines, truth = [epsg], []
    for k, xyz in enumerate(targets):
        name = f"GCP{k + 1:02d}"
        seen = []
        for shot in shots:
            ji = camera.project(xyz[:, None], shot.pose)[:, 0]
            inside = 15 <= ji[0] <= camera.width - 16 and 15 <= ji[1] <= camera.height - 16
            if inside and shot.pose.to_camera(xyz[:, None])[2, 0] > 0 and _visible(scene, xyz, shot.pose.C):
                seen.append((float(np.hypot(*(ji - [camera.cx, camera.cy]))), shot.name, ji))
        for _, image, ji in sorted(seen)[:CLICKS_PER_TARGET]:
            x, y = ji + 0.5 + rng.normal(0, spec.click_sigma, 2)      # OpenCV centres → the corner
            lines.append(f"{xyz[0]:.3f} {xyz[1]:.3f} {xyz[2]:.3f} {x:.2f} {y:.2f} {image} {name}")
        truth.append({"name": name, "xyz": [round(float(v), 4) for v in xyz], "photos": len(seen)})
    (out / "gcp_list.txt").write_text("\n".join(lines) + "\n")
    (out / "truth" / "gcps.json").write_text(json.dumps(truth, indent=1))


def _surface_height(scene: Scene, e: float, n: float) -> float:
    """The DSM at ``(e, n)``, interpolated as the ray-caster does."""
    g = scene.dsm_grid
    return float(_bilinear(scene.dsm, (g.top - n) / g.res - 0.5, (e - g.left) / g.res - 0.5))
