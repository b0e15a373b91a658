"""The stages of ``aeromap map``, each reading from and writing to the :class:`Project`.

Full mode (the default): tie points and a GPS-prior bundle adjustment (:mod:`aeromap.sfm`), a DTM
fitted under the sparse points (or a given DEM), and the seamless mosaic of :mod:`aeromap.mosaic`.
Quick mode: poses straight from the photos' GPS/IMU tags (or a ``cameras.json``), terrain from a
DEM or a level plane at the take-off height, the nearest-to-nadir mosaic.
True mode (true orthophoto): full mode's poses and DTM, then a DSM (``--dsm`` or matched from the
photos, :mod:`aeromap.dsm`) over which every photo's blind spots are ray-traced
(:mod:`aeromap.visibility`) and kept out of the seamless mosaic; what no photo sees stays no-data.

Every stage leaves its artefact in the project; with ``resume`` the finished ones are read back
instead of being run again.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from pyproj import CRS

from aeromap.camera import Pose, load_cameras, save_cameras
from aeromap.control import GCP_SIGMA_H, GCP_SIGMA_V, control_lonlat, read_gcp_list, to_site, with_geo_positions
from aeromap.dsm import DsmConfig, dsm_from_photos
from aeromap.errors import AeromapError, InputError, Interrupted, OutputError, ReconstructionError
from aeromap.execute import Executor, SerialExecutor, make_executor
from aeromap.files import atomic_path, disk_full
from aeromap.frame import Frame, footprint, median_gsd, seen_frames
from aeromap.geodesy import LOCAL_CRS, crs_name, site_crs
from aeromap.mosaic import BlendConfig, blended_mosaic
from aeromap.ortho import orthomosaic
from aeromap.photos import Photo, Rejected, one_survey, scan
from aeromap.poses import frames_from_file, frames_from_tags, takeoff_height
from aeromap.project import Project, digest, file_signature
from aeromap.rasters import Grid, write_heights
from aeromap.sfm import Prior, SfmConfig, reconstruct
from aeromap.terrain import Terrain, fit_dtm
from aeromap.trust import check_dem, distrust, lost_pieces

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]


class Mode(str, enum.Enum):
    """How poses and terrain are obtained."""

    FULL = "full"     # bundle adjustment, fitted DTM, seamlines and multiband blending
    QUICK = "quick"   # tags only (also accepted as "fast")
    TRUE = "true"     # as full, over a DSM, each photo used only where it sees the surface

    @classmethod
    def _missing_(cls, value):
        return cls.QUICK if value == "fast" else None


#: How many times finer than the photos' GSD an output pixel may be.
MAX_OVERSAMPLING = 10


@dataclass(frozen=True, kw_only=True)
class MapConfig:
    """Options of ``aeromap map``."""

    mode: Mode = Mode.FULL
    resolution: float | None = None     # output pixel size in metres; default: the photos' GSD
    dem: Path | None = None             # terrain heights (any CRS); default: a level plane
    dsm: Path | None = None             # surface heights for true mode (any CRS); default: matched
    ground_height: float | None = None  # that plane's height, for photos without relative altitude
    takeoff_height: float | None = None  # the take-off point's height (m) instead of GPS − relative altitude
    cameras: Path | None = None         # poses and cameras from a cameras.json instead of the tags
    feather_px: float = 12.0            # width of the blend across seams, output pixels (quick mode)
    block: int = 1024                   # output window size, pixels (bounds memory)
    cache_mb: float = 1500.0            # decoded photos kept in memory
    sfm: SfmConfig = SfmConfig()        # tie points and adjustment (full mode)
    blend: BlendConfig = BlendConfig()  # seamlines, gains and multiband blending (full mode)
    matching: DsmConfig = DsmConfig()   # the DSM from the photos (true mode without --dsm)
    write_dsm: bool = False             # full mode: also match and write dsm.tif (the mosaic stays on the DTM)
    gcp: Path | None = None             # ground control: ODM's gcp_list.txt
    checkpoints: frozenset[str] | str = frozenset()   # its points measured only ("all": each in turn)
    gcp_accuracy: tuple[float, float] = (GCP_SIGMA_H, GCP_SIGMA_V)   # surveyed, horizontal and vertical, m
    geo: Path | None = None             # photo positions beside the photos: ODM's geo.txt
    scheduler: str | None = None        # where per-photo work runs (see aeromap.execute)
    workers: int | None = None          # how many workers (default: all cores)
    resume: bool = False                # read back the stages a previous run finished

    def check(self) -> None:
        """Fail before any work if a named input file is missing or an option is out of range."""
        for label, path in (("DEM", self.dem), ("DSM", self.dsm), ("cameras", self.cameras), ("GCP", self.gcp),
                            ("geo.txt", self.geo)):
            if path is not None and not Path(path).is_file():
                raise InputError(f"{path}: {label} file not found")
        if self.write_dsm and self.mode is Mode.QUICK:
            raise InputError("--write-dsm needs full mode (quick mode matches no photos)")
        if self.dsm is not None and self.mode is not Mode.TRUE:
            raise InputError("--dsm is for --mode true (an ordinary orthophoto over a DSM leaves ghosts)")
        if (self.gcp or self.checkpoints) and (self.mode is Mode.QUICK or self.cameras is not None):
            raise InputError("--gcp needs full or true mode from the photos (ground control enters the adjustment)")
        if self.checkpoints and self.gcp is None:
            raise InputError("--checkpoints needs --gcp FILE")
        if not all(0 < v < np.inf for v in self.gcp_accuracy):
            raise InputError(f"--gcp-accuracy must be two positive numbers of metres, got {self.gcp_accuracy}")
        if self.resolution is not None and not 0 < self.resolution < np.inf:
            raise InputError(f"--resolution must be positive, got {self.resolution}")
        for option, value in (("--ground-height", self.ground_height), ("--takeoff-height", self.takeoff_height)):
            if value is not None and not np.isfinite(value):
                raise InputError(f"{option} must be a number of metres, got {value}")


# ---------------------------------------------------------------------------------- terrain


def load_terrain(config: MapConfig, crs: CRS, frames: list[Frame], plane_height: float | None,
                 takeoff: float | None = None) -> Terrain:
    """The DEM of ``config`` in the site CRS (checked against the photos: :func:`check_dem`), or a
    level plane at ``plane_height`` under the photos."""
    if config.dem is not None:
        terrain = Terrain.from_dem(config.dem, crs)
        check_dem(terrain, frames, takeoff, config.dem)
        return terrain
    if plane_height is None:
        raise InputError("the photos carry no relative altitude, so the ground height is unknown: "
                         "give --dem FILE or --ground-height METRES")
    centre = np.median([f.pose.C[:2] for f in frames], axis=0)
    return Terrain.level(crs, plane_height, (float(centre[0]), float(centre[1])))


# ------------------------------------------------------------------------------------- run


def run_map(photos_dir, out, config: MapConfig = MapConfig(), progress: Progress | None = None) -> dict:
    """Map the photos in ``photos_dir`` into the folder ``out``; returns the report (also written).

    If a stage fails or is interrupted, ``report.json`` still records the error and the stages
    that ran, the finished stages' artefacts stay for ``resume``, and the error says so.
    """
    config.check()
    check_output_folder(photos_dir, out)
    project = Project(out, resume=config.resume)
    try:
        with _executor(config) as executor:
            report = _run_stages(project, photos_dir, config, executor, progress)
        _write_quality_page(project.root)
        return report
    except KeyboardInterrupt:
        message = f"interrupted in stage {project.current or 'photos'}"
        raise Interrupted(_record_failure(project, message, "run the same command with --resume to go on")) from None
    except OutputError as exc:
        raise OutputError(_record_failure(project, str(exc), "free some space and run the same command with "
                                                             "--resume")) from exc
    except AeromapError as exc:
        _record_failure(project, str(exc))
        raise
    except Exception as exc:                # a full disk where no artefact is written (the COLMAP database)
        if not disk_full(exc, project.root):
            raise
        raise OutputError(_record_failure(project, f"{project.root}: no space left on the device ({exc})",
                                          "free some space and run the same command with --resume")) from exc


def _write_quality_page(out: Path) -> None:
    """``report.html``; a failure there is said, and the map stays."""
    from aeromap.quality_report import write_report_html

    try:
        write_report_html(out)
    except (AeromapError, OSError, ValueError) as exc:
        log.warning("report.html not written: %s", exc)


def check_output_folder(photos_dir, out) -> None:
    """Refuse the photo folder itself as the output folder (its outputs would be taken for
    photos); a folder inside it is fine (photos are not looked for there). An output folder that
    is a file is refused as the :class:`Project` makes it (:func:`~aeromap.files.make_folder`)."""
    if Path(photos_dir).is_dir() and Path(out).resolve() == Path(photos_dir).resolve():
        raise InputError(f"{out}: is the photo folder; give another output folder (a subfolder will do)")


def _record_failure(project: Project, message: str, advice: str = "") -> str:
    """Write ``report.json`` with the error; the message with what was kept and ``advice``."""
    kept = [name for name in project.stages if (project.stage_dir / f"{name}.json").is_file()]
    full = message + (f"; kept: the stages {', '.join(kept)} in {project.root}" if kept else "")
    full += f"; {advice}" if advice and kept else ""
    try:
        project.write_report({"error": full})
    except (AeromapError, OSError) as exc:
        log.warning("report.json not written: %s", exc)
    return full


def _executor(config: MapConfig) -> Executor:
    """Where per-photo work runs. Quick mode sends none out, so it starts no pool or cluster."""
    if config.mode is not Mode.QUICK:
        return make_executor(config.scheduler, config.workers)
    if config.scheduler is not None or config.workers is not None:
        log.warning("quick mode maps in this process: --scheduler and --workers are not used")
    return SerialExecutor()


def _run_stages(project: Project, photos_dir, config: MapConfig, executor: Executor,
                progress: Progress | None) -> dict:
    tick = (lambda stage: (lambda i, n: progress(stage, i, n))) if progress else (lambda stage: None)

    with project.stage("photos") as info:
        by_features = config.mode is not Mode.QUICK and config.cameras is None   # photos without GPS too
        found = one_survey(scan(photos_dir, require_gps=not by_features, progress=tick("photos")), Path(photos_dir))
        rejected = list(found.rejected)
        photos, accuracy = with_geo_positions(found.photos, config.geo) if config.geo else (found.photos, {})
        info.update(read=len(found.photos), rejected=len(rejected), without_gps=sum(not p.has_gps for p in photos))
        if not photos:
            raise InputError(f"{photos_dir}: none of the photos has a GPS position" if not by_features else
                             f"{photos_dir}: no photo can be read")

    with project.stage("poses") as info:
        takeoff = config.takeoff_height if config.takeoff_height is not None else takeoff_height(photos)
        control_file = read_gcp_list(config.gcp, {p.name for p in photos}, *config.gcp_accuracy) if config.gcp else None
        if config.cameras is not None:
            crs, frames = frames_from_file(photos, Path(config.cameras), rejected)
        else:
            crs = choose_crs(photos, control_file)
            tagged = [p for p in photos if p.has_gps]
            frames = frames_from_tags(tagged, crs, takeoff, rejected) + unplaced_frames(
                [p for p in photos if not p.has_gps], rejected)
        if not frames:
            raise InputError(f"{photos_dir}: no photo could be placed ({len(rejected)} rejected)")
        info.update(frames=len(frames), source=str(config.cameras or "tags"))
    control = to_site(control_file, crs, config.checkpoints) if control_file else None
    if not any(p.has_gps for p in photos) and control is None and config.cameras is None:
        log.warning("no photo has a GPS position and no ground control was given: the map is in a local frame, "
                    "not georeferenced%s", "" if config.sfm.flight_height else ", and not to scale (give "
                    "--flight-height METRES)")
    epsg = crs_name(crs)
    inputs = stage_inputs(config, photos)

    points, rms, fallback = None, None, None
    if config.mode is not Mode.QUICK and config.cameras is None:
        priors = {p.name: Prior.of(p, config.sfm, *accuracy.get(p.name, (None, None))) for p in photos if p.has_gps}
        frames, points, adjusted = _adjust(project, inputs["sfm"], frames, priors, config, executor, epsg, takeoff,
                                           progress, control)
        rejected += [Rejected(r["image"], r["reason"]) for r in adjusted["rejected"]]
        rms, fallback = adjusted["reprojection_rms_px"], adjusted.get("fallback")

    terrain, grid, gsd = _terrain(project, inputs["terrain"], config, crs, frames, points, takeoff)
    if config.mode is Mode.TRUE:
        terrain, grid = _surface(project, inputs["dsm"], config, frames, terrain, grid, executor, tick("dsm"), takeoff)
    elif config.write_dsm:                            # full mode (MapConfig.check refuses quick)
        _surface(project, inputs["dsm"], config, frames, terrain, grid, executor, tick("dsm"), takeoff)

    if not project.finished("ortho", inputs["ortho"]):
        with project.stage("ortho", inputs["ortho"]) as info:
            if config.mode is not Mode.QUICK:
                info.update(blended_mosaic(frames, grid, terrain, project.orthophoto, gsd=gsd,
                                           config=replace(config.blend, block=config.block), progress=tick("ortho"),
                                           cache_mb=config.cache_mb, executor=executor,
                                           occlusion=config.mode is Mode.TRUE, unseen_path=project.unseen))
            else:
                info.update(orthomosaic(frames, grid, terrain, project.orthophoto, gsd=gsd,
                                        feather_px=config.feather_px, block=config.block, progress=tick("ortho"),
                                        cache_mb=config.cache_mb))
    unusable = {item["image"]: item["reason"] for item in project.stages["ortho"]["unusable"]}
    rejected += [Rejected(name, reason) for name, reason in unusable.items()]

    used = [f for f in frames if f.name not in unusable]
    save_cameras(project.cameras, epsg, [(f.name, f.camera, f.pose) for f in used])
    occlusion = project.stages["ortho"].get("occlusion")
    return project.write_report({
        "mode": config.mode.value,
        "crs": epsg,
        **_georeferencing(crs, project.stages.get("sfm", {})),
        "photos_total": len(found.photos) + len(found.rejected),
        "photos_used": len(used),
        "photos_rejected": [{"image": r.image, "reason": r.reason} for r in rejected],
        "reprojection_rms_px": rms,
        **({"poses_from_tags": f"the reconstruction is not used: {fallback}"} if fallback else {}),
        "gsd_m": gsd,
        "resolution_m": grid.res,
        "extent": list(grid.bounds),
        "size_px": list(grid.shape),
        **({"occlusion": occlusion} if occlusion else {}),
    })


def choose_crs(photos: list[Photo], control) -> CRS:
    """The map's CRS: the ground control's when it is projected (a national grid, say), else the
    UTM zone of the photos' GPS, else of the ground control; :data:`LOCAL_CRS` with neither."""
    if control is not None and control.crs.is_projected:
        return control.crs
    tagged = [p for p in photos if p.has_gps]
    if tagged:
        return site_crs([p.lat for p in tagged], [p.lon for p in tagged])
    if control is not None:
        lon, lat = control_lonlat(control)
        return site_crs(lat, lon)
    return LOCAL_CRS


