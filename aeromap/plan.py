"""Survey flight planning: GSD, footprints, a lawnmower route over an area, flights per battery.

Geometry is worked out in the area's UTM zone (metres), in a frame turned so that the flight
lines run along the area's longest axis. Photos sit on a regular grid extended half a
footprint beyond the area on every side, so that the requested overlaps hold up to its edges;
photos whose footprint misses the area (holes, concave bays) are dropped, which never lowers the
coverage of a point inside it.

The image's long side (width) lies across the flight lines.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from pyproj import CRS
from shapely import affinity
from shapely.geometry import LineString, MultiPolygon, Point, Polygon, box, mapping, shape

from aeromap.camera import Camera
from aeromap.errors import InputError
from aeromap.files import atomic_path
from aeromap.geodesy import crs_name, geometry_to_site, grid_convergence, utm_crs, world_to_lla

#: Most photos a plan may hold (a grid of more means an altitude or GSD far too small for the area).
MAX_PHOTOS = 1_000_000

#: Known drone cameras: sensor width (mm), focal length (mm), image width × height (px).
CAMERAS = {
    "FC300S": (6.17, 3.61, 4000, 3000),     # Phantom 3 Standard / Advanced
    "FC330": (6.17, 3.61, 4000, 3000),      # Phantom 4
    "FC220": (6.17, 4.73, 4000, 3000),      # Mavic Pro
    "FC6310": (13.2, 8.8, 5472, 3648),      # Phantom 4 Pro
    "FC6310R": (13.2, 8.8, 5472, 3648),     # Phantom 4 RTK
    "L1D-20C": (13.2, 10.26, 5472, 3648),   # Mavic 2 Pro
    "FC3170": (13.2, 8.38, 5472, 3648),     # Air 2S
    "M3E": (17.3, 12.29, 5280, 3956),       # Mavic 3 Enterprise
}


@dataclass(frozen=True)
class CameraSpec:
    """A frame camera for planning: sensor width and focal length (mm), image size (px)."""

    sensor_width_mm: float
    focal_mm: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name, value in (("sensor width", self.sensor_width_mm), ("focal length", self.focal_mm)):
            if not 0 < value < math.inf:
                raise InputError(f"{name} {value!r} mm: should be a positive number of millimetres")
        if not (self.width >= 1 and self.height >= 1):
            raise InputError(f"image size {self.width}x{self.height}: should be positive WIDTHxHEIGHT in pixels")

    @classmethod
    def from_model(cls, name: str) -> CameraSpec:
        key = name.strip().upper()
        if key not in CAMERAS:
            raise InputError(f"unknown camera {name!r}; known: {', '.join(sorted(CAMERAS))} "
                             "(or give --sensor, --focal and --image)")
        return cls(*CAMERAS[key])

    @property
    def camera(self) -> Camera:
        """The pinhole camera in pixels: focal length = focal_mm / pixel pitch."""
        f = self.focal_mm * self.width / self.sensor_width_mm
        return Camera(self.width, self.height, f, f, (self.width - 1) / 2, (self.height - 1) / 2)

    def gsd(self, altitude: float) -> float:
        """Ground sample distance (m/px) at ``altitude`` metres above ground."""
        return self.camera.gsd(altitude)

    def altitude_for(self, gsd: float) -> float:
        """Height above ground (m) that gives ``gsd`` m/px."""
        if not 0 < gsd < math.inf:
            raise InputError(f"GSD {gsd!r} m/px: should be a positive number")
        return gsd / self.camera.gsd(1.0)

    def footprint(self, altitude: float) -> tuple[float, float]:
        """Ground footprint (across = image width, along = image height) in metres, looking down."""
        across = self.gsd(altitude) * self.width
        return across, across * self.height / self.width


@dataclass(frozen=True, kw_only=True)
class PlanSpec:
    """How to fly: height above ground (m), overlaps (fractions), speed, battery, reserve."""

    altitude: float
    front: float = 0.8             # overlap between successive photos along a line
    side: float = 0.7              # overlap between neighbouring lines
    speed: float = 8.0             # m/s along the lines and in transit
    battery_min: float = 20.0      # flight time of one battery
    reserve: float = 0.25          # fraction of the battery kept in reserve
    turn_s: float = 8.0            # time for each turnaround between lines
    gimbal_pitch: float = -90.0
    min_interval_s: float = 2.0    # the camera cannot shoot faster than this

    def __post_init__(self) -> None:
        if not 0 <= self.front < 1 or not 0 <= self.side < 1:
            raise InputError(f"overlaps must be in [0, 1): front {self.front}, side {self.side}")
        for name, value in (("altitude", self.altitude), ("speed", self.speed), ("battery", self.battery_min)):
            if not 0 < value < math.inf:
                raise InputError(f"{name} must be a positive number, got {value}")
        if not 0 <= self.reserve < 1:
            raise InputError(f"reserve must be in [0, 1), got {self.reserve}")


@dataclass
class FlightLine:
    """Photos along one line, in flying order: world E, N (m) and heading (degrees from grid north)."""

    photos: np.ndarray            # (N, 2)
    heading: float


@dataclass
class Plan:
    """A planned survey in the site CRS ``crs``: lines, and the flights they are split into."""

    crs: CRS
    camera: CameraSpec
    spec: PlanSpec
    area: Polygon                 # in the site CRS
    gsd: float
    footprint: tuple[float, float]
    line_spacing: float
    photo_spacing: float
    lines: list[FlightLine]
    flights: list[list[int]] = field(default_factory=list)   # line indices per flight
    flight_seconds: list[float] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def photo_interval_s(self) -> float:
        return self.photo_spacing / self.spec.speed

    @property
    def photo_count(self) -> int:
        return sum(len(line.photos) for line in self.lines)

    def footprints(self) -> list[Polygon]:
        """Each photo's ground rectangle (site CRS), in route order."""
        across, along = self.footprint
        out = []
        for line in self.lines:
            rect = box(-across / 2, -along / 2, across / 2, along / 2)
            turned = affinity.rotate(rect, -line.heading, origin=(0, 0))
            out += [affinity.translate(turned, e, n) for e, n in line.photos]
        return out

    def summary(self) -> dict:
        distance = sum(route_length(self, f) for f in self.flights)
        return {
            "crs": crs_name(self.crs), "area_m2": round(self.area.area, 1), "gsd_cm": round(self.gsd * 100, 3),
            "altitude_m": round(self.spec.altitude, 2),
            "footprint_m": [round(v, 2) for v in self.footprint],
            "line_spacing_m": round(self.line_spacing, 2), "photo_spacing_m": round(self.photo_spacing, 2),
            "photo_interval_s": round(self.photo_interval_s, 2), "lines": len(self.lines),
            "photos": self.photo_count, "distance_m": round(distance, 1),
            "flight_time_min": round(sum(self.flight_seconds) / 60, 2),
            "flights": [{"lines": len(f), "photos": sum(len(self.lines[i].photos) for i in f),
                         "minutes": round(s / 60, 2)} for f, s in zip(self.flights, self.flight_seconds)],
            "warnings": self.warnings,
        }


