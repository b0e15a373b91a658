"""Drone photos: size, time, position and attitude from EXIF and XMP; scan a folder of photos.

Only the file headers are read (never the pixels), so a folder of a hundred 12 MP photos scans in
a few seconds. Sources, in order of preference:

* position: EXIF GPS (or the EXIF copy GDAL keeps in a TIFF's ``GDALMetadata``), then DJI XMP
  (``drone-dji:GpsLatitude`` / ``GpsLongtitude`` / ``AbsoluteAltitude``);
* attitude: DJI XMP ``drone-dji:Gimbal*Degree`` / ``Flight*Degree``; Parrot
  ``drone-parrot:Camera*Degree`` / ``Drone*Degree``; ``Camera:Yaw/Pitch/Roll`` (MicaSense, Sentera,
  Sequoia), whose pitch is 0 at nadir and is turned into DJI's convention (−90 at nadir).

Angles follow docs/coordinates.md (DJI convention). Every failure to read one photo raises
:class:`~aeromap.errors.PhotoError` naming the file and the reason.
"""

from __future__ import annotations

import hashlib
import html
import logging
import math
import re
import statistics
import struct
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, fields, replace
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

from PIL import Image, UnidentifiedImageError

from aeromap.camera import Camera
from aeromap.errors import IncompletePhotoError, InputError, PhotoError

log = logging.getLogger(__name__)

#: Extensions of the photos aeromap reads (compared lower-case).
PHOTO_EXTENSIONS = frozenset({".jpg", ".jpeg", ".tif", ".tiff"})
#: Extensions of other image formats: not read, but reported rather than silently ignored.
OTHER_IMAGE_EXTENSIONS = frozenset({
    ".png", ".dng", ".heic", ".heif", ".webp", ".bmp", ".gif", ".jp2", ".raw", ".cr2", ".cr3",
    ".nef", ".arw", ".rw2", ".orf", ".raf", ".srw", ".insp",
})

NO_GPS = "no GPS position in EXIF or XMP"

_JPEG_HEAD_BYTES = 256 * 1024  # XMP of JPEGs sits in the APP1 segments near the start
_EOI_WINDOW_BYTES = 64 * 1024  # how far from the end a JPEG's end-of-image marker may be
_EXIF_IFD, _GPS_IFD = 0x8769, 0x8825
_QUARTER_TURNS = frozenset({5, 6, 7, 8})  # EXIF orientations that swap width and height
_TIFF_XMP_TAG, _GDAL_METADATA_TAG, _BITS_PER_SAMPLE_TAG = 700, 42112, 258

#: Errors Pillow and the parsers below raise on broken files; wrapped into PhotoError.
_READ_ERRORS = (
    OSError, SyntaxError, ValueError, EOFError, struct.error, IndexError, KeyError, TypeError,
    ZeroDivisionError, OverflowError, Image.DecompressionBombError,
)

# EXIF tag ids by name, in the IFD Pillow keeps them in.
_IFD0_TAGS = {271: "Make", 272: "Model", 274: "Orientation", 306: "DateTime"}
_EXIF_TAGS = {
    36867: "DateTimeOriginal", 37386: "FocalLength", 41989: "FocalLengthIn35mmFilm",
    41486: "FocalPlaneXResolution", 41488: "FocalPlaneResolutionUnit",
}
_GPS_TAGS = {
    1: "GPSLatitudeRef", 2: "GPSLatitude", 3: "GPSLongitudeRef", 4: "GPSLongitude",
    5: "GPSAltitudeRef", 6: "GPSAltitude",
}
#: Millimetres per FocalPlaneResolutionUnit (2 inch, 3 cm, 4 mm, 5 µm; 1 "none" taken as inch).
_MM_PER_UNIT = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}

