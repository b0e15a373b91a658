"""``OUT/report.html``: one self-contained page on the quality of a finished ``aeromap map``.

:func:`write_report_html` reads the project folder OUT — ``report.json`` (the numbers),
``orthophoto.tif`` and ``dtm.tif`` (decimated to at most :data:`MAX_RASTER_PX` on a side, from
the COG's overviews where there are some: never at full resolution) and ``cameras.json`` (the
adjusted poses) — and writes the page: header, overview map, overlap, reprojection errors,
terrain, ground control, rejected photos, stages. Pictures are matplotlib figures (Agg, at most
:data:`FIGURE_WIDTH_PX` wide) inlined as base64 PNG, the CSS is inline, there is no script and no
URL: the file opens offline from the file system.

Frames: map coordinates are the site CRS's (E, N, up; metres), as ``report.json``'s ``extent``
and ``cameras.json``'s centres; raster arrays are (rows, cols), north up, row 0 at the top.

A section whose keys the project lacks (ground control, per-photo errors of an older run, …)
says so in one sentence; only ``report.json`` and ``orthophoto.tif`` are required.
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import BoundaryNorm, LightSource, Normalize
from matplotlib.figure import Figure
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError, ProjError
from rasterio.enums import Resampling
from rasterio.transform import Affine

from aeromap.camera import Camera, Pose, load_cameras
from aeromap.errors import InputError
from aeromap.files import write_text

log = logging.getLogger(__name__)

#: The page's name in the project folder.
REPORT_HTML = "report.html"
#: Rasters are read decimated to at most this many pixels on their long side.
MAX_RASTER_PX = 1000
#: Figures: this wide (pixels) at :data:`DPI`.
FIGURE_WIDTH_PX = 960
DPI = 100
#: Cells on the long side of the overlap grid.
OVERLAP_CELLS = 200
#: Ground seen by fewer photos than this is marked in the overlap map.
MIN_PHOTOS = 3
#: The overlap colour scale stops here ("12+").
OVERLAP_TOP = 12
#: The longest residual arrow is drawn about this share of the map's long side.
ARROW_SHARE = 0.12

Cameras = dict[str, tuple[Camera, Pose]]


# ------------------------------------------------------------------------------- the project


@dataclass(frozen=True)
class Finished:
    """A finished project folder as the report reads it."""

    root: Path
    report: dict           #: report.json
    cameras: Cameras       #: cameras.json's {image: (camera, pose)}; empty if it is missing

    ortho = property(lambda self: self.root / "orthophoto.tif")
    dtm = property(lambda self: self.root / "dtm.tif")

    @property
    def sfm(self) -> dict:
        """The ``sfm`` stage's report (empty in quick mode)."""
        return self.report.get("stages", {}).get("sfm") or {}

    @property
    def georeferenced(self) -> bool:
        """False for a map in a local frame (report.json's ``georeferenced``; absent: true)."""
        return bool(self.report.get("georeferenced", True))


def load_finished(out: str | Path) -> Finished:
    """Read the folder ``out`` of a finished ``aeromap map``; :class:`InputError` naming it if it
    has no readable ``report.json`` or no ``orthophoto.tif``."""
    root = Path(out)
    path = root / "report.json"
    if not root.is_dir():
        raise InputError(f"{root}: no such folder")
    if not path.is_file():
        raise InputError(f"{root}: no report.json: not the output folder of a finished aeromap map")
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable report ({exc})") from exc
    if not isinstance(report, dict):
        raise InputError(f"{path}: not a readable report (not a JSON object)")
    if not (root / "orthophoto.tif").is_file():
        why = f" (the run failed: {report['error']})" if "error" in report else ""
        raise InputError(f"{root}: no orthophoto.tif: not the output folder of a finished aeromap map{why}")
    cameras: Cameras = {}
    if (root / "cameras.json").is_file():
        try:
            cameras = load_cameras(root / "cameras.json")[1]
        except InputError as exc:
            log.warning("report: cameras.json not used: %s", exc)
    return Finished(root, report, cameras)


def write_report_html(out: str | Path) -> Path:
    """Write ``OUT/report.html`` (atomically) from the finished project in ``out``; its path."""
    project = load_finished(out)
    path = project.root / REPORT_HTML
    write_text(path, report_page(project))
    return path


def report_page(project: Finished) -> str:
    """The whole page: the sections in order, each an HTML fragment."""
    sections = [_header(project), _overview_section(project), _overlap_section(project),
                _reprojection_section(project), _terrain_section(project), _control_section(project),
                _rejected_section(project), _stages_section(project)]
    title = f"aeromap quality report: {project.root.resolve().name}"
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">\n'
            f"<title>{_e(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
            + "\n".join(sections) + "\n</body>\n</html>\n")