# ----------------------------------------------------------------------------------- area


def read_area(path: str | Path) -> Polygon | MultiPolygon:
    """The survey area from a GeoJSON file (lon/lat): the union of its polygons."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read GeoJSON ({exc})") from exc
    features = data.get("features", [data]) if isinstance(data, dict) else []
    geometries = [f.get("geometry", f) for f in features if isinstance(f, dict)]
    try:
        polygons = [shape(g) for g in geometries
                    if isinstance(g, dict) and g.get("type") in ("Polygon", "MultiPolygon")]
    except (ValueError, TypeError, AttributeError, shapely.errors.GEOSException) as exc:
        raise InputError(f"{path}: invalid polygon ({exc})") from exc
    polygons = [p for p in polygons if not p.is_empty]
    if not polygons:
        raise InputError(f"{path}: no polygon in the GeoJSON")
    area = shapely.union_all([shapely.make_valid(p) for p in polygons])
    lon, lat = area.centroid.x, area.centroid.y
    if not (-180 <= lon <= 180 and -80 <= lat <= 84):
        raise InputError(f"{path}: coordinates must be longitude, latitude in degrees (WGS 84)")
    return area


def longest_axis_angle(area) -> float:
    """Direction (degrees, counter-clockwise from east) of the minimum rotated rectangle's long side."""
    rect = np.asarray(area.minimum_rotated_rectangle.exterior.coords)[:3]
    sides = [rect[1] - rect[0], rect[2] - rect[1]]
    longest = max(sides, key=lambda v: np.hypot(*v))
    return math.degrees(math.atan2(longest[1], longest[0]))


