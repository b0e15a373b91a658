"""The ``aeromap`` command line: thin commands, one library call each.

Library errors (:class:`~aeromap.errors.AeromapError`) and click's usage errors (a bad or missing
option) become one line on stderr and exit code 1.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import sys
from pathlib import Path

import click
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from aeromap import __version__
from aeromap.errors import AeromapError, Interrupted
from aeromap.eta import RunClock, map_kind, shares_for

console = Console(stderr=True)


class Stopped(click.ClickException):
    """Ctrl-C: one line saying where, and the shell's exit code for SIGINT."""

    exit_code = 130

    def show(self, file=None) -> None:
        click.echo(f"Stopped: {self.message}", err=True)


def friendly_errors(command):
    """Turn library errors into one clear line and a non-zero exit."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except Interrupted as exc:
            raise Stopped(str(exc)) from None
        except AeromapError as exc:
            raise click.ClickException(str(exc)) from exc
        except KeyboardInterrupt:
            raise Stopped("interrupted") from None
        except OSError as exc:
            message = f"{exc.filename}: {exc.strerror or exc}" if exc.filename else str(exc)
            raise click.ClickException(message) from exc
        except Exception as exc:        # a fault not foreseen: still one line; the traceback with -v
            logging.getLogger("aeromap").info("the unforeseen error:", exc_info=True)
            raise click.ClickException(f"unexpected {type(exc).__name__}: {exc} (the traceback: run with -v; "
                                       "finished stages are kept for --resume)") from exc

    return wrapper


@contextlib.contextmanager
def _usage_in_one_line():
    """Click's usage errors as one "Error: …" line and exit code 1, not usage, hint and code 2."""
    try:
        yield
    except getattr(click.exceptions, "NoArgsIsHelpError", ()):    # bare ``aeromap``: the help
        raise
    except click.UsageError as exc:
        hint = f" (see '{exc.ctx.command_path} --help')" if exc.ctx is not None else ""
        raise click.ClickException(exc.format_message().rstrip(".") + hint) from exc


class OneLineErrors(click.Group):
    """The ``aeromap`` group: a bad option of any command is one line on stderr and exit code 1."""

    def make_context(self, *args, **kwargs):       # the group's own options
        with _usage_in_one_line():
            return super().make_context(*args, **kwargs)

    def invoke(self, ctx):                          # the command's name, options and callback
        with _usage_in_one_line():
            return super().invoke(ctx)