# Attitude tags: (yaw, pitch, roll) names and the offset that turns the pitch into DJI's.
_GIMBAL_TAGS = (
    (("drone-dji:GimbalYawDegree", "drone-dji:GimbalPitchDegree",
      "drone-dji:GimbalRollDegree"), 0.0),
    (("drone-parrot:CameraYawDegree", "drone-parrot:CameraPitchDegree",
      "drone-parrot:CameraRollDegree"), 0.0),
    (("Camera:Yaw", "Camera:Pitch", "Camera:Roll"), -90.0),  # body frame, pitch 0 = nadir
)
_FLIGHT_TAGS = (
    (("drone-dji:FlightYawDegree", "drone-dji:FlightPitchDegree",
      "drone-dji:FlightRollDegree"), 0.0),
    (("drone-parrot:DroneYawDegree", "drone-parrot:DronePitchDegree",
      "drone-parrot:DroneRollDegree"), 0.0),
)
_XMP_LAT = ("drone-dji:GpsLatitude", "drone-dji:Latitude")
_XMP_LON = ("drone-dji:GpsLongtitude", "drone-dji:GpsLongitude", "drone-dji:Longitude")

#: Camera models (upper case) that take thermal frames; thermal only at a thermal resolution.
THERMAL_MODELS = frozenset({
    "XT", "XT2", "XTS", "ZH20T", "H20T", "ZH20N", "H30T", "M2EA", "M30T", "M3T", "M3TD",
    "MAVIC2-ENTERPRISE-ADVANCED",
})
#: Sensor sizes of thermal cores (640×480 only counts for FLIR-made cameras).
THERMAL_SIZES = frozenset({(640, 512), (336, 256), (320, 256), (160, 120)})

_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
_DATETIME = re.compile(r"(\d{4})[:\-](\d{2})[:\-](\d{2})[ T](\d{2}):(\d{2}):(\d{2})")
_XMP_PACKET = re.compile(rb"<x:xmpmeta.*?</x:xmpmeta>", re.DOTALL)
_XMP_PACKET_ESCAPED = re.compile(rb"&lt;x:xmpmeta.*?&lt;/x:xmpmeta&gt;", re.DOTALL)
_NAME = r"([A-Za-z_][\w.-]*):([A-Za-z_][\w.-]*)"
_XMP_ATTR = re.compile(_NAME + r"\s*=\s*(?:\"([^\"]*)\"|'([^']*)')")
_XMP_ELEMENT = re.compile(r"<" + _NAME + r"(?:\s[^<>]*?)?(?<!/)>([^<]*)</\1:\2\s*>")
_XMP_LIST = re.compile(
    r"<" + _NAME + r"(?:\s[^<>]*?)?(?<!/)>\s*"
    r"<rdf:(Seq|Bag|Alt)\b[^>]*>(.*?)</rdf:\3>\s*</\1:\2\s*>",
    re.DOTALL,
)
_XMP_LIST_ITEM = re.compile(r"<rdf:li\b[^>]*>([^<]*)</rdf:li>")
_GDAL_ITEM = re.compile(r"<Item\s+name=\"EXIF_(\w+)\"[^>]*>([^<]*)</Item>")


@dataclass(frozen=True)
class Attitude:
    """Yaw, pitch, roll in degrees, DJI convention (docs/coordinates.md).

    Yaw clockwise from true north, pitch 0 at the horizon and −90 straight down.
    """

    yaw: float
    pitch: float
    roll: float