def unplaced_frames(photos: list[Photo], rejected: list[Rejected]) -> list[Frame]:
    """Frames of photos without GPS: their cameras from EXIF, a placeholder pose (looking down from
    the origin) that the reconstruction replaces; photos without focal tags go to ``rejected``."""
    frames = []
    for p in photos:
        try:
            frames.append(Frame(p.name, p.path, p.camera(), Pose(np.zeros(3), np.diag([1.0, -1.0, -1.0])),
                                f"{p.make} {p.model}".strip()))
        except InputError as exc:
            rejected.append(Rejected(p.name, str(exc)))
    return frames


def _georeferencing(crs: CRS, sfm: dict) -> dict:
    """What places the map on the Earth, for the report: ``georeferenced``, ``note`` and ``control``."""
    out: dict = {"georeferenced": crs != LOCAL_CRS}
    if crs == LOCAL_CRS:
        scale = "to the scale of --flight-height" if sfm.get("flight_height") else "NOT to scale (no --flight-height)"
        out["note"] = (f"not georeferenced: no photo has a GPS position and no ground control was given; the map is "
                       f"in a local frame, levelled on the sparse points, {scale}, north arbitrary")
    if sfm.get("control"):
        out["control"] = {"crs": crs_name(crs), **sfm["control"]}
    return out


