"""Camera models: world/camera points to pixels and back (see docs/coordinates.md).

Frames: ``xyz`` world (3, N), ``xyz_c`` camera frame (3, N; OpenCV x right, y down, z forward),
``ji`` pixels (2, N; column, row; centre of the top-left pixel at (0, 0)).
"""

from __future__ import annotations

import enum
import json
import logging
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from numba import njit

from aeromap.errors import InputError
from aeromap.files import atomic_path

log = logging.getLogger(__name__)

#: Sensor widths (mm) of common drone cameras, by EXIF model, for photos without a 35 mm focal.
SENSOR_WIDTH_MM = {
    "FC300S": 6.17, "FC300X": 6.17, "FC330": 6.17, "FC220": 6.17, "FC6310": 13.2,
    "FC6310R": 13.2, "FC6310S": 13.2, "FC6510": 13.2, "FC6520": 17.3, "FC7203": 6.3,
    "FC3170": 13.2, "FC3411": 13.2, "FC3582": 9.6, "L1D-20C": 13.2, "L2D-20C": 17.3,
    "M3E": 17.3, "ZH20T": 7.68, "FC2103": 6.17, "FC2204": 6.3,
    "CANON POWERSHOT ELPH 300 HS": 6.17, "CANON POWERSHOT S110": 7.44,
}


class CameraModel(str, enum.Enum):
    """Lens models: Brown–Conrady pinhole (OpenCV ``k1 k2 p1 p2 k3``) and OpenCV fisheye."""

    BROWN = "brown"
    FISHEYE = "fisheye"


MODEL_CODE = {CameraModel.BROWN: 0, CameraModel.FISHEYE: 1}


@njit(cache=True, inline="always")
def distort(model: int, d: np.ndarray, x: float, y: float) -> tuple[float, float]:
    """Distort normalised image coordinates ``(x, y) = (X/Z, Y/Z)``.

    ``d`` is ``[k1, k2, p1, p2, k3]`` for Brown (model 0) or ``[k1, k2, k3, k4, 0]`` for the
    fisheye (model 1). Numba-compiled so that ortho kernels share it.
    """
    r2 = x * x + y * y
    if model == 0:
        radial = 1.0 + r2 * (d[0] + r2 * (d[1] + r2 * d[4]))
        xd = x * radial + 2.0 * d[2] * x * y + d[3] * (r2 + 2.0 * x * x)
        yd = y * radial + d[2] * (r2 + 2.0 * y * y) + 2.0 * d[3] * x * y
        return xd, yd
    r = np.sqrt(r2)
    if r < 1e-12:
        return x, y
    theta = np.arctan(r)
    t2 = theta * theta
    theta_d = theta * (1.0 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))
    scale = theta_d / r
    return x * scale, y * scale


@njit(cache=True)
def _project_points(model: int, k: np.ndarray, d: np.ndarray, xyz_c: np.ndarray) -> np.ndarray:
    n = xyz_c.shape[1]
    ji = np.empty((2, n))
    for i in range(n):
        z = xyz_c[2, i]
        if z <= 0.0:
            ji[0, i] = np.nan
            ji[1, i] = np.nan
            continue
        xd, yd = distort(model, d, xyz_c[0, i] / z, xyz_c[1, i] / z)
        ji[0, i] = k[0] * xd + k[2]
        ji[1, i] = k[1] * yd + k[3]
    return ji


def check_points(array: np.ndarray, name: str, dims: int) -> np.ndarray:
    """Return ``array`` as float64 (dims, N) or raise ``ValueError`` naming it."""
    array = np.asarray(array, dtype=np.float64)
    if array.ndim != 2 or array.shape[0] != dims:
        raise ValueError(f"'{name}' should be a {dims}xN array, got shape {array.shape}")
    return array


@dataclass(frozen=True)
class Pose:
    """Exterior orientation: camera centre ``C`` (3,) and ``R_wc`` (3, 3) camera → world."""

    C: np.ndarray
    R_wc: np.ndarray

    def to_camera(self, xyz: np.ndarray) -> np.ndarray:
        """World points (3, N) → camera-frame points (3, N)."""
        xyz = check_points(xyz, "xyz", 3)
        return self.R_wc.T @ (xyz - np.reshape(self.C, (3, 1)))

    def to_world(self, xyz_c: np.ndarray) -> np.ndarray:
        """Camera-frame points or directions (3, N) → world points (3, N)."""
        return self.R_wc @ check_points(xyz_c, "xyz_c", 3) + np.reshape(self.C, (3, 1))