_CSS = """
body { font: 15px/1.45 system-ui, sans-serif; color: #222; max-width: 1000px; margin: 1.5em auto; padding: 0 1em; }
h1 { font-size: 1.6em; margin-bottom: .2em; } h2 { border-bottom: 1px solid #ccc; margin-top: 2em; }
.note { background: #fff3cd; border: 1px solid #e0b000; padding: .6em .9em; font-weight: 600; }
.error { background: #f8d7da; border-color: #c00; }
dl.facts { display: grid; grid-template-columns: max-content auto; gap: .15em 1.2em; }
dl.facts dt { color: #555; } dl.facts dd { margin: 0; }
table { border-collapse: collapse; margin: .6em 0; }
th, td { border: 1px solid #ccc; padding: .2em .6em; text-align: left; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
img { max-width: 100%; height: auto; display: block; margin: .6em 0; }
.absent { color: #666; font-style: italic; }
code { font-size: .9em; }
"""


# ------------------------------------------------------------------------------------ helpers


def _e(value) -> str:
    """``value`` as escaped HTML text."""
    return html.escape(str(value))


def f3(value) -> str:
    """A number as the report's tables show it: ``f"{v:.3f}"``, "–" if absent."""
    return "–" if value is None else f"{value:.3f}"


def _absent(sentence: str) -> str:
    return f'<p class="absent">{_e(sentence)}</p>'


def _figure(height_px: float, ncols: int = 1, **kwargs) -> tuple[Figure, list]:
    """A figure :data:`FIGURE_WIDTH_PX` wide and ``height_px`` high (Agg canvas), and its axes."""
    fig = Figure(figsize=(FIGURE_WIDTH_PX / DPI, height_px / DPI), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols, squeeze=False, **kwargs)[0]
    return fig, list(axes)


def png_img(fig: Figure, alt: str) -> str:
    """``fig`` as an ``<img>`` with the PNG inline (base64 ``data:`` URI)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI, bbox_inches="tight", pad_inches=0.1)   # keys above the axes too
    data = base64.b64encode(buffer.getvalue()).decode("ascii")
    return f'<img src="data:image/png;base64,{data}" alt="{_e(alt)}">'


def nice_floor(x: float) -> float:
    """The largest of 1, 2 or 5 × 10^k not above ``x`` (> 0)."""
    k = math.floor(math.log10(x))
    return max(m * 10.0**k for m in (1, 2, 5) if m * 10.0**k <= x * (1 + 1e-9))


def arrow_scale(lengths_m: np.ndarray, span_m: float, share: float = ARROW_SHARE) -> tuple[float, float]:
    """How to draw residual arrows of ``lengths_m`` (N,) on a map ``span_m`` across:
    ``(exaggeration, key_m)``, the longest about ``share`` of the span (a round factor, at least 1)
    and a round key length not above the longest."""
    lengths = np.asarray(lengths_m, float)
    longest = float(np.max(lengths[np.isfinite(lengths)], initial=0.0))
    if longest <= 0:
        return 1.0, 1.0
    return max(1.0, nice_floor(share * span_m / longest)), nice_floor(longest)


def read_decimated(path: Path, max_px: int = MAX_RASTER_PX,
                   resampling: Resampling = Resampling.average) -> tuple[np.ma.MaskedArray, Affine]:
    """All bands of the raster at ``path`` shrunk by a whole factor to at most ``max_px`` on the
    long side (GDAL takes its overviews): (bands, rows, cols), masked where no data, and the
    transform of that decimated grid (same CRS)."""
    with rasterio.open(path) as src:
        step = max(1, math.ceil(max(src.width, src.height) / max_px))
        shape = (src.count, math.ceil(src.height / step), math.ceil(src.width / step))
        data = src.read(out_shape=shape, masked=True, resampling=resampling)
        transform = src.transform @ Affine.scale(src.width / shape[2], src.height / shape[1])
    return data, transform


def _extent(transform: Affine, shape: tuple[int, int]) -> tuple[float, float, float, float]:
    """imshow's ``extent`` (left, right, bottom, top) of a north-up array of ``shape`` (rows, cols)."""
    return (transform.c, transform.c + shape[1] * transform.a, transform.f + shape[0] * transform.e, transform.f)


def _axis_labels(ax, project: Finished) -> None:
    """Map axes in the CRS's metres, plain numbers."""
    x, y = ("E", "N") if project.georeferenced else ("x", "y")
    ax.set_xlabel(f"{x} (m)")
    ax.set_ylabel(f"{y} (m)")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.set_aspect("equal")


def _map_height(width_m: float, height_m: float, extra_px: float = 120) -> float:
    """Height (px) of a map figure :data:`FIGURE_WIDTH_PX` wide of ground ``width_m`` × ``height_m``."""
    return float(np.clip(FIGURE_WIDTH_PX * 0.8 * height_m / max(width_m, 1e-9) + extra_px, 300, 1100))


# ------------------------------------------------------------------------------------ header


