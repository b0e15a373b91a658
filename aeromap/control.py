"""Ground control as people write it: ODM's ``gcp_list.txt`` and ``geo.txt``.

``gcp_list.txt``: the first line is the CRS (``EPSG:2180``, a proj string, or ODM's
``WGS84 UTM 32N``); then one observation a line, ``x y z pixel_x pixel_y image [name] [extra…]``,
tabs or spaces, ``#`` comments. Lines with the same ``x y z`` and no name are one point. Pixels
are as ODM's GCP editor writes them: from the photo's top-left corner (COLMAP's convention,
:data:`aeromap.sfm.COLMAP_SHIFT` from OpenCV's pixel centres).

``geo.txt``: the first line the CRS, then ``image x y [z] [omega phi kappa] [horizontal vertical
accuracy]``: positions of photos given beside them instead of in their EXIF.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError

from aeromap.errors import InputError

log = logging.getLogger(__name__)

#: Surveyed accuracy of a control point when the user does not say (metres, 1 sigma).
GCP_SIGMA_H = 0.02
GCP_SIGMA_V = 0.05


@dataclass(frozen=True)
class Observation:
    """One click: the photo's file name and the pixel ``xy`` (2,) from its top-left corner."""

    image: str
    xy: np.ndarray


@dataclass(frozen=True)
class ControlPoint:
    """A surveyed point: ``xyz`` (3,) in the file's CRS and where it was clicked."""

    name: str
    xyz: np.ndarray
    observations: tuple[Observation, ...]


@dataclass
class ControlFile:
    """A ``gcp_list.txt`` read: its CRS, points, the surveyed accuracy, and what was skipped."""

    path: Path
    crs: CRS
    points: list[ControlPoint]
    sigma_h: float = GCP_SIGMA_H
    sigma_v: float = GCP_SIGMA_V
    skipped: list[str] = field(default_factory=list)


def parse_crs(text: str, path: Path) -> CRS:
    """The CRS of a header line: ``EPSG:code``, a proj string or WKT, or ODM's ``WGS84 UTM 32N``."""
    text = text.split("#", 1)[0].strip()
    utm = re.fullmatch(r"WGS\s*84\s+UTM\s+(\d{1,2})\s*([NS])", text, re.IGNORECASE)
    if utm and 1 <= int(utm.group(1)) <= 60:
        return CRS.from_epsg((32600 if utm.group(2).upper() == "N" else 32700) + int(utm.group(1)))
    if text.upper() == "WGS84":
        return CRS.from_epsg(4326)
    try:
        return CRS.from_user_input(text)
    except CRSError:
        raise InputError(f"{path}: line 1 should be the CRS (EPSG:code, a proj string or 'WGS84 UTM 32N'), "
                         f"got {text!r}") from None


def _lines(path: Path) -> list[tuple[int, list[str]]]:
    """``(line number, fields)`` of the non-empty lines after the header, comments removed."""
    out = []
    for number, line in enumerate(path.read_text(encoding="utf-8-sig", errors="replace").splitlines()[1:], 2):
        fields = line.split("#", 1)[0].split()
        if fields:
            out.append((number, fields))
    return out


def _header(path: Path) -> CRS:
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    lines = [line for line in path.read_text(encoding="utf-8-sig", errors="replace").splitlines()
             if line.split("#", 1)[0].strip()]
    if not lines:
        raise InputError(f"{path}: empty (line 1 should be the CRS)")
    return parse_crs(lines[0], path)


def _numbers(fields: list[str], path: Path, number: int, what: str) -> list[float]:
    try:
        return [float(v) for v in fields]
    except ValueError:
        raise InputError(f"{path}, line {number}: {what} should be numbers, got {' '.join(fields)!r}") from None


def read_gcp_list(path: Path, photo_names: set[str] | None = None, sigma_h: float = GCP_SIGMA_H,
                  sigma_v: float = GCP_SIGMA_V) -> ControlFile:
    """Read ``path``; clicks on photos not in ``photo_names`` (when given) are skipped with a
    warning. Names are matched as written, else ignoring case (``dji_0001.jpg``)."""
    path = Path(path)
    crs = _header(path)
    by_lower = {name.lower(): name for name in photo_names or ()}
    points: dict[str, tuple[np.ndarray, list[Observation]]] = {}
    skipped = []
    for number, fields in _lines(path):
        if len(fields) < 6:
            raise InputError(f"{path}, line {number}: should be 'x y z pixel_x pixel_y image [name]', "
                             f"got {' '.join(fields)!r}")
        x, y, z, px, py = _numbers(fields[:5], path, number, "x y z pixel_x pixel_y")
        image = Path(fields[5].replace("\\", "/")).name        # a path written with it: its base name
        if photo_names is not None and image not in photo_names:
            if image.lower() not in by_lower:
                skipped.append(f"line {number}: {image} is not among the photos")
                continue
            image = by_lower[image.lower()]
        name = fields[6] if len(fields) > 6 else f"{fields[0]} {fields[1]} {fields[2]}"
        xyz = np.array([x, y, z])
        known = points.setdefault(name, (xyz, []))
        if not np.allclose(known[0], xyz, atol=1e-6):
            raise InputError(f"{path}, line {number}: point {name} is given at two positions")
        known[1].append(Observation(image, np.array([px, py])))
    for message in skipped:
        log.warning("%s, %s: skipped", path.name, message)
    unnamed = iter(range(1, len(points) + 1))
    named = [ControlPoint(name if " " not in name else f"gcp{next(unnamed)}", xyz, tuple(obs))
             for name, (xyz, obs) in points.items()]
    if not named:
        raise InputError(f"{path}: no ground control point on the photos" + (f" ({len(skipped)} lines skipped: "
                         f"{skipped[0]}…)" if skipped else ""))
    return ControlFile(path, crs, named, sigma_h, sigma_v, skipped)