# ----------------------------------------------------------------------------------- plan


def plan_survey(area_lonlat, camera: CameraSpec, spec: PlanSpec) -> Plan:
    """Plan the lawnmower survey of ``area_lonlat`` (shapely, lon/lat) and split it into flights."""
    crs = utm_crs(area_lonlat.centroid.y, area_lonlat.centroid.x)
    area = geometry_to_site(area_lonlat, crs)
    across, along = camera.footprint(spec.altitude)
    spacing, step = across * (1 - spec.side), along * (1 - spec.front)
    angle = longest_axis_angle(area)
    origin = area.centroid
    turned = affinity.rotate(area, -angle, origin=origin)     # flight lines along x
    minx, miny, maxx, maxy = turned.bounds
    grid = ((maxy - miny + across) / spacing + 1) * ((maxx - minx + along) / step + 1)
    if grid > MAX_PHOTOS:
        raise InputError(f"altitude {spec.altitude:g} m: the area would take about {grid:.2g} photos, more "
                         f"than {MAX_PHOTOS:,}; fly higher (a larger --altitude or --gsd) or split the area")
    ys = _stations(miny, maxy, across, spacing)
    xs = _stations(minx, maxx, along, step)
    shapely.prepare(turned)
    lines = []
    for y in ys:
        footprints = shapely.box(xs - along / 2, y - across / 2, xs + along / 2, y + across / 2)
        keep = xs[shapely.intersects(turned, footprints)]
        if not len(keep):
            continue
        xy = np.column_stack([keep, np.full(len(keep), y)])
        if len(lines) % 2:
            xy = xy[::-1]
        lines.append(_to_world(xy, angle, origin, reverse=bool(len(lines) % 2)))
    plan = Plan(crs, camera, spec, area, camera.gsd(spec.altitude), (across, along),
                spacing, step, lines)
    if plan.photo_interval_s < spec.min_interval_s:
        plan.warnings.append(f"photo interval {plan.photo_interval_s:.1f} s is shorter than the camera's "
                             f"{spec.min_interval_s:.1f} s: fly at most {step / spec.min_interval_s:.1f} m/s")
    split_flights(plan)
    return plan


def _stations(lo: float, hi: float, footprint: float, spacing: float) -> np.ndarray:
    """Positions every ``spacing`` from half a footprint before ``lo`` to half a footprint after
    ``hi``: every point of [lo, hi] is then seen by ⌊footprint / spacing⌋ photos or more."""
    start = lo - footprint / 2 + spacing / 2
    count = int(math.ceil((hi + footprint / 2 - spacing / 2 - start) / spacing - 1e-9)) + 1
    return start + spacing * np.arange(max(count, 1))


def _to_world(xy: np.ndarray, angle: float, origin: Point, reverse: bool) -> FlightLine:
    """Turned-frame points → world, with the line's heading (degrees clockwise from grid north)."""
    c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))
    dx, dy = xy[:, 0] - origin.x, xy[:, 1] - origin.y
    world = np.column_stack([origin.x + c * dx - s * dy, origin.y + s * dx + c * dy])
    direction = angle + (180.0 if reverse else 0.0)           # counter-clockwise from east
    return FlightLine(world, (90.0 - direction) % 360.0)


# -------------------------------------------------------------------------------- flights


def route_length(plan: Plan, flight: list[int]) -> float:
    """Metres flown along the lines of ``flight`` and between them (without transit home)."""
    points = np.vstack([plan.lines[i].photos[[0, -1]] for i in flight])
    return float(np.sum(np.hypot(*np.diff(points, axis=0).T)))