def stage_inputs(config: MapConfig, photos: list[Photo]) -> dict[str, dict]:
    """What the result of each resumable stage depends on: options, input files (see
    :func:`~aeromap.project.file_signature`) and the digest of the stage before it, so that a
    change re-runs every stage from the first one it affects (:meth:`Project.finished`)."""
    stats = sorted((p.name, (st := p.path.stat()).st_size, st.st_mtime_ns) for p in photos)
    poses = {"photos": {"count": len(photos), "digest": digest({"photos": stats})},
             "cameras": file_signature(config.cameras), "takeoff_height": config.takeoff_height,
             "geo": file_signature(config.geo)}
    adjusted = config.mode is not Mode.QUICK and config.cameras is None
    sfm = {"after": digest(poses), "sfm": asdict(config.sfm), "gcp": file_signature(config.gcp),
           "checkpoints": sorted(config.checkpoints) if config.checkpoints != "all" else "all",
           "gcp_accuracy": list(config.gcp_accuracy)}
    terrain = {"after": digest(sfm if adjusted else poses), "dem": file_signature(config.dem),
               "ground_height": config.ground_height,
               # a fitted DTM's cells follow the points; a DEM or plane is written at the output's
               "resolution": None if adjusted and config.dem is None else config.resolution}
    dsm = {"after": digest(terrain), "dsm": file_signature(config.dsm), "matching": asdict(config.matching),
           "resolution": config.resolution}          # a matched DSM covers the mosaic's snapped extent
    mosaic = {"feather_px": config.feather_px} if config.mode is Mode.QUICK else {"blend": asdict(config.blend)}
    ortho = {"after": digest(dsm if config.mode is Mode.TRUE else terrain), "mode": config.mode.value,
             "resolution": config.resolution, "block": config.block, **mosaic}
    return {"sfm": sfm, "terrain": terrain, "dsm": dsm, "ortho": ortho}