@dataclass(frozen=True)
class GeoPosition:
    """A photo's position from ``geo.txt``, in its CRS, and its accuracy (metres) if given."""

    xyz: np.ndarray
    sigma_h: float | None = None
    sigma_v: float | None = None


def read_geo_txt(path: Path) -> tuple[CRS, dict[str, GeoPosition]]:
    """``(crs, {image: position})`` of an ODM ``geo.txt``; z defaults to NaN (unknown) when absent."""
    path = Path(path)
    crs = _header(path)
    positions = {}
    for number, fields in _lines(path):
        if len(fields) < 3:
            raise InputError(f"{path}, line {number}: should be 'image x y [z] [omega phi kappa] [h v accuracy]'")
        values = _numbers(fields[1:9], path, number, "the position")
        xyz = np.array([values[0], values[1], values[2] if len(values) > 2 else np.nan])
        accuracy = values[6:8] if len(values) >= 8 else (None, None)
        positions[fields[0]] = GeoPosition(xyz, *accuracy)
    if not positions:
        raise InputError(f"{path}: no photo positions")
    return crs, positions


# ------------------------------------------------------------------------------ into the site CRS


def to_site(control: ControlFile, crs: CRS, checkpoints: frozenset[str] | str = frozenset()):
    """The control as :class:`aeromap.georef.Control` in the site ``crs`` (heights as surveyed).
    Check points must be among the points' names (or ``"all"``)."""
    from aeromap.georef import Control

    names = {p.name for p in control.points}
    unknown = sorted(set(checkpoints) - names) if checkpoints != "all" else []
    if unknown:
        raise InputError(f"--checkpoints {', '.join(unknown)}: not in {control.path} (its points: "
                         f"{', '.join(sorted(names))})")
    move = Transformer.from_crs(control.crs, crs, always_xy=True)
    points = []
    for p in control.points:
        x, y = move.transform(p.xyz[0], p.xyz[1])
        points.append((p.name, np.array([x, y, p.xyz[2]]), [(o.image, o.xy) for o in p.observations]))
    return Control(points, checkpoints, control.sigma_h, control.sigma_v,
                   tuple(f"{control.path.name}, {s}: skipped" for s in control.skipped))


def control_lonlat(control: ControlFile) -> tuple[np.ndarray, np.ndarray]:
    """Longitudes and latitudes (degrees) of the control points."""
    xyz = np.array([p.xyz for p in control.points])
    return Transformer.from_crs(control.crs, "EPSG:4326", always_xy=True).transform(xyz[:, 0], xyz[:, 1])


def with_geo_positions(photos: list, path: Path) -> tuple[list, dict[str, tuple[float | None, float | None]]]:
    """The photos with the positions of ``geo.txt`` in place of their tags (latitude, longitude and,
    where given, altitude), and the accuracies it gives by photo name."""
    from dataclasses import replace

    crs, positions = read_geo_txt(path)
    to_lonlat = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    by_name = {Path(name).name: position for name, position in positions.items()}
    out, accuracy = [], {}
    for photo in photos:
        position = by_name.get(photo.name)
        if position is None:
            out.append(photo)
            continue
        lon, lat = to_lonlat.transform(position.xyz[0], position.xyz[1])
        alt = photo.alt if np.isnan(position.xyz[2]) else float(position.xyz[2])
        out.append(replace(photo, lat=float(lat), lon=float(lon), alt=alt,
                           relative_alt=photo.relative_alt if np.isnan(position.xyz[2]) else None))
        accuracy[photo.name] = (position.sigma_h, position.sigma_v)
    missing = len(photos) - len(accuracy)
    if missing:
        log.warning("%s: gives no position for %d of the %d photos (their own tags are used)", path, missing,
                    len(photos))
    return out, accuracy