@dataclass(frozen=True)
class Camera:
    """Interior orientation in pixels of the photo as decoded: EXIF orientation applied (docs/coordinates.md)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0
    model: CameraModel = field(default=CameraModel.BROWN)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise InputError(f"invalid camera size or focal length: {self}")
        object.__setattr__(self, "model", CameraModel(self.model))

    def gsd(self, height: float) -> float:
        """Ground sample distance (m per pixel) at the image centre of a camera looking straight
        down from ``height`` metres above level ground: the one definition aeromap uses."""
        return height / self.fx

    @property
    def K(self) -> np.ndarray:
        """The 3 × 3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """Distortion as OpenCV wants it for this model (also the layout ``distort`` takes)."""
        if self.model is CameraModel.FISHEYE:
            return np.array([self.k1, self.k2, self.k3, self.k4, 0.0])
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])

    @property
    def model_code(self) -> int:
        return MODEL_CODE[self.model]

    def project(self, xyz: np.ndarray, pose: Pose | None = None) -> np.ndarray:
        """World points (3, N) → pixels ``ji`` (2, N); NaN behind the camera.

        Without ``pose`` the points are taken to be in the camera frame already.
        """
        xyz_c = check_points(xyz, "xyz", 3) if pose is None else pose.to_camera(xyz)
        k = np.array([self.fx, self.fy, self.cx, self.cy])
        return _project_points(self.model_code, k, self.dist_coeffs, np.ascontiguousarray(xyz_c))

    def rays(self, ji: np.ndarray) -> np.ndarray:
        """Pixels ``ji`` (2, N) → unit rays (3, N) in the camera frame."""
        ji = check_points(ji, "ji", 2)
        if self.model is CameraModel.FISHEYE:
            return self._fisheye_rays(ji)
        src = np.ascontiguousarray(ji.T).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        if hasattr(cv2, "undistortPointsIter"):      # OpenCV 4
            xy = cv2.undistortPointsIter(src, self.K, self.dist_coeffs, None, None, criteria)
        else:                                         # OpenCV 5 took the criteria into undistortPoints
            xy = cv2.undistortPoints(src, self.K, self.dist_coeffs, R=None, P=None, criteria=criteria)
        xy = xy.reshape(-1, 2).T
        rays = np.vstack([xy, np.ones(xy.shape[1])])
        return rays / np.linalg.norm(rays, axis=0)

    def _fisheye_rays(self, ji: np.ndarray) -> np.ndarray:
        """Invert θd = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸) by Newton's method (exact at wide angles,
        where ``cv2.fisheye.undistortPoints`` loses pixels)."""
        xd = (ji[0] - self.cx) / self.fx
        yd = (ji[1] - self.cy) / self.fy
        theta_d = np.hypot(xd, yd)
        k = [self.k1, self.k2, self.k3, self.k4]
        theta = theta_d.copy()
        for _ in range(30):
            t2 = theta * theta
            f = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) - theta_d
            df = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
            theta = theta - f / df
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(theta_d > 1e-12, np.sin(theta) / theta_d, 1.0)
        return np.vstack([xd * s, yd * s, np.cos(theta)])

    def scaled(self, factor: float) -> Camera:
        """The same camera for the photo resized by ``factor`` (pixel centres kept)."""
        return replace(
            self, width=round(self.width * factor), height=round(self.height * factor),
            fx=self.fx * factor, fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5, cy=(self.cy + 0.5) * factor - 0.5,
        )

    def to_dict(self) -> dict:
        """JSON-able form used in ``cameras.json``."""
        out = asdict(self)
        out["model"] = self.model.value
        if self.model is CameraModel.BROWN:
            del out["k4"]
        return out

    @classmethod
    def from_dict(cls, data: dict) -> Camera:
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(data) - known
        if unknown:
            raise InputError(f"unknown camera parameters {sorted(unknown)}")
        return cls(**data)

    @classmethod
    def from_exif(
        cls,
        width: int,
        height: int,
        focal_mm: float | None = None,
        focal_35mm: float | None = None,
        model_name: str | None = None,
        focal_plane_x_res_per_mm: float | None = None,
    ) -> Camera:
        """A distortion-free camera from EXIF focal length tags (principal point at the centre).

        The focal length in pixels comes from, in order: the 35 mm equivalent (36 mm across the
        long side), the sensor width of a known drone camera, the focal-plane resolution.
        """
        long_side = max(width, height)
        sensor = SENSOR_WIDTH_MM.get((model_name or "").strip().upper())
        if focal_35mm:
            f_px = focal_35mm / 36.0 * long_side
        elif focal_mm and sensor:
            f_px = focal_mm / sensor * long_side
        elif focal_mm and focal_plane_x_res_per_mm:
            f_px = focal_mm * focal_plane_x_res_per_mm
        else:
            raise InputError(
                f"cannot tell the focal length of camera {model_name!r}: no 35 mm equivalent, "
                "no known sensor width and no focal-plane resolution in EXIF"
            )
        return cls(width, height, f_px, f_px, (width - 1) / 2.0, (height - 1) / 2.0)


def save_cameras(path, crs: str, frames: list[tuple[str, Camera, Pose]]) -> None:
    """Write ``cameras.json`` (the contract in ARCHITECTURE.md): CRS, and per image its pose and camera."""
    images = [
        {"image": name, "center": [float(v) for v in pose.C],
         "R_wc": np.asarray(pose.R_wc, float).tolist(), "camera": camera.to_dict()}
        for name, camera, pose in frames
    ]
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({"crs": crs, "images": images}, indent=1))


def load_cameras(path) -> tuple[str, dict[str, tuple[Camera, Pose]]]:
    """Read ``cameras.json``: the CRS string and ``{image name: (camera, pose)}``."""
    try:
        data = json.loads(Path(path).read_text())
        frames = {
            item["image"]: (
                Camera.from_dict(item["camera"]),
                Pose(np.asarray(item["center"], float), np.asarray(item["R_wc"], float)),
            )
            for item in data["images"]
        }
        return data["crs"], frames
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not a readable cameras.json ({exc})") from exc
