"""orthority (a peer) over a DSM, for the side-by-side true-orthophoto test: one ortho per photo
with orthority's defaults, then the usual mosaic of such orthos, each pixel from the photo
whose camera is nearest in plan (orthority itself has no mosaic and no occlusion masking)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import rasterio
from rasterio.enums import Resampling
from rasterio.vrt import WarpedVRT

from aeromap.camera import Camera, Pose, load_cameras
from aeromap.geodesy import R_wc_to_opk
from aeromap.rasters import Grid, open_rgba


def orthority_camera(camera: Camera, pose: Pose):
    """orthority's OpenCV frame camera for one photo (focal and principal point in pixels:
    ``sensor_size`` = image size)."""
    import orthority as oty

    w, h = camera.width, camera.height
    return oty.camera.create_camera(
        "opencv", (w, h), (camera.fx, camera.fy), sensor_size=(w, h),
        cx=(camera.cx - (w - 1) / 2) / max(w, h), cy=(camera.cy - (h - 1) / 2) / max(w, h),
        xyz=tuple(pose.C), opk=tuple(np.radians(R_wc_to_opk(pose.R_wc))),
        k1=camera.k1, k2=camera.k2, p1=camera.p1, p2=camera.p2, k3=camera.k3)


def nearest_nadir_mosaic(images: Path, cameras: Path, dsm: Path, grid: Grid, out: Path) -> Path:
    """orthority's orthos of every photo in ``cameras`` over ``dsm`` at ``grid``'s resolution,
    mosaicked onto ``grid`` (nearest camera in plan); returns the mosaic's path (RGBA)."""
    import orthority as oty

    out.mkdir(parents=True, exist_ok=True)
    crs, known = load_cameras(cameras)
    e, n = grid.centres()
    mosaic = np.zeros(grid.shape + (3,), np.uint8)
    nearest = np.full(grid.shape, np.inf, np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, (camera, pose) in known.items():
            path = out / f"{Path(name).stem}.tif"
            oty.Ortho(str(images / name), str(dsm), orthority_camera(camera, pose), crs=crs).process(
                str(path), resolution=(grid.res, grid.res), overwrite=True)
            with rasterio.open(path) as src, WarpedVRT(src, crs=grid.crs, transform=grid.transform,
                                                       width=grid.shape[1], height=grid.shape[0],
                                                       resampling=Resampling.bilinear) as vrt:
                rgb = vrt.read(masked=True)
            seen = ~np.ma.getmaskarray(rgb).any(axis=0)
            distance = np.hypot(e[None, :] - pose.C[0], n[:, None] - pose.C[1]).astype(np.float32)
            take = seen & (distance < nearest)
            nearest[take] = distance[take]
            mosaic[take] = np.moveaxis(rgb.filled(0), 0, 2)[take]
    alpha = np.where(np.isfinite(nearest), 255, 0).astype(np.uint8)
    with open_rgba(out / "mosaic.tif", grid, "deflate") as dst:
        dst.write(np.concatenate([np.moveaxis(mosaic, 2, 0), alpha[None]]))
    return out / "mosaic.tif"
