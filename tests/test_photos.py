"""Tests of aeromap.photos: real drone photos from ../shared/data, broken and generated files."""

from __future__ import annotations

import io
import json
import struct
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from aeromap.errors import InputError, PhotoError
from aeromap.photos import NO_GPS, Attitude, Photo, Rejected, Scan, is_thermal, parse_xmp, read_photo, scan
from tests.conftest import shared as shared_path


def shared(sub: str) -> Path:
    """A folder of ../shared/data, or skip the test when it is missing."""
    return shared_path(*sub.split("/"))


# --- generated photos ------------------------------------------------------------------------

DJI_XMP = b"""<?xpacket begin="\xef\xbb\xbf" id="W5M0MpCehiHzreSzNTczkc9d"?>
<x:xmpmeta xmlns:x="adobe:ns:meta/">
 <rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">
  <rdf:Description rdf:about="DJI Meta Data"
    xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"
   drone-dji:GpsLatitude="+51.50000012"
   drone-dji:GpsLongtitude="-0.12000034"
   drone-dji:AbsoluteAltitude="+123.45"
   drone-dji:RelativeAltitude="+60.20"
   drone-dji:GimbalRollDegree="+0.10"
   drone-dji:GimbalYawDegree="-120.50"
   drone-dji:GimbalPitchDegree="-89.90"
   drone-dji:FlightRollDegree="+2.00"
   drone-dji:FlightYawDegree="-119.80"
   drone-dji:FlightPitchDegree="-3.10"
   drone-dji:DewarpData="2020-01-01;1,2,3">
  </rdf:Description>
 </rdf:RDF>
</x:xmpmeta>
<?xpacket end="w"?>"""

ELEMENT_XMP = b"""<x:xmpmeta xmlns:x="adobe:ns:meta/">
<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">
<rdf:Description xmlns:Camera="http://pix4d.com/camera/1.0/">
 <Camera:Yaw>30.5</Camera:Yaw>
 <Camera:Pitch>2.0</Camera:Pitch>
 <Camera:Roll>-1.5</Camera:Roll>
 <Camera:BandName><rdf:Seq><rdf:li>LWIR</rdf:li></rdf:Seq></Camera:BandName>
</rdf:Description></rdf:RDF></x:xmpmeta>"""


def gps_exif(lat: float, lon: float, alt: float, below_sea: bool = False) -> Image.Exif:
    """EXIF with Make/Model, focal tags, DateTimeOriginal and a GPS IFD."""

    def dms(deg: float) -> tuple:
        d = abs(deg)
        minutes = (d - int(d)) * 60
        seconds = (minutes - int(minutes)) * 60
        seconds = IFDRational(round(seconds * 1e6), 10**6)
        return (IFDRational(int(d)), IFDRational(int(minutes)), seconds)

    exif = Image.Exif()
    exif[271] = "DJI\x00\x00\x00"
    exif[272] = "FC300S\x00\x00"
    exif[0x8769] = {
        37386: IFDRational(361, 100), 41989: 20, 36867: "2016:06:23 16:31:59",
        41486: IFDRational(2540000, 10), 41488: 2,
    }
    exif[0x8825] = {
        1: "N" if lat >= 0 else "S", 2: dms(lat), 3: "E" if lon >= 0 else "W", 4: dms(lon),
        5: b"\x01" if below_sea else b"\x00", 6: IFDRational(round(abs(alt) * 1000), 1000),
    }
    return exif