def _adjust(project: Project, inputs: dict, frames: list[Frame], priors: dict[str, Prior], config: MapConfig,
            executor: Executor, epsg: str, takeoff: float | None,
            progress: Progress | None, control=None) -> tuple[list[Frame], np.ndarray | None, dict]:
    """The ``sfm`` stage: the adjusted frames, sparse points (3, N) and the stage's report; or,
    when the reconstruction fails or is not trusted (:func:`~aeromap.trust.distrust`), the
    frames from the tags and no points, the reason in the report's ``fallback``."""
    if project.finished("sfm", inputs):
        _, known = load_cameras(project.cameras)
        frames = [replace(f, camera=known[f.name][0], pose=known[f.name][1]) for f in frames if f.name in known]
        points = np.load(project.points) if not project.stages["sfm"].get("fallback") else None
        return frames, points, project.stages["sfm"]
    with project.stage("sfm", inputs) as info:
        try:
            rec = reconstruct(frames, priors, project.sfm_dir, config.sfm, executor, ground=takeoff,
                              progress=progress, control=control)
        except ReconstructionError as exc:
            if len(priors) < len(frames):
                raise InputError(f"{exc}; photos without GPS cannot be placed by their tags") from exc
            reason = str(exc)
        else:
            info.update(rec.report)
            tagged = {f.name: f for f in frames if f.name in priors}
            placed = [f for f in rec.frames if f.name in tagged]
            reason = None                          # ground control is judged by its residuals instead
            if control is None and placed:
                sigma = (float(np.median([p.sigma_h for p in priors.values()])),
                         float(np.median([p.sigma_v for p in priors.values()])))
                reason = distrust(placed, tagged, rec.xyz, sigma, takeoff)
        if reason:
            log.warning("full mode: the reconstruction is not used (%s): every photo is placed by its GPS/IMU "
                        "tags, as in quick mode", reason)
            info.update(fallback=reason, rejected=[], reprojection_rms_px=None)
            chosen, points = frames, None
        else:
            chosen, points = _with_lost_pieces(rec, [f for f in frames if f.name in priors], info), rec.xyz
            with atomic_path(project.points) as tmp, open(tmp, "wb") as fh:
                np.save(fh, points)
        save_cameras(project.cameras, epsg, [(f.name, f.camera, f.pose) for f in chosen])
    return chosen, points, info


