"""Sort a card of drone photos into flights (by time gaps) and plots (by location), RGB and thermal apart.

:func:`sort_photos` reads every photo under SRC, splits them into flights wherever the capture time
jumps by more than ``gap_s`` seconds (or the day changes), gives each flight (automatic mode) or
each photo (plots given as GeoJSON or CSV) a plot, and copies or moves the files to
``DEST/<date>_flight<n>_<plot>/<rgb|thermal>/<name>``. Nothing is ever overwritten, content already
in DEST is not written twice, and ``DEST/manifest.csv`` / ``manifest.json`` say where each file went
and why, so a re-run over the same card copies nothing new.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import math
import os
import re
import shutil
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import shapely
from shapely.errors import ShapelyError
from shapely.geometry import shape
from shapely.geometry.base import BaseGeometry

from aeromap.errors import InputError, PhotoError
from aeromap.files import atomic_path, write_text
from aeromap.photos import PHOTO_EXTENSIONS, Photo, read_photo

log = logging.getLogger(__name__)

UNSORTED = "unsorted"  # group of the files that cannot be read
NO_TIME = "notime"  # flight of the photos without a capture time
NO_GPS = "nogps"  # plot of the photos without a position
OUTSIDE = "outside"  # plot of the photos outside every given plot
MANIFEST_FIELDS = ("source", "group", "kind", "destination", "action", "reason")

_CHUNK = 1 << 20  # bytes read at a time when hashing
_M_PER_DEG = 6371008.8 * math.pi / 180  # metres per degree of latitude (mean Earth radius)
_POLYGONS = ("Polygon", "MultiPolygon")


@dataclass(frozen=True)
class Placement:
    """Where one source file went, and why: one row of the manifest."""

    source: str  # path of the source file
    group: str  # folder under DEST ("2016-06-23_flight1_plot2"), "unsorted" when unreadable
    kind: str  # "rgb" | "thermal" | "" (unreadable)
    destination: str  # path written or already holding the content, relative to DEST; "" if none
    action: str  # "copied" | "moved" | "kept" | "duplicate" | "skipped"
    reason: str  # flight and plot rule that placed it, or the read error


@dataclass(frozen=True)
class Flight:
    """Photos of one day with no pause longer than the gap between consecutive ones."""

    label: str  # "2016-06-23_flight1", or "notime" for the photos without a capture time
    number: int | None  # 1, 2 … per day in time order; None for "notime"
    photos: tuple[Photo, ...]  # in time order

    def describe(self) -> str:
        """'flight 1 (16:31:59-16:34:03)' or 'no capture time'."""
        if self.number is None:
            return "no capture time"
        start, end = self.photos[0].time, self.photos[-1].time
        return f"flight {self.number} ({start:%H:%M:%S}-{end:%H:%M:%S})"


@dataclass(frozen=True)
class Plots:
    """Plots given by the user: a photo inside a polygon belongs to it, else to the nearest centre."""

    polygons: tuple[tuple[str, BaseGeometry], ...]  # (name, polygon in lon/lat), first match wins
    centres: tuple[tuple[str, float, float], ...]  # (name, lat, lon)


@dataclass(frozen=True)
class _Job:
    """One readable photo and the place the rules gave it."""

    source: Path
    group: str
    kind: str
    reason: str


# --- the one public entry point --------------------------------------------------------------


def sort_photos(
    src: str | Path,
    dest: str | Path,
    plots: str | Path | None = None,
    gap_s: float = 600.0,
    move: bool = False,
    tolerance_deg: float = 0.0005,
    progress: Callable[[int, int], None] | None = None,
) -> list[Placement]:
    """Sort the photos under ``src`` into ``dest/<group>/<rgb|thermal>/`` and write the manifest.

    ``plots``: a GeoJSON (Polygon/MultiPolygon/Point features, named by the property "name") or a
    CSV ``name,lat,lon`` of plot centres; without it, flights whose mean positions lie within
    ``tolerance_deg`` (in latitude and in longitude × cos(latitude)) share a plot. ``move`` moves
    the files that are written instead of copying them (kept and duplicate sources stay in
    ``src``). ``progress(i, n)`` is called after each file. Raises :class:`InputError` for a
    missing or empty ``src``, a ``dest`` inside ``src`` or a bad plots file.
    """
    src, dest = Path(src), Path(dest)
    _check_arguments(src, dest, gap_s, tolerance_deg)
    given = load_plots(plots) if plots is not None else None
    files = find_photo_files(src)
    if not files:
        raise InputError(f"{src}: no JPEG or TIFF photos found (sub-folders searched too)")
    photos, skipped = _read_photos(files)
    jobs = _plan(photos, given, gap_s, tolerance_deg)
    index = _ContentIndex(dest, exclude=src)
    placements: list[Placement] = []
    for job in jobs:
        placements.append(_place(job, dest, index, move))
        _report(progress, len(placements), len(files))
    for row in skipped:
        placements.append(row)
        _report(progress, len(placements), len(files))
    write_manifest(dest, placements)
    log.info("sorted %d files into %s: %s", len(placements), dest,
             dict(Counter(p.action for p in placements)))
    return placements


# --- finding and reading ---------------------------------------------------------------------


def find_photo_files(folder: Path) -> list[Path]:
    """Every .jpg/.jpeg/.tif/.tiff under ``folder`` (any case), following symlinks, sorted.

    Each real folder is listed once, so symlink loops end. Broken links are kept: reading them
    fails and they are reported as skipped rather than silently ignored.
    """
    found: list[Path] = []
    seen: set[tuple[int, int]] = set()
    stack = [folder]
    while stack:
        current = stack.pop()
        try:
            info = current.stat()
            if (info.st_dev, info.st_ino) in seen:
                continue
            seen.add((info.st_dev, info.st_ino))
            entries = list(os.scandir(current))
        except OSError as exc:
            log.warning("%s: cannot list folder (%s)", current, exc.strerror or exc)
            continue
        for entry in entries:
            if entry.is_dir(follow_symlinks=True):
                stack.append(Path(entry.path))
            elif Path(entry.name).suffix.lower() in PHOTO_EXTENSIONS:
                found.append(Path(entry.path))
    return sorted(found)


def _read_photos(files: Iterable[Path]) -> tuple[list[Photo], list[Placement]]:
    """The readable photos, and a "skipped" row with the read error for each other file."""
    photos, skipped = [], []
    for path in files:
        try:
            photos.append(read_photo(path))
        except PhotoError as exc:
            log.warning("%s: skipped: %s", path, exc)
            skipped.append(Placement(str(path), UNSORTED, "", "", "skipped", str(exc)))
    return photos, skipped


# --- flights and plots -----------------------------------------------------------------------


def split_flights(photos: Iterable[Photo], gap_s: float = 600.0) -> list[Flight]:
    """Flights in time order: a new one starts after a pause > ``gap_s`` seconds or a new day.

    Flights are numbered per day; the photos without a time form a last flight "notime".
    """
    photos = list(photos)
    timed = sorted((p for p in photos if p.time is not None), key=lambda p: (p.time, str(p.path)))
    runs: list[list[Photo]] = []
    for photo in timed:
        if runs and _same_flight(runs[-1][-1], photo, gap_s):
            runs[-1].append(photo)
        else:
            runs.append([photo])
    per_day: Counter = Counter()
    flights = []
    for run in runs:
        day = run[0].time.date()
        per_day[day] += 1
        flights.append(Flight(f"{day.isoformat()}_flight{per_day[day]}", per_day[day], tuple(run)))
    untimed = sorted((p for p in photos if p.time is None), key=lambda p: str(p.path))
    if untimed:
        flights.append(Flight(NO_TIME, None, tuple(untimed)))
    return flights


def _same_flight(previous: Photo, photo: Photo, gap_s: float) -> bool:
    gap = (photo.time - previous.time).total_seconds()
    return gap <= gap_s and photo.time.date() == previous.time.date()


def _plan(photos: Sequence[Photo], plots: Plots | None, gap_s: float, tol: float) -> list[_Job]:
    """A job per photo, flight by flight in time order, with its group, kind and reason."""
    flights = split_flights(photos, gap_s)
    automatic = _automatic_plots(flights, tol) if plots is None else {}
    jobs = []
    for flight in flights:
        for photo in flight.photos:
            if not photo.has_gps:
                plot, why = NO_GPS, "no GPS position"
            elif plots is not None:
                plot, why = _given_plot(photo, plots, tol)
            else:
                plot, why = automatic[flight.label]
            kind = "thermal" if photo.thermal else "rgb"
            jobs.append(_Job(photo.path, f"{flight.label}_{plot}", kind, f"{flight.describe()}, {why}"))
    return jobs


def _automatic_plots(flights: Sequence[Flight], tol: float) -> dict[str, tuple[str, str]]:
    """Flight label → (plot, reason): flights whose mean positions are near share a plot.

    "Near" links flights in chains (single linkage); plots are numbered plot1, plot2 … in the
    order of their first flight. Flights without any position get no entry.
    """
    centres = [(f.label, c) for f in flights if (c := _mean_position(f.photos)) is not None]
    parent = list(range(len(centres)))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for i, (_, a) in enumerate(centres):
        for j in range(i):
            if _near(a, centres[j][1], tol):
                parent[root(i)] = root(j)
    names: dict[int, str] = {}
    out = {}
    for i, (label, (lat, lon)) in enumerate(centres):
        name = names.setdefault(root(i), f"plot{len(names) + 1}")
        out[label] = (name, f"{name} (automatic, flight centre {lat:.6f}, {lon:.6f})")
    return out


def _mean_position(photos: Iterable[Photo]) -> tuple[float, float] | None:
    located = [(p.lat, p.lon) for p in photos if p.has_gps]
    if not located:
        return None
    return (sum(lat for lat, _ in located) / len(located), sum(lon for _, lon in located) / len(located))


def _given_plot(photo: Photo, plots: Plots, tol: float) -> tuple[str, str]:
    """(plot, reason) of a located photo: the first polygon holding it, else the nearest centre."""
    for name, polygon in plots.polygons:
        if shapely.intersects_xy(polygon, photo.lon, photo.lat):
            return name, f"{name} (inside its polygon)"
    here = (photo.lat, photo.lon)
    near = [(_distance_m(here, (lat, lon)), name) for name, lat, lon in plots.centres
            if _near(here, (lat, lon), tol)]
    if near:
        metres, name = min(near)
        return name, f"{name} (nearest centre {metres:.0f} m)"
    return OUTSIDE, f"{OUTSIDE} (outside every plot)"


def _near(a: tuple[float, float], b: tuple[float, float], tol: float) -> bool:
    """Within ``tol`` degrees in latitude and in longitude × cos(latitude)."""
    dlat, dlon = _deltas_deg(a, b)
    return abs(dlat) <= tol and abs(dlon) <= tol


def _distance_m(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Ground distance in metres (equirectangular: fine over a plot's few hundred metres)."""
    return math.hypot(*_deltas_deg(a, b)) * _M_PER_DEG