def split_flights(plan: Plan, home: np.ndarray | None = None) -> None:
    """Split the lines into flights that each fit the battery minus its reserve, counting the
    transit from ``home`` (default: the route's first photo) and back, and the turnarounds."""
    spec = plan.spec
    budget = spec.battery_min * 60 * (1 - spec.reserve)
    home = plan.lines[0].photos[0] if home is None and plan.lines else home
    plan.flights, plan.flight_seconds = [], []
    current: list[int] = []
    for i in range(len(plan.lines)):
        trial = current + [i]
        if current and _flight_seconds(plan, trial, home) > budget:
            plan.flights.append(current)
            plan.flight_seconds.append(_flight_seconds(plan, current, home))
            trial = [i]
        if _flight_seconds(plan, [i], home) > budget:
            raise InputError(f"flight line {i + 1} alone takes longer than a battery allows "
                             f"({budget / 60:.1f} min usable): split the area or fly faster")
        current = trial
    if current:
        plan.flights.append(current)
        plan.flight_seconds.append(_flight_seconds(plan, current, home))


def _flight_seconds(plan: Plan, flight: list[int], home: np.ndarray) -> float:
    first, last = plan.lines[flight[0]].photos[0], plan.lines[flight[-1]].photos[-1]
    transit = float(np.hypot(*(first - home)) + np.hypot(*(last - home)))
    return (route_length(plan, flight) + transit) / plan.spec.speed + plan.spec.turn_s * (len(flight) - 1)


# -------------------------------------------------------------------------------- exports

#: Litchi's mission CSV header (what DJI mission apps import), 15 action slots.
LITCHI_COLUMNS = (["latitude", "longitude", "altitude(m)", "heading(deg)", "curvesize(m)", "rotationdir",
                   "gimbalmode", "gimbalpitchangle"]
                  + [f"action{kind}{i}" for i in range(1, 16) for kind in ("type", "param")]
                  + ["altitudemode", "speed(m/s)", "poi_latitude", "poi_longitude", "poi_altitude(m)",
                     "poi_altitudemode", "photo_timeinterval", "photo_distinterval"])


def _lonlat(plan: Plan, en: np.ndarray) -> np.ndarray:
    """(N, 2) site E, N → (N, 2) lon, lat."""
    lat, lon, _ = world_to_lla(plan.crs, np.vstack([en.T, np.zeros(len(en))]))
    return np.column_stack([lon, lat])


def true_heading(plan: Plan, line: FlightLine) -> float:
    """A line's heading from true north (the tags' and mission apps' convention)."""
    lon, lat = _lonlat(plan, line.photos[:1])[0]
    return (line.heading - grid_convergence(plan.crs, lat, lon)) % 360.0


def photo_stations(plan: Plan) -> np.ndarray:
    """Every photo as (lat, lon, true heading), in flying order: (N, 3)."""
    rows = []
    for line in plan.lines:
        lonlat = _lonlat(plan, line.photos)
        rows.append(np.column_stack([lonlat[:, 1], lonlat[:, 0], np.full(len(lonlat), true_heading(plan, line))]))
    return np.vstack(rows)


def waypoints(plan: Plan, flight: list[int]) -> list[dict]:
    """Two waypoints per line (start: shoot every ``photo_spacing`` metres; end: stop)."""
    rows = []
    for i in flight:
        line = plan.lines[i]
        heading = true_heading(plan, line)
        for k, (lon, lat) in enumerate(_lonlat(plan, line.photos[[0, -1]])):
            rows.append({"latitude": lat, "longitude": lon, "altitude(m)": plan.spec.altitude,
                         "heading(deg)": heading, "gimbalpitchangle": plan.spec.gimbal_pitch,
                         "photo_distinterval": plan.photo_spacing if k == 0 else -1, "line": i + 1})
    return rows


def litchi_csv(rows: list[dict], speed: float) -> str:
    defaults = {"curvesize(m)": 0, "rotationdir": 0, "gimbalmode": 2, "altitudemode": 0,
                "speed(m/s)": speed, "poi_latitude": 0, "poi_longitude": 0, "poi_altitude(m)": 0,
                "poi_altitudemode": 0, "photo_timeinterval": -1,
                **{f"actiontype{i}": -1 for i in range(1, 16)}, **{f"actionparam{i}": 0 for i in range(1, 16)}}
    lines = [",".join(LITCHI_COLUMNS)]
    for row in rows:
        values = {**defaults, **row}
        lines.append(",".join(_fmt(values[c]) for c in LITCHI_COLUMNS))
    return "\n".join(lines) + "\n"