def crs_label(crs: str) -> str:
    """A short name of the CRS text (an "EPSG:…" code as is, a WKT by its name)."""
    if len(crs) < 40:
        return crs
    try:
        return CRS.from_user_input(crs).name
    except CRSError:
        return crs[:40] + "…"


def _header(project: Finished) -> str:
    r = project.report
    crs = str(r.get("crs") or "unknown")
    crs_html = _e(crs_label(crs)) + (f"<details><summary>WKT</summary><code>{_e(crs)}</code></details>"
                                     if crs_label(crs) != crs else "")
    rms = r.get("reprojection_rms_px")
    gsd = r.get("gsd_m")
    facts = [("project", f"<code>{_e(project.root.resolve())}</code>"), ("mode", _e(r.get("mode", "–"))),
             ("CRS", crs_html), ("photos used", _e(f"{r.get('photos_used', '–')} of {r.get('photos_total', '–')}")),
             ("GSD", _e(f"{gsd * 100:.2f} cm" if gsd else "–")),
             ("resolution", _e(f"{r['resolution_m'] * 100:.2f} cm" if r.get("resolution_m") else "–")),
             ("reprojection RMS", _e(f"{rms:.3f} px" if rms is not None else "– (no bundle adjustment)"))]
    if "extent" in r:
        xmin, ymin, xmax, ymax = r["extent"]
        facts.append(("extent", _e(f"{xmax - xmin:.1f} m × {ymax - ymin:.1f} m")))
    if gps := project.sfm.get("gps_residual_rms_m"):
        facts.append(("GPS residual RMS", _e("E {:.2f}, N {:.2f}, up {:.2f} m".format(*gps))))
    notes = []
    if "note" in r:
        notes.append(f'<p class="note" id="note">{_e(r["note"])}</p>')
    elif not project.georeferenced:
        notes.append('<p class="note" id="note">Not georeferenced: the map is in a local frame.</p>')
    if "poses_from_tags" in r:
        notes.append(f'<p class="note">{_e(r["poses_from_tags"])}</p>')
    if "error" in r:
        notes.append(f'<p class="note error">The run failed: {_e(r["error"])}</p>')
    rows = "".join(f"<dt>{k}</dt><dd>{v}</dd>" for k, v in facts)
    return ('<header id="header">\n<h1>aeromap quality report</h1>\n' + "".join(notes)
            + f'\n<dl class="facts">{rows}</dl>\n</header>')


# ---------------------------------------------------------------------------------- overview


@dataclass(frozen=True)
class ControlPoint:
    """A ground control or check point as drawn: position (E, N) in the site CRS."""

    name: str
    role: str
    xy: tuple[float, float]
    residual: tuple[float, float, float] | None   #: dx, dy, dz (m)


def to_site_xy(xy: np.ndarray, crs_from: str | None, crs_to: str | None) -> np.ndarray:
    """Points ``xy`` (N, 2) from ``crs_from`` into ``crs_to`` (x = easting or longitude); as they
    are if either CRS is missing or unknown, or they are the same."""
    if not crs_from or not crs_to or crs_from == crs_to or not len(xy):
        return xy
    try:
        a, b = CRS.from_user_input(crs_from), CRS.from_user_input(crs_to)
        if a == b:
            return xy
        x, y = Transformer.from_crs(a, b, always_xy=True).transform(xy[:, 0], xy[:, 1], errcheck=True)
    except (CRSError, ProjError) as exc:
        log.warning("report: ground control drawn in its own coordinates (%s to %s: %s)", crs_from, crs_to, exc)
        return xy
    return np.column_stack([x, y])


def control_points(project: Finished) -> list[ControlPoint]:
    """The ground control of ``report.json`` (empty if none), placed in the site CRS."""
    control = project.report.get("control") or {}
    points = [p for p in control.get("points", []) if p.get("surveyed") is not None]
    xy = np.array([p["surveyed"][:2] for p in points], float).reshape(-1, 2)
    xy = to_site_xy(xy, control.get("crs"), project.report.get("crs"))
    return [ControlPoint(str(p["name"]), str(p.get("role", "gcp")), (float(x), float(y)),
                         tuple(p["residual"]) if p.get("residual") is not None else None)
            for p, (x, y) in zip(points, xy)]