def _with_lost_pieces(rec, frames: list[Frame], info: dict) -> list[Frame]:
    """The registered frames and, placed by their tags, the photos of pieces of the block that
    were lost (:func:`~aeromap.trust.lost_pieces`); ``info`` says which."""
    registered = {f.name for f in rec.frames}
    unregistered = [f for f in frames if f.name not in registered]
    lost = lost_pieces(unregistered, rec.frames, float(np.median(rec.xyz[2]))) if unregistered else []
    if lost:
        names = [f.name for f in lost]
        log.warning("%d photos could not be registered and no registered photo sees their ground: placed by their "
                    "tags: %s", len(lost), ", ".join(names[:3]) + (" …" if len(names) > 3 else ""))
        info["placed_by_tags"] = names
        info["rejected"] = [r for r in info["rejected"] if r["image"] not in names]
    return rec.frames + lost


def _terrain(project: Project, inputs: dict, config: MapConfig, crs: CRS, frames: list[Frame], points: np.ndarray | None,
             takeoff: float | None) -> tuple[Terrain, Grid, float]:
    """The ``terrain`` stage: the DEM, the DTM fitted under ``points``, or a level plane; writes
    ``dtm.tif``. Returns the terrain, the mosaic's grid and the photos' GSD."""
    fitted = config.dem is None and points is not None
    plane = config.ground_height if config.ground_height is not None else takeoff
    if project.finished("terrain", inputs):        # a DEM or plane is read again as it was, not from dtm.tif
        terrain = Terrain.from_dem(project.dtm, crs) if fitted else load_terrain(config, crs, frames, plane, takeoff)
        return (terrain, *output_grid(frames, terrain, config.resolution))
    with project.stage("terrain", inputs) as info:
        if fitted:
            fitted_dtm, fit = fitted_terrain(frames, points, crs)
            info.update(source="sparse points", **fit)
            write_heights(project.dtm, fitted_dtm.heights, fitted_dtm.grid)
            terrain = Terrain.from_dem(project.dtm, crs)   # as a resumed run reads it: the same mosaic
            grid, gsd = output_grid(frames, terrain, config.resolution)
        else:
            terrain = load_terrain(config, crs, frames, plane, takeoff)
            grid, gsd = output_grid(frames, terrain, config.resolution)
            dtm_grid = Grid.covering(crs, grid.bounds, max(10 * grid.res, 0.5))
            write_heights(project.dtm, terrain.sample(dtm_grid), dtm_grid)
            info.update(source=str(config.dem or f"level plane at {plane:.2f} m"), dtm_res_m=dtm_grid.res)
    return terrain, grid, gsd


