"""Write ``conventions.json``: photo tags and the pixels they must give, by a route without aeromap.

aeromap's simulator places and projects with the mapper's own ``camera.py`` and ``geodesy.py``, so
a convention error there cancels out in every synthetic test. This script computes the expected
values of ``tests/test_conventions.py`` from the conventions of docs/coordinates.md, written out
again here from scratch; it must never import aeromap.

Route, for each photo of each site:

* site CRS: the WGS 84 UTM zone of the photos' mean position, chosen by
  ``pyproj.database.query_utm_crs_info`` (not by aeromap's zone formula);
* world coordinates ``(E, N, h)``: ``pyproj.Transformer`` EPSG:4326 → that zone, heights as given;
* grid convergence: ``pyproj.Proj(crs).get_factors(lon, lat).meridian_convergence``. PROJ's value
  is the bearing of grid north clockwise from true north (Gauss–Bomford; positive east of the
  central meridian in the north), i.e. minus aeromap's γ (the bearing of true north clockwise
  from grid north): the grid heading is ``yaw − meridian_convergence``. The script checks that
  sign against the spherical formula ``tan c = tan Δλ · sin φ``;
* attitude: the camera axes (x right, y down, z forward) start as east, down, north in the local
  north-east-down frame (all angles 0: looking north at the horizon, image top up), are turned
  by yaw about down, then by pitch about the turned right axis, then by roll about the turned
  forward axis (each a right-handed Rodrigues rotation about the current body axis), written in
  east-north-up, then turned about up by the convergence into the UTM grid. The columns of the
  result are ``R_wc``;
* pixels: ``cv2.projectPoints`` with the camera matrix and ``k1, k2, p1, p2, k3`` (OpenCV: the
  centre of the top-left pixel at (0, 0)), on the points relative to the camera centre.

The world model is aeromap's: UTM ``(E, N, h)`` taken as a Cartesian frame (no scale factor, no
earth curvature); those are approximations of the mapper, not conventions, and are not tested.

Run by hand from the repository root (only numpy, pyproj and OpenCV are needed)::

    python tests/data/make_conventions.py

and commit the rewritten ``tests/data/conventions.json`` with the reason for the change.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
from pyproj import CRS, Proj, Transformer
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info

OUT = Path(__file__).with_name("conventions.json")

#: Brown–Conrady camera (OpenCV order), principal point off the centre, non-square pixels.
CAMERA = {"width": 4000, "height": 3000, "fx": 2900.0, "fy": 2903.5, "cx": 2011.25, "cy": 1489.75,
          "k1": -0.11, "k2": 0.09, "p1": 0.0011, "p2": -0.0007, "k3": -0.025}
#: 35 mm-equivalent focal tag of the photos (aeromap needs one to accept a photo).
FOCAL_35MM = 24.0

#: Sites far from their zone's central meridian (|γ| ≈ 1.4–2°): target (lat, lon, ground height),
#: photos as (name, metres east and north of the target, height above ground, yaw, pitch, roll),
#: world points as (metres east, north of the target, height above ground).
SITES = [
    {
        "name": "north, zone 32N, 2.8 deg east of its central meridian",
        "target": (46.52, 11.80, 612.0),
        "photos": [
            ("N1_nadir_yaw37.JPG", 3.0, -4.0, 120.0, 37.0, -90.0, 0.0),
            ("N2_oblique_yaw200.JPG", 28.0, 79.0, 120.0, 200.0, -55.0, 4.0),
            ("N3_yaw-75.JPG", 16.0, -6.0, 105.0, -75.0, -80.0, -2.5),
        ],
        "points": [(0.0, 0.0, 0.0), (30.0, 20.0, 4.0), (-25.0, 28.0, -3.0), (-32.0, -22.0, 11.5),
                   (22.0, -30.0, 1.0), (8.0, 6.0, 18.0)],
    },
    {
        "name": "south, zone 34S, 2.6 deg west of its central meridian",
        "target": (-33.93, 18.42, 35.0),
        "photos": [("S1_yaw-150.JPG", -5.0, 7.0, 90.0, -150.0, -87.0, 1.5)],
        "points": [(0.0, 0.0, 0.0), (25.0, 15.0, 2.0), (-20.0, 22.0, 6.0), (-28.0, -18.0, -1.5),
                   (18.0, -24.0, 9.0)],
    },
]


def offset_lla(lat: float, lon: float, east: float, north: float) -> tuple[float, float]:
    """(lat, lon) degrees ``east``, ``north`` metres from ``(lat, lon)`` (local sphere; the
    offsets only place the inputs, which are then rounded and used as given)."""
    r = 6378137.0
    dlat = np.degrees(north / r)
    dlon = np.degrees(east / (r * np.cos(np.radians(lat))))
    return round(lat + dlat, 9), round(lon + dlon, 9)


def utm_epsg(lat: np.ndarray, lon: np.ndarray) -> int:
    """EPSG code of the WGS 84 UTM zone of the mean position, from PROJ's database."""
    la, lo = float(np.mean(lat)), float(np.mean(lon))
    infos = query_utm_crs_info(datum_name="WGS 84",
                               area_of_interest=AreaOfInterest(lo, la, lo, la))
    hemisphere = "N" if la >= 0 else "S"
    codes = {int(i.code) for i in infos
             if re.fullmatch(rf"WGS 84 / UTM zone \d+{hemisphere}", i.name)}
    assert len(codes) == 1, codes
    return codes.pop()