def gps_residuals(project: Finished) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres (N, 2) of the photos with a GPS residual and the residuals (N, 3): adjusted
    centre − GPS tag position, E, N, up (m). Empty without ``stages.sfm.photos``."""
    centres, residuals = [], []
    for photo in project.sfm.get("photos") or []:
        residual = photo.get("gps_residual_m")
        if residual is not None and photo.get("image") in project.cameras:
            centres.append(project.cameras[photo["image"]][1].C[:2])
            residuals.append(residual)
    return np.reshape(centres, (-1, 2)), np.reshape(np.asarray(residuals, float), (-1, 3))


def _quiver(ax, xy: np.ndarray, dxy: np.ndarray, color: str, what: str, key_y: float) -> str:
    """Residual arrows ``dxy`` (N, 2, m) at ``xy`` (N, 2) on a map whose limits are set,
    exaggerated, with a key at the top right (``key_y`` in axes fractions); the caption's words."""
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    exaggeration, key = arrow_scale(np.hypot(dxy[:, 0], dxy[:, 1]), max(x1 - x0, y1 - y0))
    arrows = ax.quiver(xy[:, 0], xy[:, 1], dxy[:, 0], dxy[:, 1], angles="xy", scale_units="xy",
                       scale=1 / exaggeration, color=color, width=0.003, zorder=4)
    tail = 0.97 - key * exaggeration / (x1 - x0)          # the key's arrow ends inside the axes
    label = ax.quiverkey(arrows, tail, key_y, key, f"{what}: {key:g} m (× {exaggeration:g})", labelpos="W",
                         coordinates="axes", color=color, labelcolor=color, fontproperties={"size": 9}, zorder=7)
    label.text.set_bbox({"boxstyle": "round,pad=0.2", "fc": "white", "ec": "none", "alpha": 0.85})
    return f"{what} arrows drawn {exaggeration:g} times their length (the key: {key:g} m)"


def _overview_section(project: Finished) -> str:
    at, residual = gps_residuals(project)
    gcps = control_points(project)
    fig, captions = _overview_figure(project, at, residual, gcps)
    img = png_img(fig, "the orthophoto with the cameras and the ground control")
    sentences = []
    if not project.cameras:
        sentences.append("No cameras.json: the camera positions are not shown.")
    if not len(at):
        sentences.append("The adjustment reported no GPS residual per photo.")
    if not gcps:
        sentences.append("No ground control was given.")
    caption = "; ".join(c for c in captions if c)
    return (f'<section id="overview">\n<h2>Overview</h2>\n{img}\n'
            + (f"<p>{_e(caption[0].upper() + caption[1:])}.</p>" if caption else "")
            + "".join(_absent(s) for s in sentences) + "\n</section>")


def _overview_figure(project: Finished, at: np.ndarray, residual: np.ndarray,
                     gcps: list[ControlPoint]) -> tuple[Figure, list[str]]:
    """The orthophoto (decimated), the camera centres, the GPS residuals ``residual`` (N, 3) of the
    cameras at ``at`` (N, 2) and the ground control; the figure and the caption's parts."""
    data, transform = read_decimated(project.ortho)
    ext = _extent(transform, data.shape[1:])
    centres = np.array([pose.C[:2] for _, pose in project.cameras.values()]).reshape(-1, 2)
    xs = [ext[0], ext[1], *centres[:, 0], *(p.xy[0] for p in gcps)]
    ys = [ext[2], ext[3], *centres[:, 1], *(p.xy[1] for p in gcps)]
    margin = 0.03 * max(max(xs) - min(xs), max(ys) - min(ys))
    fig, (ax,) = _figure(_map_height(max(xs) - min(xs), max(ys) - min(ys)))
    ax.imshow(_display_rgba(data), extent=ext, interpolation="antialiased", zorder=1)
    ax.set_facecolor("#e8e8e8")
    ax.set_xlim(min(xs) - margin, max(xs) + margin)
    ax.set_ylim(min(ys) - margin, max(ys) + margin)
    _axis_labels(ax, project)
    captions = []
    if len(centres):
        ax.scatter(centres[:, 0], centres[:, 1], s=12, c="#1f77b4", edgecolors="white", linewidths=0.5,
                   zorder=3, label="camera centres")
    if len(at):
        captions.append(_quiver(ax, at, residual[:, :2], "#1f77b4", "GPS residual", 0.97))
    captions.append(_draw_control(ax, gcps))
    if len(centres) or gcps:
        ax.legend(loc="lower left", fontsize=8, framealpha=0.8)
    return fig, captions


def _display_rgba(data: np.ma.MaskedArray) -> np.ndarray:
    """An orthophoto (bands, rows, cols) uint8 as an RGBA image (rows, cols, 4), transparent where
    its alpha (or mask) says no data."""
    rgb = np.ma.filled(data[:3] if data.shape[0] >= 3 else np.repeat(data[:1], 3, axis=0), 0)
    alpha = data[3].filled(0) if data.shape[0] >= 4 else np.where(np.ma.getmaskarray(data).any(axis=0), 0, 255)
    return np.dstack([*rgb, alpha]).astype(np.uint8)