def _surface(project: Project, inputs: dict, config: MapConfig, frames: list[Frame], dtm: Terrain, grid: Grid,
             executor: Executor, progress, takeoff: float | None) -> tuple[Terrain, Grid]:
    """The ``dsm`` stage of true mode: ``--dsm`` reprojected into the site CRS, or a DSM matched
    from the photos over the mosaic's extent (holes filled from ``dtm``); writes ``dsm.tif``.
    Returns the DSM and the mosaic's grid over it."""
    if not project.finished("dsm", inputs):
        with project.stage("dsm", inputs) as info:
            if config.dsm is not None:
                dsm = Terrain.from_dem(config.dsm, grid.crs)
                check_dem(dsm, frames, takeoff, config.dsm)
                info.update(source=str(config.dsm))
            else:
                dsm, matched = dsm_from_photos(frames, dtm, grid.bounds, config.matching, executor, progress)
                info.update(source="matched from the photos", **matched)
            write_heights(project.dsm, dsm.heights, dsm.grid)
            info.update(dsm_res_m=dsm.grid.res, dsm_size_px=list(dsm.grid.shape))
    dsm = Terrain.from_dem(project.dsm, grid.crs)            # as a resumed run reads it: the same mosaic
    grid, _ = output_grid(frames, dsm, grid.res)
    return dsm, grid


def fitted_terrain(frames: list[Frame], points: np.ndarray, crs: CRS) -> tuple[Terrain, dict]:
    """A DTM under the sparse ``points`` (3, N) covering every photo's footprint at their median
    height, its cells about 1.5 × the points' mean spacing (0.5–5 m)."""
    z = float(np.median(points[2]))
    boxes = np.array([footprint(f, z, z) for f in frames])
    bounds = (boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(), boxes[:, 3].max())
    area = (bounds[2] - bounds[0]) * (bounds[3] - bounds[1])
    res = float(np.clip(1.5 * np.sqrt(area / max(points.shape[1], 1)), 0.5, 5.0))
    return fit_dtm(points, crs, round(res, 2), bounds)


def output_grid(frames: list[Frame], terrain: Terrain, resolution: float | None) -> tuple[Grid, float]:
    """The mosaic's grid (the terrain the photos see) and the photos' median GSD (m)."""
    boxes = np.array(seen_frames(frames, terrain)[1]).reshape(-1, 4)
    if not len(boxes):
        raise InputError("the terrain does not cover the photos (check the DEM's extent and CRS)")
    bounds = (boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(), boxes[:, 3].max())
    gsd = median_gsd(frames, terrain)
    if gsd <= 0:
        raise InputError(f"the cameras are not above the terrain (terrain at {terrain.ground_height:.1f} m)")
    if resolution is not None and resolution * MAX_OVERSAMPLING < gsd:
        raise InputError(f"--resolution {resolution:g} m is more than {MAX_OVERSAMPLING} times finer than "
                         f"the photos' GSD ({gsd:.2g} m)")
    return Grid.covering(terrain.grid.crs, bounds, resolution or float(f"{gsd:.2g}")), gsd