def jpeg_bytes(
    size=(320, 240), mode="RGB", exif: Image.Exif | None = None, xmp: bytes | None = None
) -> bytes:
    """A noisy JPEG (so it is not tiny), optionally with EXIF and an XMP APP1 segment."""
    rng = np.random.default_rng(0)
    shape = (size[1], size[0]) if mode == "L" else (size[1], size[0], 3)
    img = Image.fromarray(rng.integers(0, 256, shape, dtype=np.uint8), mode)
    buf = io.BytesIO()
    img.save(buf, "JPEG", quality=90, **({"exif": exif} if exif is not None else {}))
    data = buf.getvalue()
    if xmp is not None:
        payload = b"http://ns.adobe.com/xap/1.0/\x00" + xmp
        data = data[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + data[2:]
    return data


def write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


# --- real photos -----------------------------------------------------------------------------


@pytest.mark.needs_shared_data
def test_brighton_beach_dji():
    folder = shared("brighton_beach_dji/images")
    result = scan(folder)
    assert len(result.photos) == 18 and result.rejected == []
    assert [p.name for p in result.photos] == sorted(p.name for p in result.photos)
    p = next(p for p in result.photos if p.name == "DJI_0018.JPG")
    assert (p.width, p.height, p.bands) == (4000, 2250, 3)
    assert (p.make, p.model) == ("DJI", "FC300S")
    assert p.lat == pytest.approx(46.8426071, abs=1e-6)
    assert p.lon == pytest.approx(-91.9945599, abs=1e-6)
    assert p.alt == pytest.approx(198.309, abs=1e-3)
    assert p.relative_alt == pytest.approx(39.80, abs=1e-3)
    assert p.gimbal.pitch == pytest.approx(-89.9) and p.gimbal.yaw == pytest.approx(45.0)
    assert p.flight.yaw == pytest.approx(46.0)
    assert p.time == datetime(2016, 6, 23, 16, 31, 59)
    assert (p.focal_mm, p.focal_35mm) == (pytest.approx(3.61), 20.0)
    assert all(q.gimbal and q.flight and not q.thermal for q in result.photos)
    assert p.camera().fx == pytest.approx(20 / 36 * 4000)


@pytest.mark.needs_shared_data
def test_seneca_fixedwing_gps_only():
    folder = shared("seneca_fixedwing_nir/images")
    result = scan(folder)
    assert len(result.photos) == 32 and result.rejected == []
    p = next(p for p in result.photos if p.name == "IMG_0464.jpg")
    assert p.lat == pytest.approx(41.0359328, abs=1e-6)
    assert p.lon == pytest.approx(-83.3051231, abs=1e-6)
    assert p.alt == pytest.approx(284.83, abs=1e-2)
    assert p.make == "Canon" and p.focal_mm == pytest.approx(4.3)
    assert p.focal_plane_x_res_per_mm == pytest.approx(16393.44262295082 / 25.4)
    assert all(q.gimbal is None and q.flight is None for q in result.photos)
    assert all(q.relative_alt is None for q in result.photos)
    assert not any(q.thermal for q in result.photos)
    assert p.camera().width == p.width


@pytest.mark.needs_shared_data
def test_orthority_odm_tiffs_gps_in_xmp():
    folder = shared("orthority_testdata/odm/images")
    result = scan(folder)
    assert len(result.photos) == 4 and result.rejected == []
    p = next(p for p in result.photos if p.name == "100_0005_0018.tif")
    assert (p.width, p.height, p.bands) == (1368, 912, 3)
    assert p.lat == pytest.approx(24.68027804, abs=1e-6)
    assert p.lon == pytest.approx(120.95170160, abs=1e-6)
    assert p.alt == pytest.approx(186.57, abs=1e-3)
    assert p.relative_alt == pytest.approx(99.96, abs=1e-3)
    assert p.gimbal == Attitude(yaw=pytest.approx(92.9), pitch=pytest.approx(-60.0), roll=0.0)
    assert p.dewarp and "3657.02" in p.dewarp
    assert all(q.gimbal.pitch == pytest.approx(-60.0) and not q.thermal for q in result.photos)


# --- bad inputs ------------------------------------------------------------------------------


def bad_files(folder: Path) -> dict[str, str]:
    """Write broken photos into ``folder``; return file name → a word the reason must hold."""
    good = jpeg_bytes(exif=gps_exif(46.84, -91.99, 198.3))
    write(folder / "a_empty.JPG", b"")
    write(folder / "b_text.jpg", b"this is not a photo\n" * 20)
    write(folder / "c_truncated.jpg", good[: len(good) // 2])
    write(folder / "d_nogps.jpg", jpeg_bytes())
    rng = np.random.default_rng(7)
    write(folder / "e_corrupt.jpeg", b"\xff\xd8" + rng.bytes(4000))
    return {
        "a_empty.JPG": "empty", "b_text.jpg": "not a JPEG or TIFF", "c_truncated.jpg": "truncated",
        "d_nogps.jpg": NO_GPS, "e_corrupt.jpeg": "corrupt",
    }


def test_scan_keeps_good_photos_and_rejects_bad_ones(tmp_path, caplog):
    expected = bad_files(tmp_path)
    write(tmp_path / "good_1.JPG", jpeg_bytes(exif=gps_exif(46.84, -91.99, 198.3)))
    Image.new("RGB", (64, 48)).save(tmp_path / "good_2.TIF", tiffinfo={700: DJI_XMP})
    write(tmp_path / "notes.txt", b"flight log")
    write(tmp_path / "cloud.laz", b"\x00" * 10)
    (tmp_path / "subdir.jpg").mkdir()
    calls = []
    result = scan(tmp_path, progress=lambda i, n: calls.append((i, n)))
    assert isinstance(result, Scan)
    assert [p.name for p in result.photos] == ["good_1.JPG", "good_2.TIF"]
    assert [r.image for r in result.rejected] == sorted(expected)
    for rejected in result.rejected:
        assert expected[rejected.image] in rejected.reason, rejected
    assert calls == [(i, 7) for i in range(1, 8)]
    assert sum("rejected" in r.getMessage() for r in caplog.records) == 5
    assert result.photos[1].lon == pytest.approx(-0.12000034, abs=1e-9)


def test_scan_without_require_gps_keeps_photo_without_position(tmp_path):
    write(tmp_path / "nogps.jpg", jpeg_bytes())
    result = scan(tmp_path, require_gps=False)
    assert [p.name for p in result.photos] == ["nogps.jpg"] and result.rejected == []
    assert not result.photos[0].has_gps and result.photos[0].lat is None


def test_read_photo_errors_name_the_file(tmp_path):
    expected = bad_files(tmp_path)
    for name, word in expected.items():
        if word == NO_GPS:
            continue
        with pytest.raises(PhotoError, match=name) as info:
            read_photo(tmp_path / name)
        assert word in str(info.value)
        assert isinstance(info.value, InputError)
    with pytest.raises(PhotoError, match="missing.jpg"):
        read_photo(tmp_path / "missing.jpg")


def test_scan_empty_or_missing_folder(tmp_path):
    with pytest.raises(InputError, match="not a folder"):
        scan(tmp_path / "nowhere")
    with pytest.raises(InputError, match="no JPEG or TIFF photos found"):
        scan(tmp_path)
    write(tmp_path / "readme.txt", b"x")
    write(tmp_path / "pic.png", b"x")
    with pytest.raises(InputError, match="no JPEG or TIFF photos found.*png"):
        scan(tmp_path)
    with pytest.raises(InputError, match="not a folder"):
        scan(tmp_path / "readme.txt")


# --- generated metadata ----------------------------------------------------------------------


def test_exif_gps_and_negative_altitude(tmp_path):
    exif = gps_exif(-12.3456789, 45.6789012, 17.5, below_sea=True)
    path = write(tmp_path / "IMG_1.JPG", jpeg_bytes(exif=exif))
    p = read_photo(path)
    assert p.lat == pytest.approx(-12.3456789, abs=1e-8)
    assert p.lon == pytest.approx(45.6789012, abs=1e-8)
    assert p.alt == pytest.approx(-17.5)
    assert (p.make, p.model) == ("DJI", "FC300S")
    assert p.focal_plane_x_res_per_mm == pytest.approx(10000.0)
    assert p.gimbal is None and p.dewarp is None and not p.thermal


def test_dji_xmp_round_trip(tmp_path):
    path = write(tmp_path / "DJI_0001.JPG", jpeg_bytes(xmp=DJI_XMP))
    p = read_photo(path)
    assert p.lat == pytest.approx(51.50000012, abs=1e-9)  # from XMP: no EXIF GPS
    assert p.lon == pytest.approx(-0.12000034, abs=1e-9)
    assert p.alt == pytest.approx(123.45) and p.relative_alt == pytest.approx(60.2)
    assert p.gimbal == Attitude(yaw=-120.5, pitch=-89.9, roll=0.1)
    assert p.flight == Attitude(yaw=-119.8, pitch=-3.1, roll=2.0)
    assert p.dewarp == "2020-01-01;1,2,3"
    assert p.time is None and p.make == "" and not p.thermal
    data = json.loads(json.dumps(p.to_dict()))
    assert data["gimbal"] == {"yaw": -120.5, "pitch": -89.9, "roll": 0.1}
    assert data["path"] == str(path) and data["time"] is None


def test_exif_gps_wins_over_xmp_and_to_dict(tmp_path):
    data = jpeg_bytes(exif=gps_exif(46.84, -91.99, 198.3), xmp=DJI_XMP)
    p = read_photo(write(tmp_path / "both.jpg", data))
    assert p.lat == pytest.approx(46.84, abs=1e-8) and p.alt == pytest.approx(198.3)
    assert p.gimbal.yaw == -120.5
    out = json.loads(json.dumps(p.to_dict()))
    assert out["time"] == "2016-06-23T16:31:59" and out["flight"]["pitch"] == -3.1
    assert p.camera().fx == pytest.approx(20 / 36 * 320)


def test_camera_element_xmp_converted_to_dji_pitch(tmp_path):
    p = read_photo(write(tmp_path / "IMG_0001_6.jpg", jpeg_bytes(xmp=ELEMENT_XMP)))
    assert p.gimbal == Attitude(yaw=30.5, pitch=-88.0, roll=-1.5)
    assert p.flight is None
    assert p.thermal  # Camera:BandName LWIR


def test_tiff_xmp_in_tag_700_and_escaped_in_gdal_metadata(tmp_path):
    img = Image.new("RGB", (64, 48))
    img.save(tmp_path / "a.tif", tiffinfo={700: DJI_XMP})
    gdal = ("<GDALMetadata><Item name=\"xml:XMP\" domain=\"xml:XMP\">"
            + DJI_XMP.decode().replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            + "</Item></GDALMetadata>")
    img.save(tmp_path / "b.tif", tiffinfo={42112: gdal})
    for name in ("a.tif", "b.tif"):
        p = read_photo(tmp_path / name)
        assert p.lat == pytest.approx(51.50000012) and p.gimbal.pitch == pytest.approx(-89.9), name


def test_thermal_detection(tmp_path):
    grey = read_photo(write(tmp_path / "frame.jpg", jpeg_bytes((640, 512), mode="L")))
    assert grey.thermal and grey.bands == 1 and (grey.width, grey.height) == (640, 512)
    Image.fromarray(np.zeros((120, 160), np.uint16)).save(tmp_path / "raw.tif")
    assert read_photo(tmp_path / "raw.tif").thermal
    rgb = read_photo(write(tmp_path / "DJI_0002_T.JPG", jpeg_bytes((640, 512))))
    assert rgb.bands == 3 and rgb.thermal  # DJI's _T naming
    assert is_thermal(bands=3, model="ZH20T", width=640, height=512)
    assert not is_thermal(bands=3, model="ZH20T", width=1920, height=1080)
    assert is_thermal(bands=3, make="FLIR", width=640, height=480)
    assert not is_thermal(bands=3, make="DJI", model="XT2", width=640, height=480)
    assert is_thermal(bands=3, xmp={"drone-dji:ImageSource": "InfraredCamera"})
    assert is_thermal(bands=3, xmp={"xmlns:FLIR": "http://ns.flir.com/xmp/1.5/"})
    assert not is_thermal(
        bands=3, make="DJI", model="FC300S", width=4000, height=2250, stem="DJI_0001"
    )


def test_parse_xmp_tolerates_quotes_escapes_and_lists():
    xmp = parse_xmp(
        b"junk<x:xmpmeta a:B='+1.5' c:D=\"x &amp; y\"><e:F>  7 </e:F><e:G/>"
        b"<e:H><rdf:Bag><rdf:li>1</rdf:li><rdf:li>2</rdf:li></rdf:Bag></e:H></x:xmpmeta>junk"
    )
    assert xmp["a:B"] == "+1.5" and xmp["c:D"] == "x & y" and xmp["e:F"] == "7"
    assert xmp["e:H"] == "1 2" and "e:G" not in xmp
    assert parse_xmp(b"no packet here") == {}


def test_public_types():
    assert Rejected("a.jpg", "why") == Rejected(image="a.jpg", reason="why")
    assert Photo.__dataclass_params__.frozen and Attitude.__dataclass_params__.frozen