def _draw_control(ax, gcps: list[ControlPoint]) -> str:
    """Ground control points (triangles) and check points (circles), labelled, with their
    horizontal residual arrows; the caption's words (empty if none)."""
    if not gcps:
        return ""
    styles = {"gcp": ("^", "#d62728", "ground control points"), "check": ("o", "#ff7f0e", "check points")}
    for role, (marker, color, label) in styles.items():
        xy = np.array([p.xy for p in gcps if p.role == role]).reshape(-1, 2)
        if len(xy):
            ax.scatter(xy[:, 0], xy[:, 1], marker=marker, s=60, c=color, edgecolors="black", linewidths=0.8,
                       zorder=5, label=label)
    for p in gcps:
        ax.annotate(p.name, p.xy, xytext=(5, 5), textcoords="offset points", fontsize=8, zorder=6,
                    bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.7})
    with_residual = [p for p in gcps if p.residual is not None]
    if not with_residual:
        return "the control points have no residual"
    xy = np.array([p.xy for p in with_residual])
    dxy = np.array([p.residual[:2] for p in with_residual], float)
    return _quiver(ax, xy, dxy, "#d62728", "control residual", 0.93)


# ---------------------------------------------------------------------------------- overlap


@dataclass(frozen=True)
class Overlap:
    """How many photos see each cell of a coarse grid over the map's extent."""

    counts: np.ndarray                            #: (rows, cols) int, north up
    transform: Affine                             #: of the cells, site CRS
    seen: np.ndarray                              #: (rows, cols) bool: inside the map (seen at all)

    def share_under(self, n: int = MIN_PHOTOS) -> float:
        """The share of the mapped ground (cells seen by at least one photo) seen by fewer than ``n``."""
        seen = int(self.seen.sum())
        return float(((self.counts < n) & self.seen).sum() / seen) if seen else 0.0


def overlap_grid(extent: list[float], cells: int = OVERLAP_CELLS) -> tuple[Affine, tuple[int, int]]:
    """A grid of square cells, ``cells`` on the long side of ``extent`` (xmin, ymin, xmax, ymax):
    its transform and shape (rows, cols)."""
    xmin, ymin, xmax, ymax = extent
    res = max(xmax - xmin, ymax - ymin) / cells
    shape = (max(1, math.ceil((ymax - ymin) / res)), max(1, math.ceil((xmax - xmin) / res)))
    return Affine(res, 0.0, xmin, 0.0, -res, ymax), shape


