"""Coverage check for a folder of photos: achieved GSD and overlaps per photo, and the gaps.

The check a pilot runs before leaving the field. Footprints come from the photos' GPS/IMU tags
over a level ground (take-off height, or ``ground_height``); overlaps are measured between
footprint polygons: *front* with the best-overlapping photo ahead or behind (along the image's
vertical axis), *side* with the best-overlapping photo to the left or right.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon, mapping

from aeromap.errors import InputError
from aeromap.frame import Frame, border_pixels, ground_points
from aeromap.geodesy import crs_name, geometry_to_lonlat, geometry_to_site, site_crs
from aeromap.photos import scan
from aeromap.poses import frames_from_tags, takeoff_height


@dataclass(frozen=True)
class PhotoCoverage:
    """One photo: its ground footprint (site CRS), GSD (m) and best front and side overlaps."""

    image: str
    footprint: Polygon
    gsd_m: float
    front: float
    side: float


def footprint_polygon(frame: Frame, z: float, samples: int = 8) -> Polygon:
    """The photo's border cast onto the plane of height ``z``: a polygon in the site CRS."""
    return Polygon(ground_points(frame.camera, frame.pose, border_pixels(frame.camera, samples), z)[:2].T)


def _neighbour_overlaps(frames: list[Frame], footprints: list[Polygon]) -> list[tuple[float, float]]:
    """(front, side) overlap fractions of each footprint with its best neighbour in each direction."""
    centres = np.array([f.pose.C[:2] for f in frames])
    tree = shapely.STRtree(footprints)
    out = []
    for i, (frame, fp) in enumerate(zip(frames, footprints)):
        right, down = frame.pose.R_wc[:2, 0], frame.pose.R_wc[:2, 1]    # image axes on the ground
        front = side = 0.0
        for j in tree.query(fp, predicate="intersects"):
            if j == i:
                continue
            offset = centres[j] - centres[i]
            share = fp.intersection(footprints[j]).area / fp.area
            if abs(offset @ down) >= abs(offset @ right):
                front = max(front, share)
            else:
                side = max(side, share)
        out.append((front, side))
    return out


def coverage_gaps(footprints: list[Polygon], area: Polygon | None = None, min_m2: float = 1.0) -> list[Polygon]:
    """Uncovered parts of ``area`` or, without one, the holes inside the covered ground."""
    covered = shapely.union_all(footprints)
    if area is not None:
        gaps = shapely.difference(area, covered)
    else:
        gaps = shapely.union_all([Polygon(ring) for part in getattr(covered, "geoms", [covered])
                                  for ring in part.interiors])
    return [g for g in getattr(gaps, "geoms", [gaps]) if not g.is_empty and g.area >= min_m2]


def check_coverage(photos_dir, ground_height: float | None = None, area_lonlat=None
                   ) -> tuple[list[PhotoCoverage], list[Polygon], str]:
    """Per-photo coverage, the gaps (site CRS; of ``area_lonlat`` if given, a shapely lon/lat
    polygon, else the holes in the coverage) and the site CRS as ``EPSG:…``."""
    found = scan(photos_dir, require_gps=True)
    if not found.photos:
        raise InputError(f"{photos_dir}: no photo with a GPS position")
    crs = site_crs([p.lat for p in found.photos], [p.lon for p in found.photos])
    takeoff = takeoff_height(found.photos)
    z = ground_height if ground_height is not None else takeoff
    if z is None:
        raise InputError("the photos carry no relative altitude: give --ground-height METRES")
    frames = frames_from_tags(found.photos, crs, takeoff, [])
    below = [f.name for f in frames if f.pose.C[2] <= z]
    if below:
        raise InputError(f"{below[0]}{f' and {len(below) - 1} more' if len(below) > 1 else ''}: the camera is "
                         f"not above the ground at {z:.1f} m (check --ground-height)")
    footprints = [footprint_polygon(f, z) for f in frames]
    overlaps = _neighbour_overlaps(frames, footprints)
    photos = [PhotoCoverage(f.name, fp, f.camera.gsd(f.pose.C[2] - z), front, side)
              for f, fp, (front, side) in zip(frames, footprints, overlaps)]
    area = geometry_to_site(area_lonlat, crs) if area_lonlat is not None else None
    return photos, coverage_gaps(footprints, area), crs_name(crs)


def coverage_geojson(photos: list[PhotoCoverage], gaps: list[Polygon], crs: str) -> dict:
    """Footprints (with GSD and overlaps) and gaps as GeoJSON in lon/lat."""
    def lonlat(geom):
        return mapping(geometry_to_lonlat(geom, crs))

    features = [{"type": "Feature", "geometry": lonlat(p.footprint),
                 "properties": {"kind": "footprint", "image": p.image, "gsd_cm": round(p.gsd_m * 100, 3),
                                "front_overlap": round(p.front, 3), "side_overlap": round(p.side, 3)}}
                for p in photos]
    features += [{"type": "Feature", "geometry": lonlat(g), "properties": {"kind": "gap", "area_m2": round(g.area, 1)}}
                 for g in gaps]
    return {"type": "FeatureCollection", "features": features}
