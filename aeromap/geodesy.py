"""World frame and attitude: the site's UTM CRS, LLA ↔ UTM, DJI yaw/pitch/roll and ω/φ/κ → ``R_wc``.

Conventions are fixed in docs/coordinates.md. Angles are in degrees at this module's boundary.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from pyproj import CRS, Transformer

from aeromap.errors import GeoError

WGS84 = CRS.from_epsg(4326)

# NED body frame (x forward, y right, z down) → ENU world, and camera (OpenCV) → body.
_ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_BODY_FROM_CAMERA = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
_OPK_FLIP = np.diag([1.0, -1.0, -1.0])


def utm_crs(lat: float, lon: float) -> CRS:
    """The WGS 84 UTM zone CRS containing ``(lat, lon)`` (degrees)."""
    if not (-80.0 <= lat <= 84.0) or not (-180.0 <= lon <= 180.0):
        raise GeoError(f"position lat={lat}, lon={lon} is outside the UTM zones")
    zone = int((lon + 180.0) // 6.0) % 60 + 1
    return CRS.from_epsg((32600 if lat >= 0 else 32700) + zone)


def crs_name(crs) -> str:
    """How aeromap writes a CRS in its JSON files: ``EPSG:<code>``, or its WKT if it has no code."""
    crs = CRS.from_user_input(crs)
    code = crs.to_epsg()
    return f"EPSG:{code}" if code else crs.to_wkt()


def site_crs(lat: np.ndarray, lon: np.ndarray) -> CRS:
    """The survey's CRS: the UTM zone of the mean position of all photos."""
    lat, lon = np.asarray(lat, float), np.asarray(lon, float)
    if lat.size == 0:
        raise GeoError("no positions to choose a site CRS from")
    return utm_crs(float(np.mean(lat)), float(np.mean(lon)))


@lru_cache(maxsize=16)
def _transformer(src: CRS, dst: CRS) -> Transformer:
    return Transformer.from_crs(src, dst, always_xy=True)


def lla_to_world(crs: CRS, lat, lon, h) -> np.ndarray:
    """Latitude, longitude (degrees) and height (m) → world ``xyz`` (3, N) in ``crs``."""
    e, n = _transformer(WGS84, crs).transform(np.atleast_1d(lon), np.atleast_1d(lat))
    return np.vstack([e, n, np.broadcast_to(np.asarray(h, float), np.shape(e))])


def world_to_lla(crs: CRS, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World ``xyz`` (3, N) → (lat, lon, h) arrays."""
    lon, lat = _transformer(crs, WGS84).transform(xyz[0], xyz[1])
    return np.asarray(lat), np.asarray(lon), np.asarray(xyz[2])


def grid_convergence(crs: CRS, lat: float, lon: float) -> float:
    """Azimuth of true north measured clockwise from grid north at ``(lat, lon)``, degrees."""
    d = 1e-5
    xyz = lla_to_world(crs, [lat - d, lat + d], [lon, lon], 0.0)
    de, dn = xyz[0, 1] - xyz[0, 0], xyz[1, 1] - xyz[1, 0]
    return float(np.degrees(np.arctan2(de, dn)))


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ypr_to_R_wc(yaw: float, pitch: float, roll: float, convergence: float = 0.0) -> np.ndarray:
    """Gimbal yaw/pitch/roll (degrees, DJI convention; yaw from true north) → ``R_wc`` (3, 3).

    ``convergence`` is :func:`grid_convergence` at the photo, so the result is in the UTM grid.
    """
    y, p, r = np.radians([yaw + convergence, pitch, roll])
    return _ENU_FROM_NED @ _rz(y) @ _ry(p) @ _rx(r) @ _BODY_FROM_CAMERA


def R_wc_to_ypr(R_wc: np.ndarray, convergence: float = 0.0) -> tuple[float, float, float]:
    """Inverse of :func:`ypr_to_R_wc`: (yaw, pitch, roll) in degrees, yaw from true north."""
    R = _ENU_FROM_NED.T @ np.asarray(R_wc) @ _BODY_FROM_CAMERA.T  # = Rz(y) Ry(p) Rx(r)
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[1, 0], R[0, 0])
    roll = np.arctan2(R[2, 1], R[2, 2])
    yaw_deg = (np.degrees(yaw) - convergence + 180.0) % 360.0 - 180.0
    return float(yaw_deg), float(np.degrees(pitch)), float(np.degrees(roll))


def opk_to_R_wc(omega: float, phi: float, kappa: float) -> np.ndarray:
    """Photogrammetric ω, φ, κ (degrees) → ``R_wc`` (OpenCV camera frame)."""
    o, p, k = np.radians([omega, phi, kappa])
    return _rx(o) @ _ry(p) @ _rz(k) @ _OPK_FLIP


def R_wc_to_opk(R_wc: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`opk_to_R_wc`: (ω, φ, κ) in degrees."""
    R = np.asarray(R_wc) @ _OPK_FLIP
    phi = np.arcsin(np.clip(R[0, 2], -1.0, 1.0))
    omega = np.arctan2(-R[1, 2], R[2, 2])
    kappa = np.arctan2(-R[0, 1], R[0, 0])
    return tuple(float(v) for v in np.degrees([omega, phi, kappa]))


def geometry_to_site(geometry, crs: CRS):
    """A shapely geometry in lon/lat (degrees) → the same geometry in ``crs`` (metres)."""
    import shapely

    return shapely.transform(geometry, lambda lonlat: lla_to_world(crs, lonlat[:, 1], lonlat[:, 0], 0.0)[:2].T)


def geometry_to_lonlat(geometry, crs: CRS):
    """A shapely geometry (or array of them) in ``crs`` → lon/lat (degrees)."""
    import shapely

    transformer = _transformer(CRS.from_user_input(crs), WGS84)
    return shapely.transform(geometry, lambda xy: np.column_stack(transformer.transform(xy[:, 0], xy[:, 1])))


#: The CRS of a map that nothing places on the Earth (photos without GPS and no ground control).
#: Written as GDAL writes it back (no datum), so that a raster read again is in the same CRS.
LOCAL_CRS = CRS.from_wkt('LOCAL_CS["aeromap local frame (not georeferenced)",UNIT["metre",1,AUTHORITY["EPSG","9001"]],'
                         'AXIS["Easting",EAST],AXIS["Northing",NORTH]]')