@dataclass(frozen=True)
class Photo:
    """What aeromap knows about one photo, from its headers only."""

    path: Path
    width: int  # pixels as displayed (EXIF orientation applied, as OpenCV decodes them)
    height: int
    bands: int  # 1 for grey / radiometric thermal, 3 for RGB
    time: datetime | None  # DateTimeOriginal, else DateTime; naive local time as written
    make: str  # '' when absent
    model: str
    lat: float | None  # degrees (WGS 84)
    lon: float | None
    alt: float | None  # metres, as the photo reports it
    relative_alt: float | None  # metres above take-off (drone-dji:RelativeAltitude)
    gimbal: Attitude | None
    flight: Attitude | None
    focal_mm: float | None
    focal_35mm: float | None
    focal_plane_x_res_per_mm: float | None
    dewarp: str | None  # drone-dji:DewarpData as written
    thermal: bool

    @property
    def name(self) -> str:
        """The file name (``DJI_0018.JPG``)."""
        return self.path.name

    @property
    def has_gps(self) -> bool:
        """True when the photo has a horizontal position (not the 0, 0 of a camera without a fix)."""
        return _valid_position(self.lat, self.lon)

    @property
    def gps_problem(self) -> str | None:
        """Why the photo has no usable position, or None."""
        if self.has_gps:
            return None
        if self.lat is None or self.lon is None:
            return NO_GPS
        return f"GPS position {self.lat:g}, {self.lon:g} is not a fix (the camera had none)"

    def camera(self) -> Camera:
        """A distortion-free camera from the EXIF focal tags (raises InputError without any)."""
        return Camera.from_exif(
            self.width, self.height, self.focal_mm, self.focal_35mm, self.model,
            self.focal_plane_x_res_per_mm,
        )

    def to_dict(self) -> dict:
        """JSON-able form: path as str, time in ISO 8601, attitudes as dicts."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["path"] = str(self.path)
        out["time"] = self.time.isoformat() if self.time else None
        out["gimbal"] = asdict(self.gimbal) if self.gimbal else None
        out["flight"] = asdict(self.flight) if self.flight else None
        return out


@dataclass
class Rejected:
    """A file that cannot be used, and why (the ``photos_rejected`` entries of report.json)."""

    image: str
    reason: str


@dataclass
class Scan:
    """The usable photos of a folder, sorted by name, and the rejected files."""

    photos: list[Photo]
    rejected: list[Rejected]


# --- public functions ------------------------------------------------------------------------


def read_photo(path: str | Path) -> Photo:
    """Read one JPEG or TIFF photo's metadata without decoding its pixels.

    Raises :class:`PhotoError` ``"<name>: <reason>"`` for an empty, unreadable, unknown, corrupt
    or truncated file; no other exception escapes.
    """
    path = Path(path)
    try:
        return _read_photo(path)
    except PhotoError:
        raise
    except _READ_ERRORS as exc:
        raise PhotoError(f"{path.name}: unreadable metadata ({exc})") from exc


def scan(
    folder: str | Path,
    require_gps: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> Scan:
    """Read every JPEG/TIFF photo in ``folder`` (not recursive, sorted by name).

    Files that cannot be read, photos without a position when ``require_gps`` and files in other
    image formats (PNG, DNG …) are returned as :class:`Rejected` and logged one line per reason
    (:func:`summarise_rejected`); other files are ignored. ``progress(i, n)`` is called after
    each photo.
    Raises :class:`InputError` when ``folder`` is not a folder or holds no JPEG or TIFF photos.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    files = sorted((p for p in folder.iterdir() if p.is_file()), key=lambda p: p.name)
    photo_files = [p for p in files if p.suffix.lower() in PHOTO_EXTENSIONS]
    others = [p for p in files if p.suffix.lower() in OTHER_IMAGE_EXTENSIONS]
    if not photo_files:
        kinds = sorted({p.suffix.lower() for p in others})
        hint = f" (only other image formats: {', '.join(kinds)})" if kinds else _in_subfolders(folder)
        raise InputError(f"{folder}: no JPEG or TIFF photos found{hint}")
    result = Scan(photos=[], rejected=[])
    for path in others:
        result.rejected.append(Rejected(path.name, f"{path.suffix[1:].upper()} is not read: convert it to JPEG or TIFF"))
    for i, path in enumerate(photo_files, start=1):
        _scan_one(path, require_gps, result)
        if progress is not None:
            progress(i, len(photo_files))
    summarise_rejected(result.rejected, len(files), folder)
    return result


def one_survey(found: Scan, folder: Path) -> Scan:
    """The photos of :func:`scan` fit to be mapped as one survey: repeats of the same file,
    photos far from the others and photos of the other kind (thermal among RGB, or RGB among
    thermal) rejected, said one line per reason; implausible times forgotten."""
    photos, copies = _drop_copies(found.photos)
    photos, far = far_from_the_others(photos)
    photos, other_kind = _one_kind(photos)
    summarise_rejected(copies + far + other_kind, len(found.photos) + len(found.rejected), folder)
    return Scan(_forget_implausible_times(photos), [*found.rejected, *copies, *far, *other_kind])


