"""Synthetic surveys with exact ground truth: the embedded demo and the tests' oracle.

A scene is a procedural texture (fields, roads, roofs, trees: the true orthophoto) over a DSM of
smooth terrain plus buildings and trees. A lawnmower flight of photos is ray-cast into the height
field with lens distortion, exposure, vignetting and noise; the photos carry EXIF GPS and DJI XMP
tags with realistic noise. Everything is deterministic for a seed.

Written to ``OUT``: ``images/SIM_0001.JPG …`` and ``truth/{poses.json, dsm.tif, dtm.tif, ortho.tif,
tags.json}`` (``tags.json``: the noise-free and the tagged attitude per photo).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import datetime, timedelta
from pathlib import Path

import cv2
import numpy as np
from numba import njit, prange
from PIL import Image

from aeromap.camera import Camera, Pose, save_cameras
from aeromap.errors import InputError
from aeromap.geodesy import crs_name, grid_convergence, lla_to_world, utm_crs, world_to_lla, ypr_to_R_wc
from aeromap.rasters import Grid, write_heights, write_rgb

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

    def __post_init__(self) -> None:
        """Refuse what cannot be simulated: :class:`InputError` naming the field and its value."""
        for name, least in (("seed", 0), ("lines", 1), ("photos_per_line", 1), ("buildings", 0), ("trees", 0)):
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
#: Largest true orthophoto (texture pixels) a simulation draws: ≈ 1.2 GB of RGB.
MAX_SCENE_PIXELS = 400_000_000


@dataclass(frozen=True)
class Scene:
    """Truth rasters: ``texture`` (rows, cols, 3) uint8 on ``texture_grid``; heights on ``dsm_grid``."""

    texture: np.ndarray
    texture_grid: Grid
    dsm: np.ndarray
    dtm: np.ndarray
    dsm_grid: Grid

    @property
    def coarse(self) -> np.ndarray:
        """:func:`max_heights` of the DSM, computed once."""
        if "_coarse" not in self.__dict__:
            object.__setattr__(self, "_coarse", max_heights(self.dsm, COARSE_BLOCK))
        return self.__dict__["_coarse"]


# ----------------------------------------------------------------------------------- scene


def _smooth_noise(shape: tuple[int, int], cell: float, rng: np.random.Generator) -> np.ndarray:
    """Value noise in [−1, 1] varying over ``cell`` pixels, (rows, cols) float32."""
    small = (max(2, int(shape[0] / cell) + 2), max(2, int(shape[1] / cell) + 2))
    coarse = rng.uniform(-1, 1, small).astype(np.float32)
    return cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def _terrain(e: np.ndarray, n: np.ndarray, spec: SurveySpec, rng: np.random.Generator) -> np.ndarray:
    """Smooth terrain heights at world ``e`` (cols,) × ``n`` (rows,): Gaussian hills plus a tilt."""
    ee, nn = np.meshgrid(e - e.mean(), n - n.mean())
    z = spec.ground + 0.004 * ee * rng.uniform(-1, 1) + 0.004 * nn * rng.uniform(-1, 1)
    for _ in range(6):
        ce, cn = rng.uniform(ee.min(), ee.max()), rng.uniform(nn.min(), nn.max())
        width = rng.uniform(30, 90)
        z = z + spec.relief * rng.uniform(-1, 1) * np.exp(-((ee - ce) ** 2 + (nn - cn) ** 2) / (2 * width**2))
    return z.astype(np.float32)


@dataclass(frozen=True)
class _Box:
    e: float
    n: float
    half_l: float
    half_w: float
    angle: float
    height: float
    roof: tuple[int, int, int]

    def local(self, ee: np.ndarray, nn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(self.angle), np.sin(self.angle)
        de, dn = ee - self.e, nn - self.n
        return de * c + dn * s, -de * s + dn * c

    def inside(self, ee: np.ndarray, nn: np.ndarray) -> np.ndarray:
        u, v = self.local(ee, nn)
        return (np.abs(u) <= self.half_l) & (np.abs(v) <= self.half_w)


def _place_buildings(spec: SurveySpec, bounds, roads, rng) -> list[_Box]:
    w, s, e, n = bounds
    roofs = [(150, 60, 50), (120, 120, 125), (90, 70, 60), (170, 90, 70), (70, 80, 95)]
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
                          roofs[rng.integers(len(roofs))]))
    return boxes


def _line_distance(e, n, road) -> np.ndarray:
    """Distance from points to a road's centre line ``(e0, n0, angle, width)``."""
    e0, n0, angle, _ = road
    return np.abs(-(e - e0) * np.sin(angle) + (n - n0) * np.cos(angle))