def _deltas_deg(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
    """(Δlat, Δlon × cos(mean lat)) in degrees, Δlon wrapped into [-180, 180)."""
    dlon = (b[1] - a[1] + 180.0) % 360.0 - 180.0
    return b[0] - a[0], dlon * math.cos(math.radians((a[0] + b[0]) / 2))


# --- plots files -----------------------------------------------------------------------------


def load_plots(path: str | Path) -> Plots:
    """Plots from a GeoJSON (.geojson/.json) or a CSV with columns name,lat,lon.

    GeoJSON: a FeatureCollection, a Feature or a bare geometry; Polygon/MultiPolygon features
    are areas, Point features centres; names from the property "name", else "plot<i>". Raises
    :class:`InputError` naming the file for anything it cannot use.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(f"{path}: cannot read the plots file ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: the plots file is not text (GeoJSON or CSV expected)") from exc
    is_csv = path.suffix.lower() == ".csv" or (
        path.suffix.lower() not in (".geojson", ".json") and not text.lstrip().startswith("{"))
    plots = _plots_from_csv(path, text) if is_csv else _plots_from_geojson(path, text)
    if not plots.polygons and not plots.centres:
        raise InputError(f"{path}: no plots in the file")
    return plots


def _plots_from_geojson(path: Path, text: str) -> Plots:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid GeoJSON ({exc})") from exc
    polygons, centres = [], []
    for i, feature in enumerate(_features(path, data), start=1):
        name = _plot_name((feature.get("properties") or {}).get("name"), i)
        geometry = _geometry(path, feature, i)
        if geometry.geom_type in _POLYGONS:
            shapely.prepare(geometry)
            polygons.append((name, geometry))
        elif geometry.geom_type == "Point":
            centres.append((name, *_checked_lat_lon(path, f"feature {i}", geometry.y, geometry.x)))
        else:
            raise InputError(f"{path}: feature {i} is a {geometry.geom_type}; plots should be "
                             "Polygon, MultiPolygon or Point features")
    return Plots(tuple(polygons), tuple(centres))


def _features(path: Path, data: object) -> list[dict]:
    """The features of a FeatureCollection, a lone Feature, or a bare geometry as a Feature."""
    if isinstance(data, dict) and data.get("type") == "FeatureCollection":
        features = data.get("features")
    elif isinstance(data, dict) and data.get("type") == "Feature":
        features = [data]
    elif isinstance(data, dict) and "coordinates" in data:
        features = [{"type": "Feature", "geometry": data}]
    else:
        raise InputError(f"{path}: not a GeoJSON FeatureCollection, Feature or geometry")
    if not isinstance(features, list) or not all(isinstance(f, dict) for f in features):
        raise InputError(f"{path}: 'features' should be a list of GeoJSON features")
    return features


def _geometry(path: Path, feature: dict, i: int) -> BaseGeometry:
    try:
        geometry = shape(feature["geometry"])
    except (ShapelyError, KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        raise InputError(f"{path}: feature {i} has no usable geometry ({exc})") from exc
    if geometry.is_empty:
        raise InputError(f"{path}: feature {i} has an empty geometry")
    return geometry


def _plots_from_csv(path: Path, text: str) -> Plots:
    rows = csv.DictReader(io.StringIO(text))
    columns = {c.strip().lower(): c for c in rows.fieldnames or [] if c}
    missing = [c for c in ("name", "lat", "lon") if c not in columns]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)}; "
                         "a plots CSV needs a header row name,lat,lon")
    centres = []
    for line, row in enumerate(rows, start=2):
        try:
            lat, lon = float(row[columns["lat"]]), float(row[columns["lon"]])
        except (TypeError, ValueError) as exc:
            raise InputError(f"{path}: line {line}: lat and lon should be numbers, got "
                             f"{row[columns['lat']]!r}, {row[columns['lon']]!r}") from exc
        lat, lon = _checked_lat_lon(path, f"line {line}", lat, lon)
        centres.append((_plot_name(row[columns["name"]], line - 1), lat, lon))
    return Plots((), tuple(centres))


def _checked_lat_lon(path: Path, where: str, lat: float, lon: float) -> tuple[float, float]:
    if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
        raise InputError(f"{path}: {where}: ({lat}, {lon}) is not a latitude, longitude in degrees")
    return lat, lon


def _plot_name(name: object, i: int) -> str:
    """A plot name safe as part of a folder name ('Field A/2' → 'Field_A_2'), else 'plot<i>'."""
    safe = re.sub(r"[^\w.-]+", "_", str(name).strip()).strip("._") if name is not None else ""
    return safe or f"plot{i}"


# --- placing files ---------------------------------------------------------------------------


class _ContentIndex:
    """Content hashes of the photo files in DEST, and of those written in this run.

    DEST is listed once at the start; a file is hashed only when a photo of the same size comes
    along (equal content needs equal size), so re-runs over a large DEST stay quick.
    """

    def __init__(self, root: Path, exclude: Path):
        self.root = root
        self._by_size: defaultdict[int, list[Path]] = defaultdict(list)
        self._digests: dict[Path, str] = {}
        for path in _existing_photos(root, exclude):
            self._by_size[path.stat().st_size].append(path)

    def digest(self, path: Path) -> str:
        """The sha256 of a file in DEST (computed once)."""
        if path not in self._digests:
            self._digests[path] = sha256_file(path)
        return self._digests[path]

    def find(self, digest: str, size: int) -> Path | None:
        """A file in DEST with this content, or None."""
        return next((p for p in self._by_size.get(size, []) if self.digest(p) == digest), None)

    def add(self, path: Path, digest: str, size: int) -> None:
        self._by_size[size].append(path)
        self._digests[path] = digest


def _existing_photos(root: Path, exclude: Path) -> Iterator[Path]:
    """Photo files under ``root`` (not following links), leaving out the ``exclude`` folder."""
    if not root.is_dir():
        return
    skip = exclude.resolve()
    for folder, dirs, names in os.walk(root):
        dirs[:] = [d for d in dirs if Path(folder, d).resolve() != skip]
        for name in names:
            path = Path(folder, name)
            if path.suffix.lower() in PHOTO_EXTENSIONS and path.is_file():
                yield path


def sha256_file(path: Path) -> str:
    """The sha256 of a file's content, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _place(job: _Job, dest: Path, index: _ContentIndex, move: bool) -> Placement:
    """Copy or move one photo to its group, unless its content is already in DEST."""
    try:
        digest, size = sha256_file(job.source), job.source.stat().st_size
    except OSError as exc:
        log.warning("%s: skipped: %s", job.source, exc.strerror or exc)
        return Placement(str(job.source), UNSORTED, "", "", "skipped",
                         f"{job.source.name}: cannot read file ({exc.strerror or exc})")
    target = None
    for candidate in _candidates(dest / job.group / job.kind / job.source.name):
        if not os.path.lexists(candidate):
            target = candidate
            break
        if candidate.is_file() and index.digest(candidate) == digest:
            return _row(job, dest, candidate, "kept", "already in DEST with the same content")
    twin = index.find(digest, size)
    if twin is not None:
        return _row(job, dest, None, "duplicate",
                    f"same content as {twin.relative_to(dest).as_posix()}, not written again")
    action, note = _transfer(job.source, target, move)
    index.add(target, digest, size)
    return _row(job, dest, target, action, note)


def _candidates(path: Path) -> Iterator[Path]:
    """name.jpg, name_1.jpg, name_2.jpg …"""
    yield path
    n = 1
    while True:
        yield path.with_name(f"{path.stem}_{n}{path.suffix}")
        n += 1


def _row(job: _Job, dest: Path, target: Path | None, action: str, note: str) -> Placement:
    where = target.relative_to(dest).as_posix() if target is not None else ""
    reason = f"{job.reason}; {note}" if note else job.reason
    return Placement(str(job.source), job.group, job.kind, where, action, reason)


def _transfer(source: Path, target: Path, move: bool) -> tuple[str, str]:
    """Copy (or move) ``source`` to the free path ``target``; return (action, note).

    A move within one filesystem is a rename; otherwise the file is copied completely first and
    the source removed after. A symlinked source is copied and only the link removed.
    """
    target.parent.mkdir(parents=True, exist_ok=True)
    if move and not source.is_symlink() and source.stat().st_dev == target.parent.stat().st_dev:
        os.replace(source, target)
        return "moved", ""
    _copy_atomic(source, target)
    if not move:
        return "copied", ""
    try:
        source.unlink()
    except OSError as exc:
        log.warning("%s: copied but not removed (%s)", source, exc.strerror or exc)
        return "copied", f"could not remove the source ({exc.strerror or exc})"
    return "moved", ""


def _copy_atomic(source: Path, target: Path) -> None:
    """shutil.copy2 to a hidden ``.part`` name beside ``target``, then rename it into place."""
    with atomic_path(target, keep_suffix=False) as tmp:
        shutil.copy2(source, tmp)


# --- manifest, checks, progress --------------------------------------------------------------


def write_manifest(dest: Path, placements: Sequence[Placement]) -> None:
    """``dest/manifest.csv`` and ``dest/manifest.json``, each written atomically."""
    rows = [asdict(p) for p in placements]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, MANIFEST_FIELDS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    dest.mkdir(parents=True, exist_ok=True)
    write_text(dest / "manifest.csv", buffer.getvalue())
    write_text(dest / "manifest.json", json.dumps(rows, indent=1, ensure_ascii=False) + "\n")


def _check_arguments(src: Path, dest: Path, gap_s: float, tolerance_deg: float) -> None:
    if not src.exists():
        raise InputError(f"{src}: folder not found (the photos to sort)")
    if not src.is_dir():
        raise InputError(f"{src}: not a folder (give the folder of photos to sort)")
    if dest.exists() and not dest.is_dir():
        raise InputError(f"{dest}: exists and is not a folder")
    if dest.resolve().is_relative_to(src.resolve()):
        raise InputError(f"{dest}: the output folder is inside the source folder {src}; "
                         "choose one outside it")
    if not (math.isfinite(gap_s) and gap_s > 0):
        raise InputError(f"gap_s={gap_s}: should be a positive number of seconds")
    if not (math.isfinite(tolerance_deg) and tolerance_deg >= 0):
        raise InputError(f"tolerance_deg={tolerance_deg}: should be a number of degrees >= 0")


def _report(progress: Callable[[int, int], None] | None, done: int, total: int) -> None:
    if progress is not None:
        progress(done, total)