def to_utm(epsg: int, lat, lon, h) -> np.ndarray:
    """WGS 84 (lat, lon, h) → UTM ``(E, N, h)`` (3, N) with pyproj."""
    tr = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
    e, n = tr.transform(np.asarray(lon, float), np.asarray(lat, float))
    return np.vstack([e, n, np.asarray(h, float)])


def proj_convergence(epsg: int, lat: float, lon: float) -> float:
    """PROJ's meridian convergence (degrees, bearing of grid north from true north)."""
    conv = float(Proj(CRS.from_epsg(epsg)).get_factors(lon, lat).meridian_convergence)
    zone = epsg % 100
    dlon = np.radians(lon - (6.0 * zone - 183.0))
    spherical = np.degrees(np.arctan(np.tan(dlon) * np.sin(np.radians(lat))))
    assert abs(conv - spherical) < 0.01, (conv, spherical)  # same sign as tan c = tan Δλ sin φ
    return conv


def rodrigues(axis: np.ndarray, deg: float, v: np.ndarray) -> np.ndarray:
    """``v`` (3,) turned right-handedly by ``deg`` about the unit ``axis`` (3,)."""
    a = np.radians(deg)
    return v * np.cos(a) + np.cross(axis, v) * np.sin(a) + axis * np.dot(axis, v) * (1 - np.cos(a))


def camera_axes_ned(yaw: float, pitch: float, roll: float) -> tuple[np.ndarray, ...]:
    """Camera x (right), y (down), z (forward) as NED vectors (3,) after yaw, pitch, roll."""
    right, down, fwd = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    right, fwd = rodrigues(down, yaw, right), rodrigues(down, yaw, fwd)       # yaw about down
    fwd, down = rodrigues(right, pitch, fwd), rodrigues(right, pitch, down)   # pitch about right
    right, down = rodrigues(fwd, roll, right), rodrigues(fwd, roll, down)     # roll about forward
    return right, down, fwd


def ned_to_grid_enu(v: np.ndarray, grid_from_true_deg: float) -> np.ndarray:
    """NED vector (3,) → grid ENU: true azimuth α becomes grid azimuth α + ``grid_from_true_deg``."""
    east, north, up = v[1], v[0], -v[2]
    g = np.radians(grid_from_true_deg)
    return np.array([east * np.cos(g) + north * np.sin(g), -east * np.sin(g) + north * np.cos(g), up])


def r_wc(yaw: float, pitch: float, roll: float, gamma: float) -> np.ndarray:
    """``R_wc`` (3, 3): columns are the camera axes in the UTM grid (γ = aeromap's convergence)."""
    return np.column_stack([ned_to_grid_enu(v, gamma) for v in camera_axes_ned(yaw, pitch, roll)])


def check_documented_cases() -> None:
    """The cases docs/coordinates.md spells out, on :func:`r_wc` (columns: x, y, z in ENU)."""
    east, north, up = np.eye(3)
    cases = [((0, 0, 0), (east, -up, north)),      # looks north at the horizon, image top up
             ((0, -90, 0), (east, -north, -up)),   # nadir, image top north
             ((90, -90, 0), (-north, -east, -up)),  # nadir, image top east (clockwise yaw)
             ((0, -60, 0), (east, None, north * 0.5 - up * np.sqrt(0.75))),  # 30° off nadir, north
             ((0, 0, 90), (-up, -east, north))]    # roll 90: image right turned down
    for angles, axes in cases:
        R = r_wc(*angles, 0.0)
        for i, axis in enumerate(axes):
            if axis is not None:
                assert np.allclose(R[:, i], axis, atol=1e-12), (angles, i, R)
    top = -r_wc(0, -90, 0, -0.66)[:, 1]             # γ = −0.66°: true north at grid azimuth −0.66°
    assert np.isclose(np.degrees(np.arctan2(top[0], top[1])), -0.66)