def make_scene(spec: SurveySpec, bounds: tuple[float, float, float, float], crs) -> Scene:
    """Build the truth texture and heights over ``bounds`` (w, s, e, n) in ``crs``."""
    rng = np.random.default_rng(spec.seed)
    tex_grid = Grid.covering(crs, bounds, spec.texture_res)
    dsm_grid = Grid.covering(crs, tex_grid.bounds, spec.dsm_res)
    te, tn = tex_grid.centres()
    de, dn = dsm_grid.centres()
    dtm = _terrain(de, dn, spec, rng)
    w, s, e, n = tex_grid.bounds
    roads = [
        (rng.uniform(w + 30, e - 30), (s + n) / 2, np.pi / 2 + rng.uniform(-0.3, 0.3), rng.uniform(5, 7)),
        ((w + e) / 2, rng.uniform(s + 30, n - 30), rng.uniform(-0.3, 0.3), rng.uniform(5, 7)),
    ]
    boxes = _place_buildings(spec, tex_grid.bounds, roads, rng)
    trees = [(rng.uniform(w, e), rng.uniform(s, n), rng.uniform(1.5, 3.5), rng.uniform(3, 8))
             for _ in range(spec.trees)]
    texture = _texture(tex_grid, te, tn, roads, boxes, trees, rng)
    dsm = dtm.copy()
    dee, dnn = np.meshgrid(de, dn)
    for box in boxes:
        inside = box.inside(dee, dnn)
        dsm[inside] = np.max(dtm[inside]) + box.height if inside.any() else 0
    for te_, tn_, radius, height in trees:
        d2 = ((dee - te_) ** 2 + (dnn - tn_) ** 2) / radius**2
        crown = np.where(d2 < 1, dtm + height * np.sqrt(np.clip(1 - d2, 0, 1)), -np.inf)
        dsm = np.maximum(dsm, crown.astype(np.float32))
    return Scene(texture, tex_grid, dsm, dtm, dsm_grid)


def _around(grid: Grid, e: float, n: float, radius: float) -> tuple[slice, slice]:
    """Row and column slices of ``grid`` covering a disc of ``radius`` around ``(e, n)``."""
    r0 = max(int((grid.top - n - radius) / grid.res), 0)
    c0 = max(int((e - radius - grid.left) / grid.res), 0)
    r1 = int((grid.top - n + radius) / grid.res) + 2
    c1 = int((e + radius - grid.left) / grid.res) + 2
    return slice(r0, r1), slice(c0, c1)


def _texture(grid: Grid, e, n, roads, boxes, trees, rng) -> np.ndarray:
    """The true orthophoto, (rows, cols, 3) uint8."""
    rows, cols = grid.shape
    ee, nn = np.meshgrid(e.astype(np.float32), n.astype(np.float32))
    # fields: Voronoi cells (found on a coarse grid), each with a colour and crop rows
    step = 8
    seeds = np.column_stack([rng.uniform(e.min(), e.max(), 40), rng.uniform(n.min(), n.max(), 40)])
    ce, cn = ee[::step, ::step], nn[::step, ::step]
    d2 = (ce[..., None] - seeds[:, 0]) ** 2 + (cn[..., None] - seeds[:, 1]) ** 2
    label = cv2.resize(np.argmin(d2, axis=-1).astype(np.uint8), (cols, rows), interpolation=cv2.INTER_NEAREST)
    palette = np.array([(95, 130, 60), (140, 150, 70), (180, 160, 90), (120, 100, 70), (80, 115, 55),
                        (160, 140, 100), (105, 140, 85)], np.float32)
    colour = palette[rng.integers(len(palette), size=40)][label]
    angle = rng.uniform(0, np.pi, 40).astype(np.float32)[label]
    period = rng.uniform(0.8, 3.0, 40).astype(np.float32)[label]
    rows_pattern = np.sin(np.float32(2 * np.pi) * (ee * np.cos(angle) + nn * np.sin(angle)) / period)
    img = colour * (1 + 0.12 * rows_pattern[..., None])
    for cell, amp in [(2, 0.10), (12, 0.10), (60, 0.12), (400, 0.15)]:
        img *= 1 + amp * _smooth_noise((rows, cols), cell, rng)[..., None]
    for road in roads:
        dist = _line_distance(ee, nn, road)
        along = (ee - road[0]) * np.cos(road[2]) + (nn - road[1]) * np.sin(road[2])
        asphalt = 75 + 10 * _smooth_noise((rows, cols), 3, rng)
        img[dist < road[3] / 2] = asphalt[dist < road[3] / 2, None]
        dash = (dist < 0.08) & ((along % 6.0) < 3.0)
        img[dash] = 230
    for box in boxes:
        win = _around(grid, box.e, box.n, np.hypot(box.half_l, box.half_w))
        u, v = box.local(ee[win], nn[win])
        inside = (np.abs(u) <= box.half_l) & (np.abs(v) <= box.half_w)
        shade = np.where(v > 0, 1.1, 0.85) * (1 + 0.05 * np.sin(2 * np.pi * u / 0.4))
        roof = np.array(box.roof, np.float32) * shade[..., None]
        edge = (box.half_l - np.abs(u) < 0.25) | (box.half_w - np.abs(v) < 0.25)
        roof[edge] *= 0.6
        img[win][inside] = roof[inside]
    for te_, tn_, radius, _ in trees:
        win = _around(grid, te_, tn_, radius)
        d = np.hypot(ee[win] - te_, nn[win] - tn_) / radius
        crown = d < 1
        leaf = 0.55 + 0.35 * np.sqrt(np.clip(1 - d, 0, 1)) + 0.15 * rng.uniform(-1, 1, d.shape)
        img[win][crown] = np.array([40, 85, 35], np.float32) * leaf[crown, None]
    return np.clip(img, 0, 255).astype(np.uint8)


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