class StageProgress:
    """Rich progress bars, one per stage, with counts and each stage's ETA from its own rate: a
    ``(stage, done, total)`` callback. Given the stages' ``shares`` (:mod:`aeromap.eta`), a bar
    above them, ``total``, shows the whole run: its percentage and ETA."""

    def __init__(self, enabled: bool = True, shares: dict[str, float] | None = None):
        self.bars = Progress(TextColumn("{task.description:>10}"), BarColumn(), MofNCompleteColumn(),
                             TimeElapsedColumn(), TextColumn("eta {task.fields[eta]}"),
                             console=console, disable=not enabled)
        self.tasks: dict[str, int] = {}
        self.clock = RunClock(shares or {})
        self.run = None if shares is None else self.bars.add_task("total", total=100, eta="", visible=False)

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.tasks:               # shown from the first stage on: an early error stays one line
            self.bars.start()
        estimate = self.clock.update(stage, done, total)
        if stage not in self.tasks:
            self.tasks[stage] = self.bars.add_task(stage, total=total, eta="")
        self.bars.update(self.tasks[stage], completed=done, total=total, eta=_clock(estimate.stage_eta_s))
        if self.run is not None:
            self.bars.update(self.run, completed=estimate.percent, eta=_clock(estimate.run_eta_s), visible=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.tasks:
            self.bars.stop()


def _clock(seconds: float | None) -> str:
    """``h:mm:ss``, or ``-:--:--`` while unknown."""
    if seconds is None:
        return "-:--:--"
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class OneLineLog(logging.Handler):
    """Log records as single unwrapped lines on stderr ("warning: …"), above the progress bars."""

    def emit(self, record: logging.LogRecord) -> None:
        console.print(f"{record.levelname.lower()}: {self.format(record)}", soft_wrap=True, markup=False,
                      highlight=False)


@click.group(cls=OneLineErrors, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="aeromap")
@click.option("-v", "--verbose", is_flag=True, help="Log each stage's details.")
def main(verbose: bool) -> None:
    """aeromap: aerial mapping and observation with drones."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(message)s",
                        handlers=[OneLineLog()])
    import cv2

    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)   # aeromap names bad files itself
    if not verbose:
        import pycolmap

        pycolmap.logging.minloglevel = pycolmap.logging.Level.ERROR.value   # aeromap reports the figures
        # Dask's failures come back as the tasks' errors; its chatter (and its complaints as a cluster
        # closes on Ctrl-C) is noise. Read as distributed is imported, here and in the cluster's processes.
        os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "critical")


@main.command()
@click.argument("folder", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="JSON on stdout instead of a table.")
@friendly_errors
def photos(folder: Path, as_json: bool) -> None:
    """List what the photos in FOLDER carry: size, time, camera, GPS, attitude, thermal.

    \b
    Example:  aeromap photos flight1/ --json > photos.json
    """
    from aeromap.photos import scan

    result = scan(folder, require_gps=False)
    if as_json:
        click.echo(json.dumps({"photos": [p.to_dict() for p in result.photos],
                               "rejected": [vars(r) for r in result.rejected]}, indent=1))
        return
    table = Table("image", "size", "time", "camera", "lat", "lon", "alt", "yaw/pitch/roll", "kind")
    for p in result.photos:
        att = p.gimbal or p.flight
        table.add_row(
            p.name, f"{p.width}x{p.height}", str(p.time or "-"), f"{p.make} {p.model}".strip(),
            f"{p.lat:.7f}" if p.lat is not None else "-", f"{p.lon:.7f}" if p.lon is not None else "-",
            f"{p.alt:.1f}" if p.alt is not None else "-",
            f"{att.yaw:.1f}/{att.pitch:.1f}/{att.roll:.1f}" if att else "-",
            "thermal" if p.thermal else "rgb",
        )
    Console(width=None if sys.stdout.isatty() else 200).print(table)
    for r in result.rejected:
        console.print(f"[yellow]skipped[/] {r.image}: {r.reason}")


@main.command("sort")
@click.argument("src", type=click.Path(path_type=Path))
@click.option("-o", "--out", "dest", type=click.Path(path_type=Path), required=True,
              help="Output folder (DEST).")
@click.option("--plots", type=click.Path(path_type=Path),
              help='Plots: GeoJSON polygons or points (property "name"), or a CSV name,lat,lon.')
@click.option("--gap", "gap_s", type=float, default=600.0, show_default=True,
              help="Seconds without a photo that start a new flight.")
@click.option("--move", is_flag=True, help="Move the photos instead of copying them.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@friendly_errors
def sort_command(src: Path, dest: Path, plots: Path | None, gap_s: float, move: bool, quiet: bool) -> None:
    """Sort the photos under SRC into flights (time gaps) and plots (location), RGB and thermal apart.

    \b
    Writes DEST/<date>_flight<n>_<plot>/{rgb,thermal}/PHOTO and DEST/manifest.csv (+ manifest.json).
    Never overwrites; content already in DEST is not copied again, so a re-run copies nothing new.
    Example:  aeromap sort /media/card/DCIM -o survey_2024 --plots fields.geojson
    """
    from collections import Counter

    from aeromap.sort import sort_photos

    with StageProgress(not quiet) as bars:
        placements = sort_photos(src, dest, plots=plots, gap_s=gap_s, move=move,
                                 progress=lambda i, n: bars("sort", i, n))
    for group, n in sorted(Counter(p.group for p in placements if p.destination).items()):
        click.echo(f"{group}: {n} photos")
    actions = Counter(p.action for p in placements)
    click.echo(", ".join(f"{n} {action}" for action, n in sorted(actions.items()))
               + f"; manifest: {dest / 'manifest.csv'}")
    for p in placements:
        if p.action == "skipped":
            console.print(f"[yellow]skipped[/] {p.source}: {p.reason}")


@main.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--seed", default=0, show_default=True, help="Random seed (same seed, same survey).")
@click.option("--lines", default=3, show_default=True, help="Flight lines.")
@click.option("--photos-per-line", default=10, show_default=True)
@click.option("--area", nargs=2, type=float, default=None, metavar="W H",
              help="Cover W × H metres (east × north): as many lines and photos per line as it takes.")
@click.option("--altitude", default=60.0, show_default=True, help="Flight height above take-off, m.")
@click.option("--buildings", default=14, show_default=True, help="How many buildings.")
@click.option("--building-height", nargs=2, type=float, default=(4.0, 10.0), show_default=True,
              help="Their heights are drawn between MIN and MAX metres (e.g. 15 30 for a town).")
@click.option("--photo-size", nargs=2, type=int, default=(1600, 1200), show_default=True, help="Photo W H, pixels.")
@click.option("--gps-noise", nargs=2, type=float, default=(1.5, 1.5), show_default=True,
              help="GPS tag noise, horizontal and vertical, m (1 sigma).")
@click.option("--gcps", default=0, show_default=True,
              help="Paint N ground control targets and write OUT/gcp_list.txt (clicks with 0.7 px noise).")
@click.option("--no-gps", is_flag=True, help="Photos without GPS (or any XMP): a kite's, a balloon's.")
@click.option("--sun", nargs=2, type=float, default=None, metavar="AZ EL",
              help="Sun azimuth (from north, clockwise) and elevation, degrees: shadows (truth/shadow.tif).")
@click.option("--vehicles", default=0, show_default=True, help="Cars parked along the roads.")
@click.option("--epoch-of", type=click.Path(path_type=Path), default=None, metavar="DIR",
              help="Render a later epoch of the site simulated in DIR (its truth/survey.json): the same scene "
                   "with --changes, the cars moved, another sun and light, shifted flight lines; --seed is the "
                   "epoch's; truth/changes.tif marks what changed versus DIR.")
@click.option("--changes", default=None, type=int, help="With --epoch-of: how many changes (default 5).")
@click.pass_context
@friendly_errors
def simulate(ctx: click.Context, out: Path, seed: int, lines: int, photos_per_line: int,
             area: tuple[float, float] | None, altitude: float,
             buildings: int, building_height: tuple[float, float], photo_size: tuple[int, int],
             gps_noise: tuple[float, float], gcps: int, no_gps: bool, sun: tuple[float, float] | None,
             vehicles: int, epoch_of: Path | None, changes: int | None) -> None:
    """Render a synthetic survey with exact truth into OUT (images/ and truth/).

    \b
    Examples:  aeromap simulate sim/ --seed 3 && aeromap map sim/images -o sim/map
               aeromap simulate farm/ --area 1300 800 --photo-size 1200 900   (2,040 photos)
               aeromap simulate kite/ --no-gps --gcps 8 &&
               aeromap map kite/images -o kite/map --gcp kite/gcp_list.txt --checkpoints GCP02,GCP05
               aeromap simulate town/ --building-height 15 30 &&
               aeromap map town/images -o town/map --mode true --dsm town/truth/dsm.tif
               aeromap simulate t0/ --sun 135 40 --vehicles 8 &&
               aeromap simulate t1/ --epoch-of t0/ --changes 5 --seed 1
    """
    from aeromap.errors import InputError

    if epoch_of is not None:
        fixed = [f"--{name.replace('_', '-')}" for name in ("lines", "photos_per_line", "area", "altitude", "buildings",
                                                            "building_height", "photo_size", "gps_noise", "gcps",
                                                            "no_gps", "vehicles")
                 if ctx.get_parameter_source(name) is not click.core.ParameterSource.DEFAULT]
        if fixed:
            raise InputError(f"{', '.join(fixed)}: an epoch takes its survey from {epoch_of}; "
                             "only --seed, --sun and --changes are its own")
        _simulate_epoch(out, epoch_of, 5 if changes is None else changes, seed, sun)
        return
    if changes is not None:
        raise InputError("--changes: only with --epoch-of DIR (the survey to change)")
    from aeromap.simulate import SurveySpec, covering
    from aeromap.simulate import simulate as run

    if area is not None and any(ctx.get_parameter_source(name) is not click.core.ParameterSource.DEFAULT
                                for name in ("lines", "photos_per_line")):
        raise InputError("--area: or --lines and --photos-per-line, not both")
    spec = SurveySpec(seed=seed, lines=lines, photos_per_line=photos_per_line, altitude=altitude,
                      buildings=buildings, building_height=building_height, image_width=photo_size[0],
                      image_height=photo_size[1], gps_sigma=gps_noise[0], gps_sigma_v=gps_noise[1], gcps=gcps,
                      gps_tags=not no_gps, sun=sun, vehicles=vehicles)
    spec = covering(spec, *area) if area is not None else spec
    with StageProgress() as bars:
        summary = run(out, spec, progress=lambda i, n: bars("render", i, n))
    click.echo(f"{summary['photos']} photos in {out / 'images'}, truth in {out / 'truth'}")


def _simulate_epoch(out: Path, epoch_of: Path, changes: int, seed: int, sun: tuple[float, float] | None) -> None:
    from aeromap.epochs import simulate_epoch

    with StageProgress() as bars:
        summary = simulate_epoch(out, epoch_of, changes, seed, sun, progress=lambda i, n: bars("render", i, n))
    epoch = summary["epoch"]
    counts = ", ".join(f"{n} {op.replace('_', ' ')}" for op, n in sorted(epoch["counts"].items())) or "none"
    click.echo(f"{summary['photos']} photos of {epoch_of} on {epoch['date'][:10]} in {out / 'images'} "
               f"(sun {epoch['sun'][0]:.0f}° / {epoch['sun'][1]:.0f}°; {counts}); truth in {out / 'truth'}, "
               f"what changed: {out / 'truth' / 'changes.tif'}")


@main.command("simulate-panel")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--seed", default=0, show_default=True)
@click.option("--display", type=click.Choice(["led", "lcd"]), default="led", show_default=True)
@click.option("--motion", type=click.Choice(["static", "moving"]), default="static", show_default=True,
              help="static: a landed drone; moving: hovering, with drift and rolling-shutter wobble.")
@click.option("--digits", "n_digits", default=1, show_default=True)
@click.option("--periods", default=8, show_default=True, help="Readings shown, one after the other.")
@click.option("--frames-per-period", default=15, show_default=True)
@friendly_errors
def simulate_panel(out: Path, seed: int, display: str, motion: str, n_digits: int, periods: int,
                   frames_per_period: int) -> None:
    """A synthetic video of a seven-segment panel on a wall seen by a drone camera: frames and
    truth.json (the reading, its period and the panel's corners in every frame).

    \b
    Example:  aeromap simulate-panel /tmp/panel --motion moving && aeromap digits /tmp/panel --polarity bright
    """
    from aeromap.digits.simulate import PanelSpec, write_sequence

    spec = PanelSpec(seed=seed, display=display, motion=motion, digits=n_digits, decimal_point=n_digits > 1,
                     periods=periods, frames_per_period=frames_per_period)
    click.echo(f"wrote {write_sequence(out, spec)}")


@main.command("map")
@click.argument("photos_dir", type=click.Path(path_type=Path))
@click.option("-o", "--out", type=click.Path(path_type=Path), required=True, help="Output folder.")
@click.option("--mode", type=click.Choice(["full", "quick", "fast", "true"]), default="full", show_default=True,
              help="full: tie points, bundle adjustment with GPS priors, fitted DTM, seamless blend; "
                   "quick (= fast): poses from the photos' GPS/IMU tags over a DEM or a level plane; "
                   "true: a true orthophoto over a DSM, each pixel from a photo that sees it.")
@click.option("--resolution", type=float, help="Output pixel size in metres (default: the photos' GSD).")
@click.option("--dem", type=click.Path(path_type=Path), help="Terrain heights (GeoTIFF, any CRS).")
@click.option("--dsm", type=click.Path(path_type=Path),
              help="Surface heights for --mode true (GeoTIFF, any CRS; default: matched from the photos).")
@click.option("--write-dsm", is_flag=True, help="Full mode: also match a DSM from the photos and write dsm.tif.")
@click.option("--ground-height", type=float, help="Height of a level ground plane, m (default: take-off).")
@click.option("--takeoff-height", type=float,
              help="The take-off point's height, m, in the DEM's datum: the cameras fly at it + their relative "
                   "altitude (default: GPS altitude − relative altitude, often tens of metres off on DJI drones).")
@click.option("--cameras", type=click.Path(path_type=Path),
              help="Poses and cameras from a cameras.json, or ODM/OpenSfM's reconstruction.json.")
@click.option("--gcp", type=click.Path(path_type=Path),
              help="Ground control: ODM's gcp_list.txt (line 1 the CRS, then x y z pixel_x pixel_y image [name]). "
                   "The map is in its CRS when it is projected.")
@click.option("--checkpoints", help="Names of --gcp points to measure instead of adjusting on (NAME,NAME,…), or "
                                    "'all': each point measured with the others as GCPs.")
@click.option("--gcp-accuracy", nargs=2, type=float, default=(0.02, 0.05), show_default=True,
              help="The points' surveyed accuracy, horizontal and vertical, m.")
@click.option("--geo", type=click.Path(path_type=Path),
              help="Photo positions from ODM's geo.txt (image x y [z] [omega phi kappa] [h v accuracy]).")
@click.option("--flight-height", type=float,
              help="Photos without GPS or ground control: their height above the ground, m (sets the scale).")
@click.option("--resume", is_flag=True, help="Keep the stages a previous run into OUT finished.")
@click.option("--scheduler", help="Where per-photo work runs: local (a process pool, the default), "
                                  "serial, dask, or a Dask scheduler address (tcp://host:8786).")
@click.option("--workers", type=int, help="Workers; alone, a Dask LocalCluster of that many "
                                          "(default: a local pool on all cores).")
@click.option("--quiet", is_flag=True, help="No progress bars.")
@friendly_errors
def map_command(photos_dir: Path, out: Path, mode: str, resolution, dem, dsm, write_dsm: bool, ground_height,
                takeoff_height, cameras, gcp, checkpoints, gcp_accuracy, geo, flight_height, resume: bool, scheduler,
                workers, quiet: bool) -> None:
    """Map the photos in PHOTOS_DIR into an orthophoto in OUT.

    \b
    Writes orthophoto.tif (COG, RGBA), dtm.tif, cameras.json, report.json and report.html
    (and dsm.tif in true mode; the report says how much of the ground the DSM hid).
    Examples:  aeromap map flight1/ -o flight1_map --resolution 0.05
               aeromap map site/ -o site_map --gcp site/gcp_list.txt --checkpoints CP1,CP2
               aeromap map town/ -o town_true --mode true          (DSM matched from the photos)
               aeromap map flight1/ -o flight1_map --resume       (after a stop)
               aeromap map flight1/ -o flight1_map --scheduler tcp://10.0.0.5:8786
    """
    from aeromap.pipeline import MapConfig, Mode, run_map

    if workers is not None and scheduler is None:
        scheduler = "dask"
    from aeromap.sfm import SfmConfig

    chosen = checkpoints if checkpoints == "all" else frozenset(filter(None, (checkpoints or "").split(",")))
    config = MapConfig(mode=Mode(mode), resolution=resolution, dem=dem, dsm=dsm, write_dsm=write_dsm,
                       ground_height=ground_height, takeoff_height=takeoff_height, cameras=cameras, resume=resume,
                       gcp=gcp, checkpoints=chosen, gcp_accuracy=gcp_accuracy, geo=geo,
                       sfm=SfmConfig(flight_height=flight_height), scheduler=scheduler, workers=workers)
    shares = shares_for(map_kind(config.mode.value, write_dsm), zipped=False)
    with StageProgress(not quiet, shares) as bars:
        report = run_map(photos_dir, out, config, bars)
    _summarise(report, out)


def _summarise(report: dict, out: Path) -> None:
    rows, cols = report["size_px"]
    click.echo(f"orthophoto: {out / 'orthophoto.tif'}  ({cols} x {rows} px at {report['resolution_m']:.3f} m, "
               f"{report['crs']})")
    from aeromap.photos import Rejected, rejection_lines

    click.echo(f"photos: {report['photos_used']} used of {report['photos_total']}")
    rejected = [Rejected(item["image"], item["reason"]) for item in report["photos_rejected"]]
    for line in rejection_lines(rejected, report["photos_total"]):
        click.echo(f"  {line}")
    if "note" in report:
        click.echo(report["note"])
    for role, figures in report.get("control", {}).get("rmse_m", {}).items():
        if figures.get("count"):
            click.echo(f"{'check points' if role == 'check' else 'GCPs'}: RMSE {figures['horizontal']:.3f} m "
                       f"horizontal, {figures['z']:.3f} m vertical ({figures['count']} points)")
    if (out / "report.html").is_file():
        click.echo(f"quality report: {out / 'report.html'}")
    if "occlusion" in report:
        occ = report["occlusion"]
        click.echo(f"occlusion: {occ['occluded_area_m2']:.1f} m² hidden from some photos; "
                   f"{occ['unseen_area_m2']:.1f} m² in {occ['unseen_regions']} places seen by none (left no-data)")


@main.command("report")
@click.argument("out", type=click.Path(path_type=Path))
@friendly_errors
def report_command(out: Path) -> None:
    """Rebuild OUT/report.html, the quality report of the finished map in OUT.

    \b
    One self-contained page (pictures inline; opens offline): the orthophoto with the
    cameras' and the ground control's residuals, overlap, reprojection errors, terrain,
    ground control, rejected photos, time and memory of each stage.
    Example:  aeromap report flight1_map && xdg-open flight1_map/report.html
    """
    from aeromap.quality_report import write_report_html

    click.echo(f"wrote {write_report_html(out)}")


@main.command()
@click.argument("images", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--out", type=click.Path(path_type=Path), required=True, help="Output folder.")
@click.option("--method", type=click.Choice(["irmad", "learnt", "multiscale", "celik"]), default="irmad",
              show_default=True,
              help="irmad: IR-MAD chi-square and a graph cut, blind to shadows and to the light; learnt: the same "
                   "with a small network that learns the later date from the first on the pair itself; "
                   "multiscale: colour + texture difference, PCA + k-means; celik: the published grey-level one.")
@click.option("--significance", type=float,
              help="irmad, learnt: change where the probability of the pair's difference without change is "
                   "below this (lower: fewer; default chosen by leave-one-set-out, see benchmarks/change.py).")
@click.option("--smoothness", type=float,
              help="irmad: the graph cut's weight between neighbours (higher: fewer, rounder changes).")
@click.option("--h", "h", default=4, show_default=True, help="celik, multiscale: PCA neighbourhood side, px.")
@click.option("--k", "k", default=4, show_default=True, help="celik, multiscale: k-means clusters.")
@click.option("--min-area", "min_area", default=100, show_default=True, help="Smallest change kept, px.")
@click.option("--no-coregister", is_flag=True, help="Trust the georeference: do not remove a residual shift.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@friendly_errors
def change(images, out: Path, method, significance, smoothness, h, k, min_area, no_coregister, quiet) -> None:
    """Detect changes between BEFORE AFTER [MORE ...]: orthophotos of one area (any CRS) or
    aeromap map output folders.

    \b
    Writes change.tif (1 change, 0 none, 255 no data), changes.geojson, before.png, after.png
    and report.json; with three or more images each later one is compared with the first
    (change_N.tif) and with the next, and change.tif keeps what changed in all of the first
    and not again. Map folders made in true mode bring their DSMs: each date's shadows are
    cast from its own under the sun found from its map, and a shadow that moved is no change.
    Example:  aeromap change may.tif june.tif july.tif -o site_changes
              aeromap change may/map june/map -o site_changes
    """
    from aeromap.change import ChangeConfig, Method, run_change

    given = {"significance": significance, "smoothness": smoothness}
    chosen = {name: value for name, value in given.items() if value is not None}
    config = ChangeConfig(method=Method(method), h=h, k=k, min_area_px=min_area, coregister=not no_coregister,
                          **chosen)
    with StageProgress(not quiet) as bars:
        report = run_change(list(images), out, config, lambda i, n: bars("change", i, n))
    shifts = ", ".join(f"({dx:+.2f}, {dy:+.2f}) px" for dx, dy in report["shifts_px"][1:])
    suns = "; suns found (azimuth/elevation) " + ", ".join(f"{a:.0f}°/{e:.0f}°" for a, e in report["suns"]) \
        if report["suns"] else ""
    click.echo(f"{report['changes']} changes, {report['changed_area_m2']:.0f} "
               f"{'m²' if report['georeferenced'] else 'px'} in {out / 'change.tif'}; residual shift {shifts}{suns}")


@main.command()
@click.argument("area", type=click.Path(path_type=Path))
@click.option("-o", "--out", type=click.Path(path_type=Path), required=True,
              help="Output stem: writes OUT.geojson, OUT.kml, OUT.csv (+ OUT_flightN.csv).")
@click.option("--camera", help="A known camera model, e.g. FC300S, FC6310, L1D-20C, M3E.")
@click.option("--sensor", type=float, help="Sensor width, mm (instead of --camera).")
@click.option("--focal", type=float, help="Focal length, mm (instead of --camera).")
@click.option("--image", help="Image size WxH in pixels, e.g. 4000x3000 (instead of --camera).")
@click.option("--altitude", type=float, help="Height above ground, m.")
@click.option("--gsd", type=float, help="Ground sample distance, cm (instead of --altitude).")
@click.option("--front", default=0.8, show_default=True, help="Front overlap.")
@click.option("--side", default=0.7, show_default=True, help="Side overlap.")
@click.option("--speed", default=8.0, show_default=True, help="Flight speed, m/s.")
@click.option("--battery", default=20.0, show_default=True, help="Minutes of flight per battery.")
@click.option("--reserve", default=0.25, show_default=True, help="Fraction of each battery kept in reserve.")
@friendly_errors
def plan(area: Path, out: Path, camera, sensor, focal, image, altitude, gsd, front, side, speed,
         battery, reserve) -> None:
    """Plan a lawnmower survey of the polygon(s) in AREA (GeoJSON, lon/lat).

    \b
    Example:  aeromap plan field.geojson --camera FC300S --gsd 2 -o field_plan
    """
    from aeromap.errors import InputError
    from aeromap.plan import CameraSpec, PlanSpec, plan_survey, read_area, write_plan

    if camera:
        cam = CameraSpec.from_model(camera)
    elif sensor is not None and focal is not None and image is not None:
        try:
            width, height = (int(v) for v in image.lower().split("x"))
        except ValueError:
            raise InputError(f"--image should be WIDTHxHEIGHT in pixels, got {image!r}") from None
        cam = CameraSpec(sensor, focal, width, height)
    else:
        raise InputError("give --camera MODEL, or --sensor, --focal and --image")
    if (altitude is None) == (gsd is None):
        raise InputError("give either --altitude METRES or --gsd CM")
    height = altitude if altitude is not None else cam.altitude_for(gsd / 100)
    spec = PlanSpec(altitude=height, front=front, side=side, speed=speed, battery_min=battery, reserve=reserve)
    result = plan_survey(read_area(area), cam, spec)
    paths = write_plan(result, out)
    summary = result.summary()
    click.echo(f"GSD {summary['gsd_cm']:.2f} cm at {summary['altitude_m']:.1f} m; footprint "
               f"{summary['footprint_m'][0]:.1f} x {summary['footprint_m'][1]:.1f} m")
    click.echo(f"lines every {summary['line_spacing_m']:.1f} m, a photo every {summary['photo_spacing_m']:.1f} m "
               f"({summary['photo_interval_s']:.1f} s at {speed:g} m/s)")
    click.echo(f"{summary['lines']} lines, {summary['photos']} photos, {summary['distance_m'] / 1000:.2f} km, "
               f"{summary['flight_time_min']:.1f} min in {len(summary['flights'])} flight(s):")
    for i, flight in enumerate(summary["flights"], start=1):
        click.echo(f"  flight {i}: {flight['lines']} lines, {flight['photos']} photos, {flight['minutes']:.1f} min")
    for warning in summary["warnings"]:
        click.echo(f"warning: {warning}")
    click.echo("wrote " + ", ".join(str(p) for p in paths))


@main.command()
@click.argument("folder", type=click.Path(path_type=Path))
@click.option("-o", "--out", type=click.Path(path_type=Path), help="Write footprints and gaps as GeoJSON here.")
@click.option("--area", type=click.Path(path_type=Path), help="The area that had to be covered (GeoJSON).")
@click.option("--ground-height", type=float, help="Ground height, m (default: the take-off height).")
@friendly_errors
def coverage(folder: Path, out, area, ground_height) -> None:
    """Check the photos in FOLDER: GSD and overlaps per photo, and the gaps in the coverage.

    \b
    Example:  aeromap coverage card/DCIM/100MEDIA --area field.geojson -o coverage.geojson
    """
    import numpy as np

    from aeromap.coverage import check_coverage, coverage_geojson
    from aeromap.plan import read_area

    photos, gaps, crs = check_coverage(folder, ground_height, read_area(area) if area else None)
    front, side = np.array([p.front for p in photos]), np.array([p.side for p in photos])
    click.echo(f"{len(photos)} photos, GSD {np.median([p.gsd_m for p in photos]) * 100:.2f} cm (median)")
    click.echo(f"front overlap: median {np.median(front):.0%}, lowest {front.min():.0%}; "
               f"side overlap: median {np.median(side):.0%}, lowest {side.min():.0%}")
    click.echo(f"gaps: {len(gaps)}" + (f", {sum(g.area for g in gaps):.0f} m² in all" if gaps else ""))
    if out:
        Path(out).write_text(json.dumps(coverage_geojson(photos, gaps, crs)))
        click.echo(f"wrote {out}")


@main.command()
@click.argument("inputs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="JSON Lines: one object per frame, then one per period.")
@click.option("--mode", type=click.Choice(["auto", "static", "moving"]), default="auto", show_default=True,
              help="static: integrate frames and keep the display's place; moving: read every frame on its own.")
@click.option("--polarity", type=click.Choice(["auto", "dark", "bright"]), default="auto", show_default=True,
              help="dark: LCD (dark segments on light); bright: LED.")
@click.option("--color", default="auto", show_default=True,
              help="LED colour (red, orange, yellow, green, cyan, blue, magenta), any (brightest channel) "
                   "or auto (any for --polarity bright, else grey levels).")
@click.option("--reader", type=click.Choice(["learnt", "rules"]), default="learnt", show_default=True,
              help="learnt: the recogniser trained on synthetic displays; rules: the hand-tuned reader.")
@friendly_errors
def digits(inputs: tuple[Path, ...], as_json: bool, mode: str, polarity: str, color: str, reader: str) -> None:
    """Read seven-segment displays in images, folders of frames or videos.

    Prints each frame's reading and confidence, then, for a video or a folder of frames, the
    voted reading of each period in which it stays the same.

    \b
    Example:  aeromap digits flight.mp4 --json > readings.jsonl
    """
    from aeromap.digits.sequence import VIDEO_SUFFIXES, frames_of, read_frames, vote

    readings = []
    for r in read_frames(frames_of(inputs), mode, polarity, color, reader):
        readings.append(r)
        if as_json:
            quad = None if r.quad is None else [[round(float(x), 1), round(float(y), 1)] for x, y in r.quad]
            click.echo(json.dumps({"type": "frame", "frame": r.index, "source": r.source, "text": r.text,
                                   "confidence": round(r.confidence, 3), "quad": quad}))
        else:
            click.echo(f"{r.source}\t{r.text or '-'}\t{r.confidence:.2f}")
    sequence = len(inputs) == 1 and (inputs[0].is_dir() or inputs[0].suffix.lower() in VIDEO_SUFFIXES)
    for k, p in enumerate(vote(readings) if sequence else []):
        if as_json:
            click.echo(json.dumps({"type": "period", "period": k, "first_frame": p.first, "last_frame": p.last,
                                   "text": p.text, "frames": p.frames, "agreement": round(p.agreement, 3)}))
        else:
            click.echo(f"frames {p.first}-{p.last}\t{p.text or '-'}\t(agreement {p.agreement:.0%})")


@main.command()
@click.argument("ortho", type=click.Path(path_type=Path))
@click.option("-o", "--out", type=click.Path(path_type=Path), required=True, help="Output folder.")
@click.option("--dem", type=click.Path(path_type=Path), help="A DTM/DSM to add as a hillshade layer.")
@click.option("--change", type=click.Path(path_type=Path), help="A change.tif of aeromap change to overlay.")
@click.option("--format", "ext", type=click.Choice(["png", "webp"]), default="png", show_default=True)
@click.option("--pmtiles", is_flag=True, help="Also pack each layer into one .pmtiles archive.")
@click.option("--workers", type=int, help="Processes (default: all cores).")
@click.option("--quiet", is_flag=True, help="No progress bars.")
@friendly_errors
def tiles(ortho: Path, out: Path, dem, change, ext: str, pmtiles: bool, workers, quiet: bool) -> None:
    """XYZ web-map tiles of ORTHO (and layers) in OUT, with an offline viewer, OUT/index.html.

    \b
    Example:  aeromap tiles map/orthophoto.tif -o web --dem map/dtm.tif --pmtiles
    """
    from aeromap.web.publish import publish

    with StageProgress(not quiet) as bars:
        report = publish(ortho, out, dem=dem, change=change, ext=ext, pmtiles=pmtiles, workers=workers, progress=bars)
    for layer, info in report.items():
        if layer != "viewer":
            click.echo(f"{layer}: {info['tiles_written']} tiles, zoom {info['minzoom']}-{info['maxzoom']}")
    click.echo(f"viewer: {report['viewer']}")


@main.command()
@click.argument("watch_dir", type=click.Path(path_type=Path))
@click.option("-o", "--out", type=click.Path(path_type=Path), required=True, help="Output folder.")
@click.option("--dem", type=click.Path(path_type=Path), help="Terrain heights (GeoTIFF, any CRS).")
@click.option("--ground-height", type=float, help="Height of a level ground plane, m (default: take-off).")
@click.option("--zoom", type=int, help="Top zoom of the tiles (default: the nearest to the photos' GSD).")
@click.option("--refine", is_flag=True, help="Move each photo onto the ones mapped before it, so seams agree "
                                           "(the map then departs from the tags' placement). Give --dem with it: "
                                           "over a level plane, the relief's parallax misleads it.")
@click.option("--idle-exit", type=float, help="Stop once no photo has landed for this many seconds.")
@friendly_errors
def live(watch_dir: Path, out: Path, dem, ground_height, zoom, refine: bool, idle_exit) -> None:
    """Map each photo landing in WATCH_DIR into web tiles in OUT, as the drone flies.

    \b
    Open OUT/index.html: it follows the map as it grows. Ctrl-C stops after the photo being
    mapped; running the same command again continues where it stopped.
    Example:  aeromap live /media/sdcard/DCIM/100MEDIA -o live_map
    """
    import numpy as np

    from aeromap.live import LiveConfig, LiveMap, stop_on_interrupt

    live_map = LiveMap(out, LiveConfig(dem=dem, ground_height=ground_height, zoom=zoom, refine=refine))
    done = len(live_map.state.done)
    click.echo(f"watching {watch_dir} (Ctrl-C to stop){f'; {done} photos already mapped' if done else ''}; "
               f"viewer: {out / 'index.html'}")

    def report(result: dict) -> None:
        if "rejected" in result:
            click.echo(f"  skipped {result['rejected']}")
        else:
            moved = f", moved {np.hypot(*result['shift_m']):.2f} m" if "shift_m" in result else ""
            click.echo(f"  {result['image']}: {result['tiles']} tiles + {result['parents']} above "
                       f"in {result['seconds']:.1f} s{moved}")

    try:
        with stop_on_interrupt() as stop:
            live_map.watch(watch_dir, stop, idle_exit, report)
    finally:
        live_map.close()
    mapped = len(live_map.state.done)
    if mapped:
        path = live_map.export(out / "orthophoto.tif")
        click.echo(f"{mapped} photos mapped; viewer: {out / 'index.html'}; orthophoto: {path}")
    else:
        click.echo("no photo mapped yet")


def _default_data_dir() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(base) / "aeromap" / "serve"


@main.command()
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on (0.0.0.0: every network).")
@click.option("--port", default=3000, show_default=True, help="Port (NodeODM's default).")
@click.option("--data", type=click.Path(path_type=Path), help="Folder of the tasks and their database "
                                                             "[default: ~/.local/share/aeromap/serve].")
@click.option("--token", help="Refuse every call without ?token=TOKEN.")
@click.option("--max-images", type=click.IntRange(min=1), help="The most photos a task may have.")
@click.option("--parallel", type=click.IntRange(min=1), default=1, show_default=True, help="Tasks run at once.")
@click.option("--scheduler", help="Where each task's per-photo work runs (as aeromap map --scheduler).")
@click.option("--expire-hours", type=float, default=48.0, show_default=True,
              help="Finished tasks are removed after this many hours.")
@click.option("--max-upload-mb", type=click.IntRange(min=1), default=1024, show_default=True,
              help="The largest file an upload may bring.")
@click.option("--max-task-gb", type=float, default=200.0, show_default=True, help="The most a task's uploads may hold.")
@friendly_errors
def serve(host: str, port: int, data: Path | None, token, max_images, parallel: int, scheduler, expire_hours: float,
          max_upload_mb: int, max_task_gb: float) -> None:
    """A processing node: NodeODM's API for WebODM, PyODM and ClusterODM, and a web app at /.

    \b
    In WebODM: Processing Nodes → Add New, hostname = this machine as WebODM's
    server reaches it (with --host 0.0.0.0; from WebODM's Docker, often
    host.docker.internal or 172.17.0.1), port = --port, token = --token.
    PyODM:     Node("127.0.0.1", 3000).create_task(photos, {"fast-orthophoto": True})
    Web app:   http://127.0.0.1:3000/   (with --token: /?token=TOKEN)
    Tasks resume after a restart; finished ones expire after --expire-hours.
    """
    import socket

    import uvicorn

    from aeromap.errors import InputError
    from aeromap.serve.api import ServeConfig, create_app
    from aeromap.serve.uploads import Limits

    logging.getLogger("python_multipart").setLevel(logging.ERROR)    # a malformed upload is answered, not logged
    limits = Limits(max_file=max_upload_mb << 20, max_task=int(max_task_gb * 2**30))
    config = ServeConfig(data=data or _default_data_dir(), token=token, max_images=max_images, parallel=parallel,
                         scheduler=scheduler, expire_hours=expire_hours, limits=limits)
    app = create_app(config)
    with socket.socket() as probe:                # uvicorn's own complaint is a traceback-like log line
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)     # as uvicorn binds: a listener refuses it
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise InputError(f"{host}:{port}: cannot listen there ({exc.strerror}): another node on that port? "
                             "give --port") from None
    click.echo(f"aeromap node on http://{host}:{port}/  (tasks in {config.data})")
    uvicorn.run(app, host=host, port=port, log_level="warning")


@main.command()
@click.argument("out", type=click.Path(path_type=Path), default="aeromap-demo")
@click.option("--seed", default=0, show_default=True)
@friendly_errors
def demo(out: Path, seed: int) -> None:
    """Simulate a survey, map it, and say how far the map lies from the truth.

    \b
    Example:  aeromap demo            (writes ./aeromap-demo)
    """
    from aeromap.pipeline import MapConfig, run_map
    from aeromap.quality import measure_offsets
    from aeromap.simulate import SurveySpec
    from aeromap.simulate import simulate as render

    spec = SurveySpec(seed=seed)
    with StageProgress() as bars:
        render(out, spec, progress=lambda i, n: bars("render", i, n))
        report = run_map(out / "images", out / "map", MapConfig(), bars)
    _summarise(report, out / "map")
    offsets = measure_offsets(out / "map" / "orthophoto.tif", out / "truth" / "ortho.tif")
    click.echo(f"reprojection RMS {report['reprojection_rms_px']:.2f} px; distance from the truth: "
               f"RMSE {offsets.rmse_m:.2f} m over {len(offsets.shifts)} blocks (GPS tags carry 1.5 m noise), "
               f"{offsets.relative_rmse_m * 100:.1f} cm once the datum is removed")
    from aeromap.web.publish import publish

    with StageProgress() as bars:
        web = publish(out / "map" / "orthophoto.tif", out / "web", dem=out / "map" / "dtm.tif", progress=bars)
    click.echo(f"web map: open {web['viewer']}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
