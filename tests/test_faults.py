"""The fault table: every way a field day goes wrong, one row each, run through the command line as
a user would. Each row asserts the exit code, one line naming the file and the cause (and no
traceback), what was kept, and that nothing of the input was changed.

Rows: photos (:data:`PHOTO_FAULTS`), DEMs and DSMs (:data:`DEM_FAULTS`), outputs, a full disk
(a small tmpfs: root or a user namespace), interruptions (SIGKILL at each stage of full and true
mode, then ``--resume``; Ctrl-C), and reconstructions that go wrong (no tie points, a block in
pieces, GPS the photos contradict, the four oblique DJI frames).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import rasterio
from click.testing import CliRunner
from PIL import Image
from rasterio.transform import from_origin

from aeromap.cli import main
from aeromap.simulate import SurveySpec
from tests.conftest import SMALL_SURVEY, shared

#: Six photos of 320 × 240 px over a bare scene: quick mode maps them in about two seconds.
TINY = SurveySpec(seed=1, lines=2, photos_per_line=3, image_width=320, image_height=240, buildings=0, trees=0,
                  texture_res=0.25, dsm_res=0.5)
CLI = [sys.executable, "-c", "from aeromap.cli import main; main()"]


def aeromap(*args, timeout: float = 900) -> subprocess.CompletedProcess:
    """Run the ``aeromap`` command line in a fresh process; stdout, stderr and the exit code."""
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=timeout)


def snapshot(folder: Path, skip: Path | None = None) -> dict[str, str]:
    """SHA-256 of every file under ``folder`` (except under ``skip``), by relative path."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and (skip is None or skip not in p.parents)}


def the_line(text: str, pattern: str) -> str:
    """The one line of ``text`` that matches ``pattern`` (fails if none or several)."""
    lines = [line for line in text.splitlines() if re.search(pattern, line)]
    assert len(lines) == 1, f"expected one line matching {pattern!r}, got {lines} in:\n{text}"
    return lines[0]


def ortho_pixels(out: Path) -> np.ndarray:
    with rasterio.open(out / "orthophoto.tif") as src:
        return src.read()


# ----------------------------------------------------------------------------- photo edits


def resave(path: Path, image: Image.Image | None = None, **changes) -> None:
    """Save the JPEG ``path`` again (pixels ``image`` or its own) keeping its EXIF and XMP; each of
    ``changes`` sets an EXIF tag: ``ifd0`` / ``exif`` / ``gps`` dicts of tag → value."""
    with Image.open(path) as src:
        exif, xmp = src.getexif(), src.info.get("xmp", b"")
        image = image or src.copy()
    for tag, value in changes.get("ifd0", {}).items():
        exif[tag] = value
    for ifd, key in (("exif", 0x8769), ("gps", 0x8825)):
        sub = exif.get_ifd(key)
        sub.update(changes.get(ifd, {}))
    image.save(path, exif=exif, xmp=xmp, quality=95)


def turned(orientation: int, name: str = "SIM_0003.JPG") -> Callable[[Path], None]:
    """Store the photo ``name`` turned a quarter, with the EXIF orientation that shows it upright."""
    transpose = {6: Image.Transpose.ROTATE_90, 8: Image.Transpose.ROTATE_270}[orientation]

    def make(folder: Path) -> None:
        path = folder / name
        with Image.open(path) as src:
            stored = src.transpose(transpose)
        resave(path, stored, ifd0={0x0112: orientation})
    return make


def strip_gps(*names: str) -> Callable[[Path], None]:
    def make(folder: Path) -> None:
        for name in names:
            with Image.open(folder / name) as src:
                exif, pixels = src.getexif(), src.copy()
            exif.pop(0x8825, None)
            pixels.save(folder / name, exif=exif, quality=95)     # the XMP (DJI's position) dropped too
    return make


def write(name: str, data: bytes) -> Callable[[Path], None]:
    return lambda folder: (folder / name).write_bytes(data)