def _one_kind(photos: list[Photo]) -> tuple[list[Photo], list[Rejected]]:
    """The photos of the kind most of them are (thermal or RGB), and the others rejected: a
    thermal camera's frames (DJI's ``_T``) in the mosaic of the visible one would spoil it."""
    thermal = sum(p.thermal for p in photos)
    keep_thermal = thermal > len(photos) - thermal
    kind, other = ("thermal", "RGB") if keep_thermal else ("RGB", "thermal")
    reason = f"a {other} photo among {kind} ones: map them apart (aeromap sort puts them in rgb/ and thermal/)"
    return ([p for p in photos if p.thermal == keep_thermal],
            [Rejected(p.name, reason) for p in photos if p.thermal != keep_thermal])


def _in_subfolders(folder: Path) -> str:
    """A hint naming the subfolders that hold photos (they are not searched), or ''."""
    holding = sorted(sub.name for sub in folder.iterdir() if sub.is_dir()
                     and any(p.suffix.lower() in PHOTO_EXTENSIONS for p in sub.iterdir()))
    return f" (subfolders are not searched; photos are in: {', '.join(holding[:3])})" if holding else ""


def summarise_rejected(rejected: list[Rejected], total: int, folder: Path) -> None:
    """Log the rejected files one line per reason (:func:`rejection_lines`), not one per file."""
    for line in rejection_lines(rejected, total, folder):
        log.warning("%s", line)


def rejection_lines(rejected: list[Rejected], total: int, folder: Path | None = None) -> list[str]:
    """One line per reason: the file (in ``folder``) and why; or, for several, how many of
    ``total`` files, why, and the first few names; when most lack a position, what to do."""
    by_reason: dict[str, list[str]] = {}
    for item in rejected:
        by_reason.setdefault(item.reason, []).append(item.image)
    lines = []
    for reason, names in by_reason.items():
        shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
        advice = ""
        if reason == NO_GPS and 2 * len(names) > total:
            advice = ("; aeromap places photos by their GPS: geotag them from the flight log "
                      "(e.g. exiftool -geotag track.gpx) or give their poses with --cameras")
        if len(names) == 1:
            lines.append(f"{folder / names[0] if folder else names[0]}: rejected: {reason}{advice}")
        else:
            lines.append(f"{f'{folder}: ' if folder else ''}{len(names)} of {total} rejected: {reason}: {shown}{advice}")
    return lines


#: A photo further than this from the others' median position belongs to another site.
FAR_FROM_THE_OTHERS_M = 20_000.0


def far_from_the_others(photos: list[Photo]) -> tuple[list[Photo], list[Rejected]]:
    """The photos near the others and, rejected, those further than :data:`FAR_FROM_THE_OTHERS_M`
    from the median position (a photo of another site, or a bad fix). Positions in degrees; the
    distance on a sphere of 6371 km, east by the cosine of the latitude. Photos without a
    position are kept (they are placed by their features)."""
    tagged = [p for p in photos if p.has_gps]
    if len(tagged) < 3:
        return photos, []
    lat0, lon0 = statistics.median(p.lat for p in tagged), statistics.median(p.lon for p in tagged)
    near, far = [p for p in photos if not p.has_gps], []
    for p in tagged:
        east = math.radians(p.lon - lon0) * math.cos(math.radians(lat0))
        away = 6_371_000.0 * math.hypot(math.radians(p.lat - lat0), east)
        if away <= FAR_FROM_THE_OTHERS_M:
            near.append(p)
        else:
            far.append(Rejected(p.name, f"lies {away / 1000:.0f} km from the other photos (another site?)"))
    return near, far


def _drop_copies(photos: list[Photo]) -> tuple[list[Photo], list[Rejected]]:
    """The photos without repeats of the same file content (the first by name is kept), and the
    repeats as rejected. Only files of equal size are hashed."""
    by_size: dict[int, list[Photo]] = {}
    for photo in photos:
        by_size.setdefault(photo.path.stat().st_size, []).append(photo)
    first_of: dict[str, str] = {}
    copies: dict[str, str] = {}
    for same_size in (group for group in by_size.values() if len(group) > 1):
        for photo in same_size:
            content = hashlib.sha256(photo.path.read_bytes()).hexdigest()
            if content in first_of:
                copies[photo.name] = first_of[content]
            else:
                first_of[content] = photo.name
    kept = [p for p in photos if p.name not in copies]
    return kept, [Rejected(name, f"the same file as {original}") for name, original in copies.items()]


