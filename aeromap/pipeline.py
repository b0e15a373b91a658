"""The stages of ``aeromap map``, each reading from and writing to the :class:`Project`.

Quick mode: poses straight from the photos' GPS/IMU tags (or a ``cameras.json``), terrain from a
DEM or a level plane at the take-off height, the nearest-to-nadir mosaic written as a COG.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pyproj import CRS

from aeromap.camera import save_cameras
from aeromap.errors import AeromapError, InputError
from aeromap.geodesy import site_crs
from aeromap.ortho import Frame, orthomosaic, seen_bounds
from aeromap.photos import Rejected, scan
from aeromap.poses import frames_from_file, frames_from_tags, takeoff_height
from aeromap.project import Project
from aeromap.rasters import Grid, write_heights
from aeromap.terrain import Terrain

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]


class Mode(str, enum.Enum):
    """How poses and terrain are obtained."""

    QUICK = "quick"   # tags only (also accepted as "fast")

    @classmethod
    def _missing_(cls, value):
        return cls.QUICK if value == "fast" else None


@dataclass(frozen=True)
class MapConfig:
    """Options of ``aeromap map``."""

    mode: Mode = Mode.QUICK
    resolution: float | None = None     # output pixel size in metres; default: the photos' GSD
    dem: Path | None = None             # terrain heights (any CRS); default: a level plane
    ground_height: float | None = None  # that plane's height, for photos without relative altitude
    cameras: Path | None = None         # poses and cameras from a cameras.json instead of the tags
    feather_px: float = 12.0            # width of the blend across seams, output pixels
    block: int = 1024                   # output window size, pixels (bounds memory)
    cache_mb: float = 1500.0            # decoded photos kept in memory

    def check(self) -> None:
        """Fail before any work if a named input file is missing or an option is out of range."""
        for label, path in (("DEM", self.dem), ("cameras", self.cameras)):
            if path is not None and not Path(path).is_file():
                raise InputError(f"{path}: {label} file not found")
        if self.resolution is not None and self.resolution <= 0:
            raise InputError(f"--resolution must be positive, got {self.resolution}")


# ---------------------------------------------------------------------------------- terrain


def load_terrain(config: MapConfig, crs: CRS, frames: list[Frame], plane_height: float | None) -> Terrain:
    """The DEM of ``config`` in the site CRS, or a level plane at ``plane_height`` under the photos."""
    if config.dem is not None:
        return Terrain.from_dem(config.dem, crs)
    if plane_height is None:
        raise InputError("the photos carry no relative altitude, so the ground height is unknown: "
                         "give --dem FILE or --ground-height METRES")
    centre = np.median([f.pose.C[:2] for f in frames], axis=0)
    return Terrain.level(crs, plane_height, (float(centre[0]), float(centre[1])))


# ------------------------------------------------------------------------------------- run


def run_map(photos_dir, out, config: MapConfig = MapConfig(), progress: Progress | None = None) -> dict:
    """Map the photos in ``photos_dir`` into the folder ``out``; returns the report (also written).

    If a stage fails, ``report.json`` still records the error and the stages that ran.
    """
    config.check()
    project = Project(out)
    try:
        return _run_stages(project, photos_dir, config, progress)
    except AeromapError as exc:
        project.write_report({"error": str(exc)})
        raise


def _run_stages(project: Project, photos_dir, config: MapConfig, progress: Progress | None) -> dict:
    tick = (lambda stage: (lambda i, n: progress(stage, i, n))) if progress else (lambda stage: None)

    with project.stage("photos") as info:
        found = scan(photos_dir, require_gps=True, progress=tick("photos"))
        rejected = list(found.rejected)
        info.update(read=len(found.photos), rejected=len(rejected))
        if not found.photos:
            raise InputError(f"{photos_dir}: none of the photos has a GPS position")

    with project.stage("poses") as info:
        takeoff = takeoff_height(found.photos)
        if config.cameras is not None:
            crs, frames = frames_from_file(found.photos, Path(config.cameras), rejected)
        else:
            crs = site_crs([p.lat for p in found.photos], [p.lon for p in found.photos])
            frames = frames_from_tags(found.photos, crs, takeoff, rejected)
        if not frames:
            raise InputError(f"{photos_dir}: no photo could be placed ({len(rejected)} rejected)")
        info.update(frames=len(frames), source=str(config.cameras or "tags"))

    with project.stage("terrain") as info:
        plane = config.ground_height if config.ground_height is not None else takeoff
        terrain = load_terrain(config, crs, frames, plane)
        grid, gsd = output_grid(frames, terrain, config.resolution)
        dtm_grid = Grid.covering(crs, grid.bounds, max(10 * grid.res, 0.5))
        write_heights(project.dtm, terrain.sample(dtm_grid), dtm_grid)
        info.update(source=str(config.dem or f"level plane at {plane:.2f} m"), dtm_res_m=dtm_grid.res)

    with project.stage("ortho") as info:
        info.update(orthomosaic(frames, grid, terrain, project.orthophoto, gsd, config.feather_px,
                                config.block, tick("ortho"), config.cache_mb))
        unusable = {item["image"] for item in info["unusable"]}
        rejected += [Rejected(item["image"], item["reason"]) for item in info["unusable"]]

    used = [f for f in frames if f.name not in unusable]
    epsg = f"EPSG:{crs.to_epsg()}" if crs.to_epsg() else crs.to_wkt()
    save_cameras(project.cameras, epsg, [(f.name, f.camera, f.pose) for f in used])
    return project.write_report({
        "mode": config.mode.value,
        "crs": epsg,
        "photos_total": len(found.photos) + len(found.rejected),
        "photos_used": len(used),
        "photos_rejected": [{"image": r.image, "reason": r.reason} for r in rejected],
        "reprojection_rms_px": None,
        "gsd_m": gsd,
        "resolution_m": grid.res,
        "extent": list(grid.bounds),
        "size_px": list(grid.shape),
    })


def output_grid(frames: list[Frame], terrain: Terrain, resolution: float | None) -> tuple[Grid, float]:
    """The mosaic's grid (the terrain the photos see) and the photos' median GSD (m)."""
    boxes = np.array([b for f in frames if (b := seen_bounds(f, terrain)) is not None]).reshape(-1, 4)
    if not len(boxes):
        raise InputError("the terrain does not cover the photos (check the DEM's extent and CRS)")
    bounds = (boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(), boxes[:, 3].max())
    z = float(np.nanmedian(terrain.heights))
    gsd = float(np.median([(f.pose.C[2] - z) / f.camera.fx for f in frames]))
    if gsd <= 0:
        raise InputError(f"the cameras are not above the terrain (terrain at {z:.1f} m)")
    return Grid.covering(terrain.grid.crs, bounds, resolution or float(f"{gsd:.2g}")), gsd