def truncate(folder: Path) -> None:
    data = (folder / "SIM_0004.JPG").read_bytes()
    (folder / "SIM_0004.JPG").write_bytes(data[: len(data) // 2])


def other_formats(folder: Path) -> None:
    with Image.open(folder / "SIM_0001.JPG") as src:
        src.save(folder / "SIM_0099.png")
    (folder / "IMG_0001.HEIC").write_bytes(b"\0\0\0\x18ftypheic" + bytes(200))
    (folder / "IMG_0002.DNG").write_bytes(b"II*\0" + bytes(200))


def huge(folder: Path) -> None:
    """SIM_0005 as a 100 MP photo (the same view, 37.5 times the pixels, focal in 35 mm terms)."""
    with Image.open(folder / "SIM_0005.JPG") as src:
        big = src.resize((12000, 9000), Image.Resampling.BILINEAR)
    resave(folder / "SIM_0005.JPG", big)


def grey(folder: Path) -> None:
    """SIM_0002 as one band, as a thermal camera's frame is."""
    with Image.open(folder / "SIM_0002.JPG") as src:
        resave(folder / "SIM_0002.JPG", src.convert("L"))


def renamed(folder: Path) -> None:
    (folder / "SIM_0002.JPG").rename(folder / "Prise de vue été 2.JPG")
    (folder / "SIM_0003.JPG").rename(folder / "航拍 3.JPG")


def two_cameras(folder: Path) -> None:
    for name in ("SIM_0004.JPG", "SIM_0005.JPG", "SIM_0006.JPG"):
        resave(folder / name, ifd0={271: "Other", 272: "OTHERCAM"})


@dataclass(frozen=True)
class Fault:
    """One row: how the photos are spoilt, the options, and what the user must see."""

    name: str
    make: Callable[[Path], None]
    code: int = 0
    line: str | None = None       # a line of stderr naming the file and the cause
    used: int | None = None       # photos mapped (of the report), when the map is made
    options: tuple[str, ...] = ("--mode", "quick")


PHOTO_FAULTS = [
    Fault("empty photo", write("EMPTY.JPG", b""), line=r"EMPTY\.JPG.*empty file", used=6),
    Fault("truncated photo", truncate, line=r"SIM_0004\.JPG.*truncated JPEG", used=5),
    Fault("not an image", write("notes.jpg", b"flight notes\n"), line=r"notes\.jpg.*not a JPEG or TIFF", used=6),
    Fault("PNG, HEIC and DNG among the JPEGs", other_formats, line=r"SIM_0099\.png: rejected: PNG is not read", used=6),
    Fault("two files with the same content", lambda f: shutil.copy(f / "SIM_0001.JPG", f / "SIM_0001 copy.JPG"),
          line=r"SIM_0001( copy)?\.JPG: rejected: the same file as SIM_0001( copy)?\.JPG", used=6),
    Fault("EXIF orientation 6", turned(6), used=6),
    Fault("EXIF orientation 8", turned(8), used=6),
    Fault("photos from two cameras", two_cameras, used=6),
    Fault("a photo of another site", lambda f: resave(f / "SIM_0004.JPG", gps={2: (52.0, 0.0, 0.0)}),
          line=r"SIM_0004\.JPG: rejected: lies 5\d\d km from the other photos", used=5),
    Fault("GPS 0, 0", lambda f: resave(f / "SIM_0002.JPG", gps={2: (0.0, 0.0, 0.0), 4: (0.0, 0.0, 0.0)}),
          line=r"SIM_0002\.JPG: rejected: GPS position 0, 0 is not a fix", used=5),
    Fault("a clock 20 years off", lambda f: resave(f / "SIM_0003.JPG", exif={0x9003: "2006:06:01 10:00:00"}),
          line=r"SIM_0003\.JPG: taken 2006-06-01.*20\.0 years.*clock was not set", used=6),
    Fault("a 100 MP photo", huge, used=6),
    Fault("a thermal frame among the RGB photos", grey,
          line=r"SIM_0002\.JPG: rejected: a thermal photo among RGB ones: map them apart", used=5),
    Fault("names with spaces and non-ASCII letters", renamed, used=6),
    Fault("most photos without GPS", strip_gps(*(f"SIM_000{i}.JPG" for i in range(1, 6))),
          line=r"5 of 6 rejected: no GPS position.*SIM_0001\.JPG, SIM_0002\.JPG, SIM_0003\.JPG and 2 more.*geotag",
          used=1),
    Fault("no photo with GPS", strip_gps(*(f"SIM_000{i}.JPG" for i in range(1, 7))), code=1,
          line=r"^Error: .*none of the photos has a GPS position"),
]


@pytest.fixture(scope="module")
def tiny(rendered) -> Path:
    return rendered(TINY)


@pytest.fixture(scope="module")
def tiny_map(tiny, tmp_path_factory) -> Path:
    """The quick-mode map of the unspoilt photos."""
    out = tmp_path_factory.mktemp("tiny_map")
    assert aeromap("map", tiny / "images", "-o", out, "--mode", "quick", "--quiet").returncode == 0
    return out


def spoilt(tiny: Path, tmp_path: Path, make: Callable[[Path], None]) -> Path:
    folder = tmp_path / "photos"
    shutil.copytree(tiny / "images", folder)
    make(folder)
    return folder


@pytest.mark.parametrize("fault", PHOTO_FAULTS, ids=lambda f: f.name)
def test_photo_fault(fault: Fault, tiny, tiny_map, tmp_path):
    photos = spoilt(tiny, tmp_path, fault.make)
    before = snapshot(photos)
    out = tmp_path / "out"
    result = aeromap("map", photos, "-o", out, *fault.options, "--quiet")
    assert result.returncode == fault.code, result.stderr
    assert "Traceback" not in result.stderr
    if fault.line:
        the_line(result.stderr, fault.line)
    assert snapshot(photos) == before
    report = json.loads((out / "report.json").read_text())
    if fault.code:
        assert "error" in report and (out / "stages" / "photos.json").exists() is False
        return
    assert report["photos_used"] == fault.used and (out / "orthophoto.tif").exists()


@pytest.mark.parametrize("fault", [f for f in PHOTO_FAULTS if f.name in (
    "EXIF orientation 6", "EXIF orientation 8", "a clock 20 years off", "a 100 MP photo",
    "names with spaces and non-ASCII letters")], ids=lambda f: f.name)
def test_photo_fault_leaves_the_map_as_it_was(fault: Fault, tiny, tiny_map, tmp_path):
    """A photo stored turned with its orientation, a wrong clock, a photo of 37.5 times the
    pixels, or other names: the same map (within JPEG re-encoding and resampling)."""
    photos = spoilt(tiny, tmp_path, fault.make)
    out = tmp_path / "out"
    assert aeromap("map", photos, "-o", out, *fault.options, "--quiet").returncode == 0
    ours, clean = ortho_pixels(out).astype(int), ortho_pixels(tiny_map).astype(int)
    assert ours.shape == clean.shape
    both = (ours[3] > 0) & (clean[3] > 0)
    assert both.mean() > 0.95 * (clean[3] > 0).mean()
    assert np.median(np.abs(ours[:3] - clean[:3])[:, both]) <= 3


def test_the_most_lack_gps_summary_is_one_line(tiny, tmp_path):
    photos = spoilt(tiny, tmp_path, strip_gps(*(f"SIM_000{i}.JPG" for i in range(1, 6))))
    result = aeromap("map", photos, "-o", tmp_path / "out", "--mode", "quick", "--quiet")
    assert sum("GPS" in line for line in result.stderr.splitlines()) == 1, result.stderr


@pytest.mark.slow
def test_two_cameras_are_calibrated_each_on_its_own(small_survey, tmp_path):
    photos = tmp_path / "photos"
    shutil.copytree(small_survey / "images", photos)
    for path in sorted(photos.glob("*.JPG"))[::2]:
        resave(path, ifd0={271: "Other", 272: "OTHERCAM"})
    result = aeromap("map", photos, "-o", tmp_path / "out", "--resolution", "0.1", "--quiet")
    assert result.returncode == 0, result.stderr
    sfm = json.loads((tmp_path / "out" / "report.json").read_text())["stages"]["sfm"]
    assert sfm["cameras"] == 2 and sfm["registered"] == 8


@pytest.mark.slow
def test_photos_stored_turned_are_adjusted_as_the_upright_ones(small_survey, uninterrupted, tmp_path):
    """Full mode with two photos stored turned (orientations 6 and 8): features, camera model and
    orthophoto all see them upright, so they register where the upright photos did."""
    photos = tmp_path / "photos"
    shutil.copytree(small_survey / "images", photos)
    turned(6, "SIM_0003.JPG")(photos)
    turned(8, "SIM_0006.JPG")(photos)
    result = aeromap("map", photos, "-o", tmp_path / "out", "--resolution", "0.1", "--quiet")
    assert result.returncode == 0, result.stderr
    sfm = json.loads((tmp_path / "out" / "report.json").read_text())["stages"]["sfm"]
    assert sfm["registered"] == 8 and sfm["cameras"] == 1          # upright, they are the same camera
    ours = {i["image"]: i for i in json.loads((tmp_path / "out" / "cameras.json").read_text())["images"]}
    clean = {i["image"]: i for i in json.loads((uninterrupted["full"] / "cameras.json").read_text())["images"]}
    for name in ("SIM_0003.JPG", "SIM_0006.JPG"):
        assert (ours[name]["camera"]["width"], ours[name]["camera"]["height"]) == (800, 600)   # stored 600 × 800
        assert np.linalg.norm(np.subtract(ours[name]["center"], clean[name]["center"])) < 0.1


# ----------------------------------------------------------------------------- DEM and DSM


def dem_variant(tiny: Path, folder: Path, name: str) -> Path:
    """The survey's true DTM as a user might give it wrongly."""
    with rasterio.open(tiny / "truth" / "dtm.tif") as src:
        heights, profile, bounds = src.read(1), src.profile, src.bounds
    changes = {
        "labelled in degrees": {"crs": "EPSG:4326"},
        "in the next UTM zone": {"crs": "EPSG:32633"},
        "without a CRS": {"crs": None},
        "beside the photos": {"transform": from_origin(bounds.left + 5000, bounds.top, *src.res)},
        "in feet": {"heights": heights / 0.3048},
        "on the ellipsoid": {"heights": heights + 48.0},
    }[name]
    path = folder / f"dem {name}.tif"
    values = changes.pop("heights", heights)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
        with rasterio.open(path, "w", **{**profile, **changes}) as dst:
            dst.write(values.astype("float32"), 1)
    return path


DEM_FAULTS = [
    ("labelled in degrees", r"dem labelled in degrees\.tif: its CRS \(EPSG:4326\) is in degrees but its extent"),
    ("in the next UTM zone", r"dem in the next UTM zone\.tif: does not cover the photos.* km from them"),
    ("without a CRS", r"dem without a CRS\.tif: the DEM has no CRS.*gdal_edit"),
    ("beside the photos", r"dem beside the photos\.tif: does not cover the photos"),
    ("in feet", r"dem in feet\.tif: .*look like feet"),
    ("on the ellipsoid", r"dem on the ellipsoid\.tif: .*\+4\d\.\d m from the photos' take-off height.*vertical datum"),
]


@pytest.mark.parametrize("name, line", DEM_FAULTS, ids=[name for name, _ in DEM_FAULTS])
def test_dem_fault(name, line, tiny, tmp_path):
    dem = dem_variant(tiny, tmp_path, name)
    before = snapshot(tmp_path)
    result = aeromap("map", tiny / "images", "-o", tmp_path / "out", "--mode", "quick", "--dem", dem, "--quiet")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    the_line(result.stderr, "^Error: .*" + line)
    assert snapshot(tmp_path, skip=tmp_path / "out") == before
    assert not (tmp_path / "out" / "orthophoto.tif").exists()


def test_a_right_dem_under_wrong_gps_altitudes_maps_with_the_takeoff_height(tiny, tmp_path):
    """The DEM is right, the photos' GPS altitudes 48 m off (DJI's geoid mix-up, here the DEM
    shifted instead): with the take-off point's height on the DEM, the same map as over a DEM on
    the photos' datum."""
    from aeromap.photos import scan
    from aeromap.poses import takeoff_height

    takeoff = takeoff_height(scan(tiny / "images").photos)
    shifted, right = dem_variant(tiny, tmp_path, "on the ellipsoid"), tiny / "truth" / "dtm.tif"
    for dem, out, options in ((shifted, "shifted", ["--takeoff-height", takeoff + 48.0]), (right, "right", [])):
        result = aeromap("map", tiny / "images", "-o", tmp_path / out, "--mode", "quick", "--quiet", "--dem", dem,
                         *options)
        assert result.returncode == 0, result.stderr
    np.testing.assert_array_equal(ortho_pixels(tmp_path / "shifted"), ortho_pixels(tmp_path / "right"))


def test_an_orthophoto_given_as_the_dem_is_named(tiny, tiny_map, tmp_path):
    result = aeromap("map", tiny / "images", "-o", tmp_path / "out", "--mode", "quick", "--quiet",
                     "--dem", tiny_map / "orthophoto.tif")
    assert result.returncode == 1
    the_line(result.stderr, r"^Error: .*orthophoto\.tif: an image of 4 bands, not a DEM")


def test_a_dsm_in_feet_is_told_apart_too(tiny, tmp_path):
    dsm = dem_variant(tiny, tmp_path, "in feet")
    result = aeromap("map", tiny / "images", "-o", tmp_path / "out", "--mode", "true", "--dsm", dsm, "--quiet")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    the_line(result.stderr, r"^Error: .*dem in feet\.tif: .*look like feet")


# ----------------------------------------------------------------------------- outputs


def test_an_output_folder_that_is_a_file(tiny, tmp_path):
    (tmp_path / "out").write_text("not a folder")
    result = aeromap("map", tiny / "images", "-o", tmp_path / "out", "--mode", "quick", "--quiet")
    assert result.returncode == 1
    the_line(result.stderr, r"^Error: .*out: is a file, not a folder")
    assert (tmp_path / "out").read_text() == "not a folder"


def test_the_photo_folder_as_output_is_refused(tiny, tmp_path):
    photos = spoilt(tiny, tmp_path, lambda folder: None)
    before = snapshot(photos)
    result = aeromap("map", photos, "-o", photos, "--mode", "quick", "--quiet")
    assert result.returncode == 1
    the_line(result.stderr, r"^Error: .*photos: is the photo folder")
    assert snapshot(photos) == before


def test_an_output_folder_inside_the_photo_folder(tiny, tiny_map, tmp_path):
    photos = spoilt(tiny, tmp_path, lambda folder: None)
    before = snapshot(photos)
    for _ in range(2):                              # the second run must not take the outputs for photos
        result = aeromap("map", photos, "-o", photos / "map", "--mode", "quick", "--quiet")
        assert result.returncode == 0, result.stderr
    assert snapshot(photos, skip=photos / "map") == before
    np.testing.assert_array_equal(ortho_pixels(photos / "map"), ortho_pixels(tiny_map))


# ----------------------------------------------------------------------------- a full disk


def can_mount_tmpfs() -> str | None:
    """How to mount a tmpfs here: '' as root, 'unshare' in a user namespace, None if neither."""
    probe = "d=$(mktemp -d) && mount -t tmpfs -o size=64k tmpfs $d && umount $d && rmdir $d"
    if os.geteuid() == 0 and subprocess.run(["sh", "-c", probe], capture_output=True).returncode == 0:
        return ""
    if shutil.which("unshare") and subprocess.run(["unshare", "-rm", "sh", "-c", probe],
                                                  capture_output=True).returncode == 0:
        return "unshare"
    return None


def on_a_small_disk(script: str, disk: Path, kib: int) -> subprocess.CompletedProcess:
    """Run the shell ``script`` with a tmpfs of ``kib`` KiB mounted at ``disk`` ($DISK), and
    the aeromap command line as $AEROMAP; the tmpfs is copied to ``disk``.kept before unmounting."""
    how = can_mount_tmpfs()
    if how is None:
        pytest.skip("cannot mount a tmpfs here (neither root nor user namespaces): no small disk to fill")
    disk.mkdir()
    command = disk.parent / "aeromap.sh"
    command.write_text(f'#!/bin/sh\nexec "{sys.executable}" -c "from aeromap.cli import main; main()" "$@"\n')
    command.chmod(0o755)
    body = (f'mount -t tmpfs -o size={kib}k tmpfs "$DISK" && {{ {script} ; }}; rc=$?; '
            f'cp -a "$DISK" "$DISK.kept"; umount "$DISK"; exit $rc')
    env = {**os.environ, "DISK": str(disk), "AEROMAP": str(command)}
    command = ["sh", "-c", body] if how == "" else ["unshare", "-rm", "sh", "-c", body]
    return subprocess.run(command, capture_output=True, text=True, env=env, timeout=900)


#: What fills the disk, the free space left (KiB), the file the message must name.
DISK_FULL = [
    ("the orthophoto", "map", 64, "orthophoto.tif"),
    ("the tiles", "tiles", 48, r"\.png"),
]


@pytest.mark.parametrize("what, command, free_kib, named", DISK_FULL, ids=[row[0] for row in DISK_FULL])
def test_a_full_disk_is_named_and_resume_finishes(what, command, free_kib, named, tiny, tiny_map, tmp_path):
    """The disk fills while writing ``what``: one line names the file and "no space left", the
    finished stages stay, and after freeing space ``--resume`` finishes with the same map."""
    images = tiny / "images"
    if command == "map":
        run = f'$AEROMAP map "{images}" -o "$DISK/out" --mode quick --quiet'
        again = f'$AEROMAP map "{images}" -o "$DISK/out" --mode quick --quiet --resume'
    else:
        run = f'$AEROMAP tiles "{tiny_map / "orthophoto.tif"}" -o "$DISK/out" --quiet'
        again = run
    fill = f'head -c $(( $(df -k --output=avail "$DISK" | tail -1) * 1024 - {free_kib * 1024} )) /dev/zero > "$DISK/filler"'
    logs = tmp_path / "logs"                           # beside the small disk, not on it
    logs.mkdir()
    script = (f'{fill}; {run} > "{logs}/first.out" 2> "{logs}/first.err"; echo $? > "{logs}/first.rc"; '
              f'rm "$DISK/filler"; {again} > "{logs}/second.out" 2> "{logs}/second.err"; echo $? > "{logs}/second.rc"')
    disk = tmp_path / "disk"
    done = on_a_small_disk(script, disk, 4096)
    kept = Path(f"{disk}.kept")
    assert done.returncode == 0, done.stderr
    first_err = (logs / "first.err").read_text()
    assert (logs / "first.rc").read_text().strip() == "1", first_err
    assert "Traceback" not in first_err
    the_line(first_err, rf"^Error: .*{named}: no space left on the device")
    assert (logs / "second.rc").read_text().strip() == "0", (logs / "second.err").read_text()
    if command == "map":
        assert "free some space and run the same command with --resume" in first_err
        report = json.loads((kept / "out" / "report.json").read_text())
        assert report["stages"]["terrain"]["resumed"] == (what != "the DTM") and "error" not in report
        np.testing.assert_array_equal(ortho_pixels(kept / "out"), ortho_pixels(tiny_map))
    else:
        assert (kept / "out" / "index.html").exists()
    assert not list((kept / "out").rglob(".*tmp-*")) and not list((kept / "out").rglob("*.part"))


INJECTED = [("dtm.tif", errno.ENOSPC, "no space left on the device"),
            ("report.json", errno.ENOSPC, "no space left on the device"),
            ("orthophoto.tif", errno.EACCES, r"cannot be written here \(permission denied\)")]


@pytest.mark.parametrize("name, code, cause", INJECTED, ids=[f"{n}-{errno.errorcode[c]}" for n, c, _ in INJECTED])
def test_a_file_that_cannot_be_written_is_named(name, code, cause, tiny, tiny_map, tmp_path, monkeypatch):
    """The disk fills just as the DTM or the report is written (a few KiB each, so by injection:
    their write fails with ENOSPC), or the folder refuses the orthophoto: the message names the
    file and the cause, the finished stages stay, and ``--resume`` finishes the job."""
    real = os.replace

    def full_disk_at(src, dst, *args, **kwargs):
        if Path(dst).name == name:
            raise (PermissionError if code == errno.EACCES else OSError)(code, os.strerror(code), str(dst))
        return real(src, dst, *args, **kwargs)

    command = ["map", str(tiny / "images"), "-o", str(tmp_path / "out"), "--mode", "quick", "--quiet"]
    with monkeypatch.context() as patch:
        patch.setattr(os, "replace", full_disk_at)
        result = CliRunner().invoke(main, command)
    assert result.exit_code == 1
    the_line(result.stderr, rf"^Error: .*{name}: {cause}.*kept: the stages photos, poses")
    assert not list((tmp_path / "out").rglob(".*tmp-*"))
    assert CliRunner().invoke(main, [*command, "--resume"]).exit_code == 0
    np.testing.assert_array_equal(ortho_pixels(tmp_path / "out"), ortho_pixels(tiny_map))


def test_a_full_disk_under_the_colmap_database_is_named(tiny, tmp_path, monkeypatch):
    """SQLite's "database or disk is full" from the sfm stage (by injection): the same one line."""
    import aeromap.pipeline

    def full(*args, **kwargs):
        raise RuntimeError("SQLite error: database or disk is full")

    monkeypatch.setattr(aeromap.pipeline, "reconstruct", full)
    result = CliRunner().invoke(main, ["map", str(tiny / "images"), "-o", str(tmp_path / "out"), "--quiet"])
    assert result.exit_code == 1
    the_line(result.stderr, r"^Error: .*out: no space left on the device \(SQLite error: database or disk is "
                            r"full\); kept: the stages photos, poses .*--resume")


def test_photos_in_subfolders_are_pointed_to(tiny, tmp_path):
    shutil.copytree(tiny / "images", tmp_path / "card" / "DCIM")
    result = aeromap("map", tmp_path / "card", "-o", tmp_path / "out", "--mode", "quick", "--quiet")
    assert result.returncode == 1
    the_line(result.stderr, r"^Error: .*card: no JPEG or TIFF photos found \(subfolders are not searched; "
                            r"photos are in: DCIM\)")


def test_an_unforeseen_error_is_one_line_too(tiny, tmp_path, monkeypatch):
    """A fault aeromap did not foresee (here a bug injected into the terrain stage): one line
    naming it, no traceback unless -v, the finished stages kept."""
    import aeromap.pipeline

    def broken(*args, **kwargs):
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr(aeromap.pipeline, "load_terrain", broken)
    result = CliRunner().invoke(main, ["map", str(tiny / "images"), "-o", str(tmp_path / "out"), "--mode", "quick",
                                       "--quiet"])
    assert result.exit_code == 1 and "Traceback" not in result.stderr
    the_line(result.stderr, r"^Error: unexpected ZeroDivisionError: float division by zero \(the traceback: run "
                            r"with -v")
    assert (tmp_path / "out" / "stages" / "poses.json").exists()


# ----------------------------------------------------------------------------- interruptions


def start_map(images: Path, out: Path, *options: str, verbose: bool = True) -> subprocess.Popen:
    """``aeromap [-v] map`` in its own process group; with ``verbose``, logging each stage as it starts."""
    return subprocess.Popen([*CLI, *(["-v"] if verbose else []), "map", str(images), "-o", str(out), "--resolution",
                             "0.1", "--quiet", *options], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def wait_for_stage(proc: subprocess.Popen, stage: str, timeout: float = 600) -> bool:
    """Read the run's log until ``stage`` starts; False if the run ended first."""
    deadline = time.time() + timeout
    for line in proc.stderr:
        if f"stage {stage}: started" in line:
            return True
        if time.time() > deadline:
            break
    return False


@pytest.fixture(scope="module")
def uninterrupted(small_survey, tmp_path_factory) -> dict[str, Path]:
    """Full and true mode maps of the small survey, run to the end without a stop."""
    outs = {}
    for mode in ("full", "true"):
        out = outs[mode] = tmp_path_factory.mktemp(f"uninterrupted_{mode}")
        proc = start_map(small_survey / "images", out, "--mode", mode)
        proc.communicate()
        assert proc.returncode == 0
    return outs


KILLS = [(mode, stage) for mode, stages in (("full", ("photos", "poses", "sfm", "terrain", "ortho")),
                                            ("true", ("sfm", "terrain", "dsm", "ortho"))) for stage in stages]


@pytest.mark.slow
@pytest.mark.parametrize("mode, stage", KILLS, ids=[f"{m}-{s}" for m, s in KILLS])
def test_sigkill_then_resume_gives_the_same_map(mode, stage, small_survey, uninterrupted, tmp_path):
    out = tmp_path / "out"
    proc = start_map(small_survey / "images", out, "--mode", mode)
    started = wait_for_stage(proc, stage)
    time.sleep({"sfm": 1.0, "dsm": 1.0, "ortho": 0.5}.get(stage, 0.0))     # into the stage's work
    os.killpg(proc.pid, signal.SIGKILL)                # the main process and its workers
    proc.wait()
    assert started, f"the run ended before stage {stage}"
    resumed = aeromap("map", small_survey / "images", "-o", out, "--mode", mode, "--resolution", "0.1", "--quiet",
                      "--resume")
    assert resumed.returncode == 0, resumed.stderr
    np.testing.assert_array_equal(ortho_pixels(out), ortho_pixels(uninterrupted[mode]))
    assert not [p for p in out.rglob(".*") if ".tmp-" in p.name], "half-written files of the killed run are left"


@pytest.mark.slow
@pytest.mark.parametrize("workers", [[], ["--workers", "2"]], ids=["local pool", "dask cluster"])
def test_ctrl_c_stops_within_seconds_says_where_and_exits_130(workers, small_survey, uninterrupted, tmp_path):
    out = tmp_path / "out"
    proc = start_map(small_survey / "images", out, *workers, verbose=False)    # as a user runs it: no -v
    deadline = time.time() + 300
    while not (out / "stages" / "poses.json").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)                               # the sfm stage starts as the poses' report is written
    time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGINT)                 # as the terminal sends it: to the whole group
    stopped = time.time()
    _, stderr = proc.communicate(timeout=60)
    assert time.time() - stopped < 10
    assert proc.returncode == 130 and "Traceback" not in stderr
    the_line(stderr, r"^Stopped: interrupted in stage sfm; kept: the stages photos, poses in .*--resume")
    assert (out / "stages" / "poses.json").exists() and "interrupted" in json.loads(
        (out / "report.json").read_text())["error"]
    resumed = aeromap("map", small_survey / "images", "-o", out, "--resolution", "0.1", "--quiet", "--resume")
    assert resumed.returncode == 0
    np.testing.assert_array_equal(ortho_pixels(out), ortho_pixels(uninterrupted["full"]))


# ----------------------------------------------------------------------------- SfM that goes wrong


def blank(folder: Path) -> None:
    """Every photo a flat grey (its tags kept): no tie points at all."""
    for path in sorted(folder.glob("*.JPG")):
        with Image.open(path) as src:
            grey = Image.new("RGB", src.size, (128, 128, 128))
        resave(path, grey)


def gps_doubled(folder: Path) -> None:
    """The GPS positions spread to twice their distances from the first photo: tags the photos
    contradict (as a wrong datum or scale would)."""
    def degrees(value) -> float:
        d, m, s = (float(v) for v in value)
        return d + m / 60 + s / 3600

    def dms(value: float) -> tuple[float, float, float]:
        d = int(value)
        m = int((value - d) * 60)
        return float(d), float(m), (value - d - m / 60) * 3600

    paths = sorted(folder.glob("*.JPG"))
    with Image.open(paths[0]) as src:
        gps = src.getexif().get_ifd(0x8825)
    lat0, lon0 = degrees(gps[2]), degrees(gps[4])
    for path in paths:
        with Image.open(path) as src:
            gps = src.getexif().get_ifd(0x8825)
        lat, lon = degrees(gps[2]), degrees(gps[4])
        resave(path, gps={2: dms(2 * lat - lat0), 4: dms(2 * lon - lon0)})


#: Two flight lines side by side with no side overlap: the block breaks into two pieces.
APART = SurveySpec(**{**SMALL_SURVEY.__dict__, "side_overlap": 0.0})

SFM_FAULTS = [
    ("no tie points", SMALL_SURVEY, blank, r"reconstruction is not used \(the photos could not be tied together"),
    ("GPS the photos contradict", SMALL_SURVEY, gps_doubled, r"reconstruction is not used \(its scale is"),
    ("a block in two pieces", APART, lambda folder: None, r"4 photos could not be registered.*placed by their tags"),
]


@pytest.mark.slow
@pytest.mark.parametrize("name, survey, make, line", SFM_FAULTS, ids=[row[0] for row in SFM_FAULTS])
def test_sfm_fault_falls_back_to_the_tags(name, survey, make, line, rendered, tmp_path):
    photos = tmp_path / "photos"
    shutil.copytree(rendered(survey) / "images", photos)
    make(photos)
    result = aeromap("map", photos, "-o", tmp_path / "out", "--resolution", "0.1", "--quiet")
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr
    the_line(result.stderr, "^warning: .*" + line)
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["photos_used"] == 8
    if name == "a block in two pieces":
        assert len(report["stages"]["sfm"]["placed_by_tags"]) == 4
    else:
        assert report["poses_from_tags"].startswith("the reconstruction is not used")


@pytest.mark.slow
def test_the_four_oblique_dji_frames_fall_back_to_their_tags(tmp_path):
    """Four oblique frames share too few tie points to trust: full mode says so and maps them by
    their tags (the issue's alternative to a map within 2 m of ODM's cameras)."""
    images = shared("orthority_testdata", "odm", "images")
    result = aeromap("map", images, "-o", tmp_path / "out", "--quiet")
    assert result.returncode == 0 and "Traceback" not in result.stderr
    the_line(result.stderr, r"^warning: full mode: the reconstruction is not used \(too few tie points")
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["photos_used"] == 4 and "too few tie points" in report["poses_from_tags"]
    quick = aeromap("map", images, "-o", tmp_path / "quick", "--mode", "quick", "--quiet")
    assert quick.returncode == 0
    assert json.loads((tmp_path / "quick" / "cameras.json").read_text())["images"] == \
        json.loads((tmp_path / "out" / "cameras.json").read_text())["images"]