def _fmt(value) -> str:
    return f"{value:.8f}".rstrip("0").rstrip(".") if isinstance(value, float) else str(value)


def plan_geojson(plan: Plan) -> dict:
    """The route (one LineString per flight) and every photo as a Point with its properties."""
    features = []
    for f, (flight, seconds) in enumerate(zip(plan.flights, plan.flight_seconds), start=1):
        route = np.vstack([plan.lines[i].photos[[0, -1]] for i in flight])
        features.append({"type": "Feature", "geometry": mapping(LineString(_lonlat(plan, route))),
                         "properties": {"kind": "route", "flight": f, "lines": len(flight),
                                        "minutes": round(seconds / 60, 2),
                                        "distance_m": round(route_length(plan, flight), 1)}})
        for i in flight:
            line = plan.lines[i]
            heading = round(true_heading(plan, line), 2)
            for k, (lon, lat) in enumerate(_lonlat(plan, line.photos)):
                features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat]},
                                 "properties": {"kind": "photo", "flight": f, "line": i + 1, "index": k + 1,
                                                "altitude_m": plan.spec.altitude, "heading": heading,
                                                "gimbal_pitch": plan.spec.gimbal_pitch,
                                                "gsd_cm": round(plan.gsd * 100, 3)}})
    return {"type": "FeatureCollection", "features": features, "properties": plan.summary()}


def plan_kml(plan: Plan) -> str:
    """KML: one route per flight (heights relative to the ground) and the photo points."""
    parts = ['<?xml version="1.0" encoding="UTF-8"?>', '<kml xmlns="http://www.opengis.net/kml/2.2"><Document>',
             "<name>aeromap survey plan</name>"]
    for f, flight in enumerate(plan.flights, start=1):
        route = _lonlat(plan, np.vstack([plan.lines[i].photos[[0, -1]] for i in flight]))
        coords = " ".join(f"{lon:.8f},{lat:.8f},{plan.spec.altitude:g}" for lon, lat in route)
        parts.append(f"<Placemark><name>flight {f}</name><LineString><altitudeMode>relativeToGround"
                     f"</altitudeMode><coordinates>{coords}</coordinates></LineString></Placemark>")
        parts.append(f"<Folder><name>flight {f} photos</name>")
        for i in flight:
            for lon, lat in _lonlat(plan, plan.lines[i].photos):
                parts.append(f"<Placemark><Point><altitudeMode>relativeToGround</altitudeMode><coordinates>"
                             f"{lon:.8f},{lat:.8f},{plan.spec.altitude:g}</coordinates></Point></Placemark>")
        parts.append("</Folder>")
    parts.append("</Document></kml>")
    return "\n".join(parts) + "\n"


def write_plan(plan: Plan, out: str | Path) -> list[Path]:
    """Write ``OUT.geojson``, ``OUT.kml``, ``OUT.csv`` (all flights) and, with several flights,
    ``OUT_flightN.csv`` (one mission per battery). Returns the paths written."""
    out = Path(out)
    stem = out.with_suffix("") if out.suffix in (".geojson", ".kml", ".csv") else out
    files = {stem.with_suffix(".geojson"): json.dumps(plan_geojson(plan), indent=1),
             stem.with_suffix(".kml"): plan_kml(plan)}
    everything = [row for flight in plan.flights for row in waypoints(plan, flight)]
    files[stem.with_suffix(".csv")] = litchi_csv(everything, plan.spec.speed)
    if len(plan.flights) > 1:
        for f, flight in enumerate(plan.flights, start=1):
            files[stem.parent / f"{stem.name}_flight{f}.csv"] = litchi_csv(waypoints(plan, flight), plan.spec.speed)
    for path, text in files.items():
        with atomic_path(path) as tmp:
            tmp.write_text(text)
    return list(files)