def cell_centres(transform: Affine, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """E and N (rows, cols) of the cell centres of a north-up grid."""
    cols, rows = np.meshgrid(np.arange(shape[1]) + 0.5, np.arange(shape[0]) + 0.5)
    return transform.c + cols * transform.a, transform.f + rows * transform.e


def sample_heights(dtm: Path, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Heights of ``dtm`` (read decimated) at the points ``x``, ``y`` (any shape, its CRS),
    nearest cell; outside it or on no-data, the median height. NaN if it holds no height."""
    data, transform = read_decimated(dtm)
    band = data[0]
    inverse = ~transform
    col = np.floor(inverse.a * x + inverse.b * y + inverse.c).astype(int)
    row = np.floor(inverse.d * x + inverse.e * y + inverse.f).astype(int)
    inside = (row >= 0) & (row < band.shape[0]) & (col >= 0) & (col < band.shape[1])
    valid = band.compressed()
    fill = float(np.median(valid)) if valid.size else np.nan
    z = np.full(np.shape(x), fill)
    picked = band[row[inside], col[inside]]
    z[inside] = np.ma.filled(picked.astype(float), fill)
    return z


def count_views(cameras: Cameras, xyz: np.ndarray) -> np.ndarray:
    """How many of ``cameras`` see each world point of ``xyz`` (3, N): in front of the camera
    (z > 0 in its frame) and inside the photo. Returns (N,) int."""
    counts = np.zeros(xyz.shape[1], int)
    for camera, pose in cameras.values():
        xyz_c = pose.R_wc.T @ (xyz - np.reshape(pose.C, (3, 1)))
        ji = camera.project(xyz_c)              # already in the camera frame; NaN behind it
        with np.errstate(invalid="ignore"):
            counts += ((xyz_c[2] > 0) & (ji[0] >= -0.5) & (ji[0] < camera.width - 0.5)
                       & (ji[1] >= -0.5) & (ji[1] < camera.height - 0.5))
    return counts


def overlap_counts(cameras: Cameras, dtm: Path, extent: list[float], cells: int = OVERLAP_CELLS) -> Overlap:
    """The :class:`Overlap` of ``cameras`` on the ground of ``dtm`` over ``extent`` (site CRS)."""
    transform, shape = overlap_grid(extent, cells)
    x, y = cell_centres(transform, shape)
    z = sample_heights(dtm, x, y)
    counts = count_views(cameras, np.vstack([x.ravel(), y.ravel(), z.ravel()])).reshape(shape)
    return Overlap(counts, transform, counts > 0)


def _overlap_section(project: Finished) -> str:
    missing = [name for name, ok in (("cameras.json", project.cameras), ("dtm.tif", project.dtm.is_file()),
                                     ("the extent in report.json", "extent" in project.report)) if not ok]
    if missing:
        return ('<section id="overlap">\n<h2>Overlap</h2>\n'
                + _absent(f"Not computed: no {' and no '.join(missing)}.") + "\n</section>")
    overlap = overlap_counts(project.cameras, project.dtm, project.report["extent"])
    if not overlap.seen.any():
        return ('<section id="overlap">\n<h2>Overlap</h2>\n'
                + _absent("No camera of cameras.json sees the ground of dtm.tif within the extent.") + "\n</section>")
    share = overlap.share_under()
    img = png_img(_overlap_figure(project, overlap), "how many photos see each point of the ground")
    median = float(np.median(overlap.counts[overlap.seen]))
    return (f'<section id="overlap">\n<h2>Overlap</h2>\n{img}\n'
            f'<p>Of the mapped ground (seen by at least one photo), '
            f'<strong id="overlap-under" data-share="{share:.4f}">{share:.1%}</strong> is seen by fewer than '
            f"{MIN_PHOTOS} photos (hatched, red outline); the median is {median:g} photos. "
            f"Cells of {overlap.transform.a:.2f} m, on the DTM's heights.</p>\n</section>")


def _overlap_figure(project: Finished, overlap: Overlap) -> Figure:
    rows, cols = overlap.counts.shape
    res = overlap.transform.a
    fig, (ax,) = _figure(_map_height(cols * res, rows * res))
    top = max(MIN_PHOTOS + 1, min(int(overlap.counts.max()), OVERLAP_TOP))
    cmap = colormaps["viridis"].resampled(top).with_extremes(bad="#e8e8e8")
    norm = BoundaryNorm(np.arange(0.5, top + 1), cmap.N)
    shown = np.ma.masked_where(~overlap.seen, np.minimum(overlap.counts, top))
    ext = _extent(overlap.transform, overlap.counts.shape)
    image = ax.imshow(shown, extent=ext, cmap=cmap, norm=norm, interpolation="nearest")
    ax.set_facecolor("#e8e8e8")
    x, y = cell_centres(overlap.transform, overlap.counts.shape)
    thin = ((overlap.counts < MIN_PHOTOS) & overlap.seen).astype(float)
    if thin.any():
        ax.contourf(x, y, thin, levels=[0.5, 1.5], colors="none", hatches=["///"])
        ax.contour(x, y, thin, levels=[0.5], colors="red", linewidths=1.2)
    bar = fig.colorbar(image, ax=ax, ticks=range(1, top + 1), shrink=0.8)
    if overlap.counts.max() > top:
        bar.ax.set_yticklabels([*map(str, range(1, top)), f"{top}+"])
    bar.set_label("photos seeing the ground")
    _axis_labels(ax, project)
    return fig


# ---------------------------------------------------------------------------- reprojection


def _reprojection_section(project: Finished) -> str:
    parts = []
    photos = [p for p in project.sfm.get("photos") or [] if p.get("reprojection_rms_px") is not None]
    if photos:
        parts.append(png_img(_per_photo_figure(photos), "reprojection error per photo"))
        worst = max(photos, key=lambda p: p["reprojection_rms_px"])
        values = [p["reprojection_rms_px"] for p in photos]
        parts.append(f"<p>Per photo: median {np.median(values):.3f} px, the largest "
                     f"{worst['reprojection_rms_px']:.3f} px ({_e(worst['image'])}).</p>")
    elif project.report.get("mode") == "quick":
        parts.append(_absent("Quick mode: no bundle adjustment, so no reprojection error."))
    else:
        parts.append(_absent("The adjustment reported no reprojection error per photo."))
    histogram = project.sfm.get("residual_histogram")
    if histogram and histogram.get("counts"):
        parts.append(png_img(_histogram_figure(histogram), "histogram of the tie points' reprojection errors"))
    elif project.report.get("mode") != "quick":
        parts.append(_absent("The adjustment reported no histogram of the tie points' errors."))
    return '<section id="reprojection">\n<h2>Reprojection error</h2>\n' + "\n".join(parts) + "\n</section>"


def _per_photo_figure(photos: list[dict]) -> Figure:
    """RMS reprojection error of each photo, bars in the order of the photos' names (the flight's)."""
    photos = sorted(photos, key=lambda p: p["image"])
    values = np.array([p["reprojection_rms_px"] for p in photos], float)
    fig, (ax,) = _figure(360)
    ax.bar(np.arange(len(values)), values, color="#1f77b4", width=0.8)
    ax.axhline(float(np.median(values)), color="black", linestyle="--", linewidth=1, label="median")
    step = max(1, math.ceil(len(values) / 50))
    ax.set_xticks(np.arange(0, len(values), step), [p["image"] for p in photos][::step], rotation=90, fontsize=7)
    ax.set_xlim(-0.6, len(values) - 0.4)
    ax.set_ylabel("RMS reprojection error (px)")
    ax.legend(loc="upper right", fontsize=8)
    return fig


def _histogram_figure(histogram: dict) -> Figure:
    """The tie points' reprojection errors: ``edges`` (n + 1,) px and ``counts`` (n,)."""
    edges, counts = np.asarray(histogram["edges"], float), np.asarray(histogram["counts"], float)
    fig, (ax,) = _figure(300)
    ax.stairs(counts, edges, fill=True, color="#1f77b4")
    ax.set_xlabel("reprojection error of a tie-point observation (px)")
    ax.set_ylabel("observations")
    ax.set_xlim(edges[0], edges[-1])
    return fig


# -------------------------------------------------------------------------------- terrain


def _terrain_section(project: Finished) -> str:
    if not project.dtm.is_file():
        return '<section id="terrain">\n<h2>Terrain</h2>\n' + _absent("No dtm.tif.") + "\n</section>"
    data, transform = read_decimated(project.dtm)
    z = data[0].astype(float)
    if z.count() == 0:
        return '<section id="terrain">\n<h2>Terrain</h2>\n' + _absent("dtm.tif holds no height.") + "\n</section>"
    source = project.report.get("stages", {}).get("terrain", {}).get("source")
    exaggeration = relief_exaggeration(z, transform)
    img = png_img(_terrain_figure(project, z, transform, exaggeration), "hillshade of the DTM")
    heights = f"heights {z.min():.2f} to {z.max():.2f} m" if z.max() > z.min() else f"level at {z.min():.2f} m"
    return (f'<section id="terrain">\n<h2>Terrain</h2>\n{img}\n'
            f"<p>The DTM (dtm.tif, cells of {abs(transform.a):.2f} m): {heights}"
            + (f", from {_e(source)}" if source else "")
            + (f"; the shading exaggerates the relief {exaggeration:g} times" if exaggeration > 1 else "")
            + ".</p>\n</section>")


def relief_exaggeration(z: np.ma.MaskedArray, transform: Affine) -> float:
    """A round vertical exaggeration (1–10) for the hillshade of heights ``z`` (rows, cols) so
    that gentle relief still shows: its range about a twentieth of the map's long side."""
    relief = float(z.max() - z.min())
    span = max(z.shape[0] * abs(transform.e), z.shape[1] * abs(transform.a))
    return float(np.clip(nice_floor(span / 20 / relief), 1, 10)) if relief > 0 else 1.0


def _terrain_figure(project: Finished, z: np.ma.MaskedArray, transform: Affine, exaggeration: float) -> Figure:
    """Hillshade of heights ``z`` (rows, cols, masked where unknown), coloured by height."""
    lo, hi = float(z.min()), float(z.max())
    norm = Normalize(lo, hi if hi > lo else lo + 1)
    cmap = colormaps["terrain"]
    res_x, res_y = abs(transform.a), abs(transform.e)
    shaded = LightSource(azdeg=315, altdeg=45).shade(z.filled(float(np.ma.median(z))), cmap=cmap, norm=norm,
                                                     blend_mode="soft", vert_exag=exaggeration, dx=res_x, dy=res_y)
    shaded[..., 3] = np.where(np.ma.getmaskarray(z), 0.0, 1.0)
    rows, cols = z.shape
    fig, (ax,) = _figure(_map_height(cols * res_x, rows * res_y))
    ax.imshow(shaded, extent=_extent(transform, z.shape), interpolation="antialiased")
    bar = fig.colorbar(ScalarMappable(norm, cmap), ax=ax, shrink=0.8)
    bar.set_label("height (m)")
    _axis_labels(ax, project)
    return fig


# ------------------------------------------------------------------------------ ground control


def _control_section(project: Finished) -> str:
    control = project.report.get("control")
    if not control:
        return '<section id="ground-control">\n<h2>Ground control</h2>\n' + _absent("No ground control was given.") \
            + "\n</section>"
    parts = [control_table(control.get("points", [])), rmse_table(control.get("rmse_m", {}))]
    if (scale := control.get("pixel_scale")) is not None:
        parts.append(f"<p>Pixel scale of the measured image coordinates: {scale:g}.</p>")
    if messages := control.get("messages"):
        parts.append('<ul id="control-messages">' + "".join(f"<li>{_e(m)}</li>" for m in messages) + "</ul>")
    return '<section id="ground-control">\n<h2>Ground control</h2>\n' + "\n".join(parts) + "\n</section>"


def control_table(points: list[dict]) -> str:
    """``<table id="control">``: a row per point (``data-name``, ``data-role``): residual X, Y, Z
    and horizontal (m, ``f"{v:.3f}"``), observations and the dropped ones."""
    head = ("<tr><th>point</th><th>role</th><th>residual X (m)</th><th>residual Y (m)</th><th>residual Z (m)</th>"
            "<th>horizontal (m)</th><th>observations</th><th>dropped observations</th></tr>")
    rows = []
    for p in points:
        residual = p.get("residual") or [None] * 3
        horizontal = math.hypot(residual[0], residual[1]) if residual[0] is not None else None
        dropped = "; ".join(_dropped(d) for d in p.get("dropped") or []) or "none"
        cells = "".join(f'<td class="num {key}">{f3(v)}</td>' for key, v in
                        (("x", residual[0]), ("y", residual[1]), ("z", residual[2]), ("horizontal", horizontal)))
        name = p.get("name", "?")
        rows.append(f'<tr data-name="{_e(name)}" data-role="{_e(p.get("role", ""))}"><td class="name">'
                    f'{_e(name)}</td><td class="role">{_e(p.get("role", ""))}</td>{cells}'
                    f'<td class="num observations">{int(p.get("observations", 0))}</td>'
                    f'<td class="dropped">{dropped}</td></tr>')
    return f'<table id="control">\n<thead>{head}</thead>\n<tbody>\n' + "\n".join(rows) + "\n</tbody>\n</table>"


def _dropped(observation: dict) -> str:
    """A dropped observation as "IMAGE (12.50 px: reason)"."""
    reason = observation.get("reason")
    return (f"{_e(observation.get('image', '?'))} ({_number(observation.get('error_px'), '.2f')} px"
            + (f": {_e(reason)}" if reason else "") + ")")


def rmse_table(rmse: dict) -> str:
    """``<table id="rmse">``: a row per role present (gcp, check; ``data-role``): RMSE X, Y, Z,
    horizontal (m, ``f"{v:.3f}"``) and how many points."""
    head = ("<tr><th>role</th><th>RMSE X (m)</th><th>RMSE Y (m)</th><th>RMSE Z (m)</th><th>horizontal (m)</th>"
            "<th>points</th></tr>")
    rows = []
    for role in ("gcp", "check"):
        if role in rmse:
            r = rmse[role]
            cells = "".join(f'<td class="num {key}">{f3(r.get(key))}</td>' for key in ("x", "y", "z", "horizontal"))
            rows.append(f'<tr data-role="{role}"><td class="role">{role}</td>{cells}'
                        f'<td class="num count">{int(r.get("count", 0))}</td></tr>')
    if not rows:
        rows.append('<tr><td colspan="6">no RMSE: too few points measured</td></tr>')
    return f'<table id="rmse">\n<thead>{head}</thead>\n<tbody>\n' + "\n".join(rows) + "\n</tbody>\n</table>"


# ------------------------------------------------------------------------ rejected, stages


def _rejected_section(project: Finished) -> str:
    rejected = project.report.get("photos_rejected") or []
    if not rejected:
        body = '<p id="rejected-none">none</p>'
    else:
        rows = "".join(f"<tr><td>{_e(r.get('image', '?'))}</td><td>{_e(r.get('reason', ''))}</td></tr>"
                       for r in rejected)
        body = f'<table id="rejected"><thead><tr><th>photo</th><th>why</th></tr></thead><tbody>{rows}</tbody></table>'
    return f'<section id="rejected-photos">\n<h2>Rejected photos</h2>\n{body}\n</section>'


def _stages_section(project: Finished) -> str:
    stages = {name: info for name, info in (project.report.get("stages") or {}).items() if isinstance(info, dict)}
    if not stages:
        return '<section id="stages">\n<h2>Stages</h2>\n' + _absent("report.json lists no stage.") + "\n</section>"
    rows = []
    for name, info in stages.items():
        steps = ", ".join(f"{k} {v:.1f} s" for k, v in (info.get("steps_s") or {}).items())
        resumed = " (resumed)" if info.get("resumed") else ""
        rows.append(f'<tr data-stage="{_e(name)}"><td>{_e(name)}{resumed}</td>'
                    f'<td class="num">{_number(info.get("seconds"), ".1f")}</td>'
                    f'<td class="num">{_number(info.get("peak_mb"), ".0f")}</td><td>{_e(steps)}</td></tr>')
    table = ('<table id="stage-table"><thead><tr><th>stage</th><th>seconds</th><th>peak memory (MB)</th>'
             "<th>steps</th></tr></thead><tbody>" + "".join(rows) + "</tbody></table>")
    img = png_img(_stages_figure(stages), "time and peak memory of each stage")
    return f'<section id="stages">\n<h2>Stages</h2>\n{table}\n{img}\n</section>'


def _number(value, spec: str) -> str:
    return "–" if value is None else format(value, spec)


def _stages_figure(stages: dict[str, dict]) -> Figure:
    """Horizontal bars: each stage's seconds and peak memory (MB), the first stage on top."""
    names = list(stages)
    fig, (left, right) = _figure(90 + 28 * len(names), ncols=2, sharey=True)
    y = np.arange(len(names))
    for ax, key, label, color in ((left, "seconds", "seconds", "#1f77b4"), (right, "peak_mb", "peak memory (MB)",
                                                                            "#ff7f0e")):
        ax.barh(y, [stages[n].get(key) or 0 for n in names], color=color)
        ax.set_xlabel(label)
    left.set_yticks(y, names)
    left.invert_yaxis()
    return fig