def plan_shots(spec: SurveySpec, crs, stations: np.ndarray, takeoff_z: float, rng) -> list[Shot]:
    """Photos at ``stations`` (N, 3: E, N, true heading) with flight jitter and tag noise."""
    start = datetime(2026, 6, 1, 10, 0, 0)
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


def render(scene: Scene, camera: Camera, pose: Pose, gain: float, vignette: float,
           noise_dn: float, rng, dirs_c: np.ndarray | None = None) -> np.ndarray:
    """Ray-cast one photo, (height, width, 3) uint8, with exposure ``gain``, vignetting and noise."""
    if dirs_c is None:
        dirs_c = pixel_rays(camera)
    out = np.empty((dirs_c.shape[1], 3), np.float32)
    geo = lambda g: np.array([g.left, g.top, g.res])  # noqa: E731
    _ray_cast(dirs_c, pose.R_wc, pose.C, scene.dsm, geo(scene.dsm_grid), scene.coarse, COARSE_BLOCK,
              float(scene.dsm.max()) + 0.5, scene.texture, geo(scene.texture_grid), out)
    img = out.reshape(camera.height, camera.width, 3)
    jj, ii = np.meshgrid(np.linspace(-1, 1, camera.width), np.linspace(-1, 1, camera.height))
    falloff = 1 - vignette * (jj**2 + ii**2) / 2
    img = img * (gain * falloff)[..., None]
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


def simulate(out, spec: SurveySpec = SurveySpec(), progress: Callable[[int, int], None] | None = None,
             stations_lla: np.ndarray | None = None) -> dict:
    """Render the survey into ``out`` (images/ and truth/); returns a summary dict.

    ``stations_lla`` (N, 3: lat, lon, true heading), e.g. from a flight plan, replaces the
    spec's own lawnmower (``lat``, ``lon``, ``lines``, ``photos_per_line`` are then unused).
    """
    out = Path(out)
    rng = np.random.default_rng(spec.seed + 1)
    if stations_lla is None:
        crs = utm_crs(spec.lat, spec.lon)
        stations = lawnmower(spec, lla_to_world(crs, spec.lat, spec.lon, 0.0)[:2, 0])
    else:
        crs = utm_crs(float(np.mean(stations_lla[:, 0])), float(np.mean(stations_lla[:, 1])))
        en = lla_to_world(crs, stations_lla[:, 0], stations_lla[:, 1], 0.0)[:2].T
        stations = np.column_stack([en, stations_lla[:, 2]])
    reach = max(spec.footprint) * 0.75 + spec.margin            # half a diagonal, and the margin
    bounds = (stations[:, 0].min() - reach, stations[:, 1].min() - reach,
              stations[:, 0].max() + reach, stations[:, 1].max() + reach)
    rows, cols = Grid.covering(crs, bounds, spec.texture_res).shape
    if rows * cols > MAX_SCENE_PIXELS:
        raise InputError(f"{len(stations)} photos: the scene would be {rows} × {cols} px at texture_res="
                         f"{spec.texture_res:g} m, more than {MAX_SCENE_PIXELS:,}; simulate fewer lines or "
                         "photos per line")
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "truth").mkdir(parents=True, exist_ok=True)
    scene = make_scene(spec, bounds, crs)
    takeoff_z = float(_sample_heights(scene, stations[0, 0], stations[0, 1]))
    shots = plan_shots(spec, crs, stations, takeoff_z, rng)
    camera = spec.camera
    targets = place_targets(scene, stations, spec) if spec.gcps else []
    dirs = pixel_rays(camera)
    for i, shot in enumerate(shots):
        image = render(scene, camera, shot.pose, rng.uniform(0.85, 1.15), rng.uniform(0.15, 0.35),
                       spec.noise_dn, rng, dirs)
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
    scene.texture[r - half:r + half, c - half:c + half] = np.where(white[..., None], 245, 15).astype(np.uint8)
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