def project(R_wc: np.ndarray, C: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (3, N) → OpenCV pixels (2, N) and camera-frame depths (N,)."""
    R_cw = R_wc.T
    rvec, _ = cv2.Rodrigues(R_cw)
    rel = np.ascontiguousarray((xyz - C[:, None]).T)
    K = np.array([[CAMERA["fx"], 0, CAMERA["cx"]], [0, CAMERA["fy"], CAMERA["cy"]], [0, 0, 1.0]])
    dist = np.array([CAMERA[k] for k in ("k1", "k2", "p1", "p2", "k3")])
    ji, _ = cv2.projectPoints(rel, rvec, np.zeros(3), K, dist)
    return ji.reshape(-1, 2).T, (R_cw @ (xyz - C[:, None]))[2]


def check_visible(name: str, ji: np.ndarray, depth: np.ndarray, R_wc: np.ndarray, C, xyz) -> None:
    """Every point in front of the camera, inside the photo, where the distortion is monotonic."""
    xy = (R_wc.T @ (xyz - C[:, None]))[:2] / depth
    assert (depth > 0).all(), name
    assert (ji[0] > 50).all() and (ji[0] < CAMERA["width"] - 50).all(), (name, ji)
    assert (ji[1] > 50).all() and (ji[1] < CAMERA["height"] - 50).all(), (name, ji)
    assert (np.hypot(*xy) < 0.9).all(), name


def build_site(site: dict) -> dict:
    """The JSON of one site: points with their UTM coordinates, photos with their expectations."""
    lat0, lon0, h0 = site["target"]
    pts = [(*offset_lla(lat0, lon0, e, n), round(h0 + dh, 3)) for e, n, dh in site["points"]]
    photos = [(name, *offset_lla(lat0, lon0, e, n), round(h0 + dh, 3), yaw, pitch, roll)
              for name, e, n, dh, yaw, pitch, roll in site["photos"]]
    epsg = utm_epsg(np.array([p[1] for p in photos]), np.array([p[2] for p in photos]))
    xyz = to_utm(epsg, *np.array(pts).T)
    out_photos = []
    for name, lat, lon, alt, yaw, pitch, roll in photos:
        C = to_utm(epsg, lat, lon, alt)[:, 0]
        gamma = -proj_convergence(epsg, lat, lon)
        R = r_wc(yaw, pitch, roll, gamma)
        ji, depth = project(R, C, xyz)
        check_visible(name, ji, depth, R, C, xyz)
        out_photos.append({
            "name": name, "lat": lat, "lon": lon, "alt": alt,
            "gimbal": {"yaw": yaw, "pitch": pitch, "roll": roll},
            "expected": {
                "center": [round(v, 5) for v in C],
                "proj_meridian_convergence_deg": round(-gamma, 10),
                "R_wc": [[round(v, 12) for v in row] for row in R],
                "ji": [[round(v, 6) for v in ji[:, i]] for i in range(ji.shape[1])],
                "depth": [round(v, 6) for v in depth],
            },
        })
    return {
        "name": site["name"], "expected_epsg": epsg,
        "points": [{"lat": la, "lon": lo, "h": h, "expected_utm": [round(v, 5) for v in xyz[:, i]]}
                   for i, (la, lo, h) in enumerate(pts)],
        "photos": out_photos,
    }


def dumps(data: dict) -> str:
    """JSON with one line per innermost list of numbers (readable, diff-friendly)."""
    text = json.dumps(data, indent=1, ensure_ascii=False)
    return re.sub(r"\[\s+([-0-9.eE,\s]+?)\s+\]",
                  lambda m: "[" + ", ".join(s.strip() for s in m.group(1).split(",")) + "]", text)


def main() -> None:
    check_documented_cases()
    data = {
        "about": ("Expected values for tests/test_conventions.py, written by make_conventions.py "
                  "(pyproj + cv2.projectPoints, no aeromap). Pixels: OpenCV (column, row), centre "
                  "of the top-left pixel at (0, 0); one row per point. World: UTM (E, N, h) in "
                  "metres. R_wc: camera (x right, y down, z forward) to world. Photo tags: DJI "
                  "gimbal degrees, yaw from true north. proj_meridian_convergence_deg is PROJ's "
                  "(grid north from true north), minus aeromap's grid_convergence."),
        "camera": CAMERA,
        "focal_35mm": FOCAL_35MM,
        "sites": [build_site(s) for s in SITES],
    }
    OUT.write_text(dumps(data) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