#: A photo taken further than this from the median time of the others has a clock that was not set.
PLAUSIBLE_TIME_SPAN = timedelta(days=30)


def _forget_implausible_times(photos: list[Photo]) -> list[Photo]:
    """The photos, with the time of any taken implausibly far from the others' (a camera clock that
    was not set) dropped and said once: capture order then falls back to file names."""
    times = sorted(p.time for p in photos if p.time is not None)
    if len(times) < 3:
        return photos
    median = times[len(times) // 2]
    wrong = [p for p in photos if p.time is not None and abs(p.time - median) > PLAUSIBLE_TIME_SPAN]
    for p in wrong:
        years = abs(p.time - median).days / 365.25
        log.warning("%s: taken %s, %.1f years from the other photos (%s): its clock was not set; "
                    "its time is not used", p.name, p.time.isoformat(" "), years, median.date())
    wrong_names = {p.name for p in wrong}
    return [replace(p, time=None) if p.name in wrong_names else p for p in photos]


def is_thermal(
    *,
    bands: int,
    high_bit_depth: bool = False,
    xmp: Mapping[str, str] | None = None,
    stem: str = "",
    make: str = "",
    model: str = "",
    width: int = 0,
    height: int = 0,
) -> bool:
    """Tell a thermal frame from a visible one.

    Thermal when: one band or ≥ 16 bits per sample; FLIR XMP, an LWIR ``Camera:BandName`` or DJI
    ``ImageSource="InfraredCamera"``; a DJI ``*_T`` file name; or a thermal camera model (or FLIR
    make) at a thermal-core resolution.
    """
    xmp = xmp or {}
    if bands == 1 or high_bit_depth:
        return True
    if _xmp_says_thermal(xmp) or stem.upper().endswith("_T"):
        return True
    size = (max(width, height), min(width, height))
    flir = "FLIR" in make.upper() or "FLIR" in model.upper()
    if flir and (size in THERMAL_SIZES or size == (640, 480)):
        return True
    return model.strip().upper() in THERMAL_MODELS and size in THERMAL_SIZES


# --- reading one photo -----------------------------------------------------------------------


def _scan_one(path: Path, require_gps: bool, result: Scan) -> None:
    """Read ``path`` into ``result.photos`` or record why it is rejected."""
    try:
        photo = read_photo(path)
    except PhotoError as exc:
        reason = str(exc).removeprefix(f"{path.name}: ")
    else:
        if photo.has_gps or not require_gps:
            result.photos.append(photo)
            return
        reason = photo.gps_problem
    result.rejected.append(Rejected(image=path.name, reason=reason))


def _fail(path: Path, reason: str) -> PhotoError:
    return PhotoError(f"{path.name}: {reason}")


def _read_photo(path: Path) -> Photo:
    """The body of :func:`read_photo`: sniff, check, read the headers, build the Photo."""
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(_JPEG_HEAD_BYTES)
            kind = _sniff(head)
            tail = _read_tail(f, size) if kind == "JPEG" else b""
    except OSError as exc:
        raise _fail(path, f"cannot read file ({exc.strerror or exc})") from exc
    if size == 0:
        raise _fail(path, "empty file (0 bytes)")
    if kind is None:
        raise _fail(path, "not a JPEG or TIFF image (unknown format)")
    try:
        with warnings.catch_warnings():      # only the headers are read here: a large photo is no bomb
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(path)
    except UnidentifiedImageError as exc:
        raise _fail(path, f"corrupt {kind} header (not readable as an image)") from exc
    except Image.DecompressionBombError as exc:
        raise _fail(path, f"too large to decode ({exc})") from exc
    except _READ_ERRORS as exc:
        raise _fail(path, f"corrupt {kind} header ({exc})") from exc
    with img:
        if kind == "JPEG" and b"\xff\xd9" not in tail:
            raise IncompletePhotoError(f"{path.name}: truncated JPEG (no end-of-image marker)")
        exif = _exif_tags(img)
        xmp_bytes = head if kind == "JPEG" else _tiff_metadata_bytes(img)
        if kind == "TIFF":
            exif = {**_gdal_exif(xmp_bytes), **exif}
        xmp = parse_xmp(xmp_bytes)
        if kind == "TIFF" and not xmp:  # XMP elsewhere in the file: look everywhere
            xmp = parse_xmp(path.read_bytes())
        return _build_photo(path, img, exif, xmp)


def _sniff(head: bytes) -> str | None:
    """'JPEG', 'TIFF' or None from the first bytes of a file."""
    if head.startswith(b"\xff\xd8"):
        return "JPEG"
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "TIFF"
    return None


def _read_tail(f, size: int) -> bytes:
    """The last bytes of a file, never reaching into its first half (where headers live)."""
    f.seek(max(size - _EOI_WINDOW_BYTES, size // 2))
    return f.read()


def _build_photo(path: Path, img: Image.Image, exif: dict[str, Any], xmp: dict[str, str]) -> Photo:
    width, height = img.size
    orientation = _orientation(exif)
    if orientation in _QUARTER_TURNS:    # decoded turned a quarter: the size as displayed
        width, height = height, width
    bands = 3 if img.mode in ("P", "PA") else len(img.getbands())
    make = _clean_text(exif.get("Make")) or xmp.get("tiff:Make", "").strip()
    model = _clean_text(exif.get("Model")) or xmp.get("tiff:Model", "").strip()
    lat, lon = _position(exif, xmp)
    dewarp = xmp.get("drone-dji:DewarpData") if orientation == 1 else None  # in the sensor's axes
    return Photo(
        path=path, width=width, height=height, bands=bands,
        time=_parse_time(exif.get("DateTimeOriginal")) or _parse_time(exif.get("DateTime")),
        make=make, model=model, lat=lat, lon=lon, alt=_altitude(exif, xmp),
        relative_alt=_to_float(xmp.get("drone-dji:RelativeAltitude")),
        gimbal=_attitude(xmp, _GIMBAL_TAGS), flight=_attitude(xmp, _FLIGHT_TAGS),
        focal_mm=_positive(exif.get("FocalLength")),
        focal_35mm=_positive(exif.get("FocalLengthIn35mmFilm")),
        focal_plane_x_res_per_mm=_focal_plane_res(exif),
        dewarp=dewarp if dewarp else None,
        thermal=is_thermal(
            bands=bands, high_bit_depth=_high_bit_depth(img), xmp=xmp, stem=path.stem,
            make=make, model=model, width=width, height=height,
        ),
    )


# --- EXIF ------------------------------------------------------------------------------------


def _exif_tags(img: Image.Image) -> dict[str, Any]:
    """The EXIF tags aeromap uses, by name, from IFD0, the Exif IFD and the GPS IFD."""
    exif = img.getexif()
    out = _named(exif, _IFD0_TAGS)
    out.update(_named(exif.get_ifd(_EXIF_IFD), _EXIF_TAGS))
    out.update(_named(exif.get_ifd(_GPS_IFD), _GPS_TAGS))
    return out


def _named(ifd: Mapping[int, Any], names: Mapping[int, str]) -> dict[str, Any]:
    return {name: ifd[tag] for tag, name in names.items() if tag in ifd}


def _tiff_metadata_bytes(img: Image.Image) -> bytes:
    """A TIFF's XMP (tag 700) and GDAL metadata (tag 42112) as bytes, for the text parsers."""
    tags = getattr(img, "tag_v2", {})
    parts = []
    for tag in (_TIFF_XMP_TAG, _GDAL_METADATA_TAG):
        value = tags.get(tag)
        if isinstance(value, str):
            value = value.encode("utf-8", "replace")
        if isinstance(value, (bytes, bytearray)):
            parts.append(bytes(value))
    return b"\n".join(parts)


def _gdal_exif(data: bytes) -> dict[str, str]:
    """EXIF tags GDAL copied into ``<GDALMetadata>`` (``EXIF_GPSLatitude`` …), by EXIF name."""
    text = data.decode("utf-8", "replace")
    return {m.group(1): html.unescape(m.group(2)) for m in _GDAL_ITEM.finditer(text)}


def _high_bit_depth(img: Image.Image) -> bool:
    """True for 16/32-bit samples (radiometric thermal, multispectral)."""
    if img.mode.startswith("I") or img.mode == "F":
        return True
    bits = getattr(img, "tag_v2", {}).get(_BITS_PER_SAMPLE_TAG)
    bits = bits if isinstance(bits, tuple) else (bits,)
    return any(isinstance(b, int) and b >= 16 for b in bits)


def _orientation(exif: Mapping[str, Any]) -> int:
    """The EXIF orientation (1–8), 1 when absent or unreadable."""
    value = _to_float(exif.get("Orientation"))
    return int(value) if value is not None and value in range(1, 9) else 1


def _position(exif: Mapping[str, Any], xmp: Mapping[str, str]) -> tuple[float | None, float | None]:
    """(lat, lon) in degrees from EXIF GPS, else DJI XMP; when neither is valid, what the EXIF
    (else the XMP) says, e.g. the 0, 0 of a camera without a fix, or (None, None)."""
    exif_lat = _dms(exif.get("GPSLatitude"), exif.get("GPSLatitudeRef"), "S")
    exif_lon = _dms(exif.get("GPSLongitude"), exif.get("GPSLongitudeRef"), "W")
    xmp_lat, xmp_lon = _first_float(xmp, _XMP_LAT), _first_float(xmp, _XMP_LON)
    for lat, lon in ((exif_lat, exif_lon), (xmp_lat, xmp_lon)):
        if _valid_position(lat, lon):
            return lat, lon
    if exif_lat is not None and exif_lon is not None:
        return exif_lat, exif_lon
    return xmp_lat, xmp_lon


def _valid_position(lat: float | None, lon: float | None) -> bool:
    """A real fix: both present, in range, and not the (0, 0) cameras write without a fix."""
    if lat is None or lon is None:
        return False
    return abs(lat) <= 90 and abs(lon) <= 180 and (lat, lon) != (0.0, 0.0)


def _altitude(exif: Mapping[str, Any], xmp: Mapping[str, str]) -> float | None:
    """EXIF GPSAltitude (negative below sea level when GPSAltitudeRef = 1), else DJI XMP."""
    alt = _to_float(exif.get("GPSAltitude"))
    if alt is not None:
        return -abs(alt) if _ref_code(exif.get("GPSAltitudeRef")) == 1 else alt
    return _to_float(xmp.get("drone-dji:AbsoluteAltitude"))


def _dms(value: Any, ref: Any, negative_ref: str) -> float | None:
    """Degrees from EXIF (degrees, minutes, seconds) and its N/S or E/W reference."""
    parts = _numbers(value)
    if not parts or len(parts) > 3:
        return None
    degrees = sum(p / 60.0**i for i, p in enumerate(parts))
    return -abs(degrees) if _clean_text(ref).upper().startswith(negative_ref) else degrees


def _ref_code(value: Any) -> int | None:
    """GPSAltitudeRef as an int, from b'\\x01', 1, '1' or GDAL's '0x01'."""
    if isinstance(value, (bytes, bytearray)):
        return value[0] if value else None
    if isinstance(value, str):
        try:
            return int(value.strip().strip("\x00") or "0", 0)
        except ValueError:
            return None
    number = _to_float(value)
    return int(number) if number is not None else None


def _focal_plane_res(exif: Mapping[str, Any]) -> float | None:
    """FocalPlaneXResolution in pixels per millimetre (unit 2 inch, 3 cm, 4 mm; default inch)."""
    res = _positive(exif.get("FocalPlaneXResolution"))
    unit = _to_float(exif.get("FocalPlaneResolutionUnit"))
    mm = _MM_PER_UNIT.get(int(unit) if unit is not None else 2)
    if res is None or mm is None:
        return None
    return res / mm


def _parse_time(value: Any) -> datetime | None:
    """An EXIF 'YYYY:MM:DD HH:MM:SS' (NULs, sub-fields tolerated); None when invalid."""
    match = _DATETIME.search(_clean_text(value))
    if not match:
        return None
    try:
        return datetime(*(int(g) for g in match.groups()))
    except ValueError:  # 0000:00:00 00:00:00 and friends
        return None


# --- XMP -------------------------------------------------------------------------------------


def parse_xmp(data: bytes) -> dict[str, str]:
    """All ``ns:Name`` values of the XMP packets in ``data``, as strings (first one wins).

    Reads attributes (``ns:Name="value"``), simple elements (``<ns:Name>value</ns:Name>``) and
    rdf lists (items joined by spaces). HTML-escaped packets (inside GDAL metadata) are unescaped.
    """
    packets = [m.group(0) for m in _XMP_PACKET.finditer(data)]
    packets += [html.unescape(m.group(0).decode("utf-8", "replace")).encode()
                for m in _XMP_PACKET_ESCAPED.finditer(data)]
    out: dict[str, str] = {}
    for packet in packets:
        _parse_packet(packet.decode("utf-8", "replace"), out)
    return out


def _parse_packet(text: str, out: dict[str, str]) -> None:
    for m in _XMP_ATTR.finditer(text):
        value = m.group(3) if m.group(3) is not None else m.group(4)
        out.setdefault(f"{m.group(1)}:{m.group(2)}", html.unescape(value))
    for m in _XMP_ELEMENT.finditer(text):
        out.setdefault(f"{m.group(1)}:{m.group(2)}", html.unescape(m.group(3).strip()))
    for m in _XMP_LIST.finditer(text):
        items = (html.unescape(i.strip()) for i in _XMP_LIST_ITEM.findall(m.group(4)))
        out.setdefault(f"{m.group(1)}:{m.group(2)}", " ".join(items))


def _attitude(xmp: Mapping[str, str], candidates: Iterable) -> Attitude | None:
    """The first (yaw, pitch, roll) triple present (yaw and pitch required, roll 0 if absent)."""
    for (yaw_tag, pitch_tag, roll_tag), pitch_offset in candidates:
        yaw, pitch = _to_float(xmp.get(yaw_tag)), _to_float(xmp.get(pitch_tag))
        if yaw is not None and pitch is not None:
            roll = _to_float(xmp.get(roll_tag)) or 0.0
            return Attitude(yaw=yaw, pitch=pitch + pitch_offset, roll=roll)
    return None


def _xmp_says_thermal(xmp: Mapping[str, str]) -> bool:
    if any(key.startswith("FLIR:") or key == "xmlns:FLIR" for key in xmp):
        return True
    if "LWIR" in xmp.get("Camera:BandName", "").upper():
        return True
    return xmp.get("drone-dji:ImageSource", "").strip().lower() == "infraredcamera"


# --- values ----------------------------------------------------------------------------------


def _clean_text(value: Any) -> str:
    """A tag value as text without NULs or surrounding whitespace ('' for None)."""
    if value is None:
        return ""
    if isinstance(value, (bytes, bytearray)):
        value = bytes(value).decode("latin-1")
    return str(value).replace("\x00", "").strip()


def _to_float(value: Any) -> float | None:
    """A finite float from a number, a rational, '+45.00', '88/10' or GDAL's '(8.8)'; else None."""
    numbers = _numbers(value)
    return numbers[0] if numbers else None


def _numbers(value: Any) -> list[float] | None:
    """The finite numbers of a tag value (tuple, rational, number or text); None if any is not."""
    if value is None:
        return None
    if isinstance(value, (tuple, list)):
        items = [_to_float(v) for v in value]
        return None if not items or any(v is None for v in items) else items  # type: ignore[misc]
    if isinstance(value, str):
        return _numbers_from_text(value)
    try:
        number = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return [number] if math.isfinite(number) else None


def _numbers_from_text(text: str) -> list[float] | None:
    text = text.strip().strip("\x00")
    fraction = re.fullmatch(r"\s*([-+]?\d+(?:\.\d*)?)\s*/\s*(\d+(?:\.\d*)?)\s*", text)
    if fraction:
        den = float(fraction.group(2))
        return [float(fraction.group(1)) / den] if den else None
    values = [float(n) for n in _NUMBER.findall(text)]
    values = [v for v in values if math.isfinite(v)]
    return values or None


def _first_float(xmp: Mapping[str, str], tags: Iterable[str]) -> float | None:
    for tag in tags:
        value = _to_float(xmp.get(tag))
        if value is not None:
            return value
    return None


def _positive(value: Any) -> float | None:
    """A float > 0, else None (EXIF writes 0 for 'unknown')."""
    number = _to_float(value)
    return number if number is not None and number > 0 else None
