"""Tests of aeromap.sort: a generated card of photos with known groups, and the real data sets mixed."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from aeromap.errors import InputError
from aeromap.photos import read_photo
from aeromap.sort import MANIFEST_FIELDS, Placement, sort_photos, split_flights
from tests.conftest import shared

DAY = "2021-05-01"
A = (46.0, 7.0)  # plot "south"
M_PER_DEG = 6371008.8 * math.pi / 180
B = (A[0] + 200 / M_PER_DEG, A[1])  # 200 m north of A


def offset(place: tuple[float, float], north_m: float, east_m: float) -> tuple[float, float]:
    lat, lon = place
    return lat + north_m / M_PER_DEG, lon + east_m / (M_PER_DEG * math.cos(math.radians(lat)))


def dms(deg: float) -> tuple:
    d = abs(deg)
    minutes = (d - int(d)) * 60
    seconds = (minutes - int(minutes)) * 60
    return (IFDRational(int(d)), IFDRational(int(minutes)), IFDRational(round(seconds * 1e6), 10**6))


def make_photo(path: Path, when: str | None, where: tuple[float, float] | None, seed: int,
               thermal: bool = False) -> Path:
    """A small noisy JPEG with DateTimeOriginal and EXIF GPS; thermal = 1-band 640×512."""
    rng = np.random.default_rng(seed)
    shape = (512, 640) if thermal else (48, 64, 3)
    img = Image.fromarray(rng.integers(0, 256, shape, dtype=np.uint8), "L" if thermal else "RGB")
    exif = Image.Exif()
    exif[271], exif[272] = "DJI", "FC300S"
    if when is not None:
        exif[0x8769] = {36867: f"{DAY.replace('-', ':')} {when}" if len(when) == 8 else when}
    if where is not None:
        lat, lon = where
        exif[0x8825] = {1: "N" if lat >= 0 else "S", 2: dms(lat), 3: "E" if lon >= 0 else "W",
                        4: dms(lon)}
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path, "JPEG", quality=80, exif=exif)
    return path


#: name → (time, position) of the generated card; flight 2 starts 20 min after flight 1 ends.
CARD = {
    "A1.JPG": ("10:00:00", offset(A, 0, 0)),
    "A2.JPG": ("10:00:30", offset(A, 5, 5)),
    "N1.JPG": ("10:01:10", None),  # no GPS
    "A3.JPG": ("10:01:00", offset(A, -5, 8)),
    "A4.JPG": ("10:01:30", offset(A, 8, -6)),
    "B1.JPG": ("10:21:30", offset(B, 0, 3)),
    "B2.JPG": ("10:22:00", offset(B, -4, -4)),
    "IR_0001.jpg": ("10:22:15", offset(B, 2, 2)),  # thermal
    "B3.JPG": ("10:22:30", offset(B, 6, 1)),
    "F1.JPG": ("10:22:45", offset(B, 0, 1000)),  # 1 km east: outside the given plots
    "A5.JPG": ("11:30:00", offset(A, 3, 3)),  # flight 3, back over A
    "A6.JPG": ("11:30:30", offset(A, -3, -2)),
}
DUPLICATE, CORRUPT = "sub/copy_of_A2.jpg", "sub/broken.JPG"


@pytest.fixture()
def card(tmp_path) -> Path:
    """SRC with the CARD photos, an exact duplicate of A2 and a corrupt file in sub/."""
    src = tmp_path / "card"
    for seed, (name, (when, where)) in enumerate(CARD.items()):
        make_photo(src / name, when, where, seed, thermal=name.startswith("IR_"))
    (src / "sub").mkdir()
    (src / DUPLICATE).write_bytes((src / "A2.JPG").read_bytes())
    (src / CORRUPT).write_bytes(b"\xff\xd8" + np.random.default_rng(99).bytes(3000))
    return src


def layout(placements: list[Placement]) -> dict[str, set[str]]:
    """'group/kind' → names written or kept there."""
    out: dict[str, set[str]] = {}
    for p in placements:
        if p.destination:
            folder, name = p.destination.rsplit("/", 1)
            out.setdefault(folder, set()).add(name)
    return out


def by_name(placements: list[Placement]) -> dict[str, Placement]:
    return {Path(p.source).name: p for p in placements}


def photo_files(folder: Path) -> dict[str, bytes]:
    """Relative path → sha256 of every photo file under ``folder``."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).digest()
            for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in (".jpg", ".tif")}


# --- generated card --------------------------------------------------------------------------


def test_automatic_flights_plots_thermal_duplicate_corrupt(card, tmp_path):
    dest = tmp_path / "sorted"
    calls = []
    placements = sort_photos(card, dest, progress=lambda i, n: calls.append((i, n)))
    f1, f2, f3 = (f"{DAY}_flight{n}" for n in (1, 2, 3))
    assert layout(placements) == {
        f"{f1}_plot1/rgb": {"A1.JPG", "A2.JPG", "A3.JPG", "A4.JPG"},
        f"{f1}_nogps/rgb": {"N1.JPG"},
        f"{f2}_plot2/rgb": {"B1.JPG", "B2.JPG", "B3.JPG", "F1.JPG"},
        f"{f2}_plot2/thermal": {"IR_0001.jpg"},
        f"{f3}_plot1/rgb": {"A5.JPG", "A6.JPG"},  # same place as flight 1: same plot
    }
    rows = by_name(placements)
    assert [p.action for p in placements].count("copied") == 12
    assert rows["copy_of_A2.jpg"].action == "duplicate" and rows["copy_of_A2.jpg"].destination == ""
    assert f"same content as {f1}_plot1/rgb/A2.JPG" in rows["copy_of_A2.jpg"].reason
    broken = rows["broken.JPG"]
    assert (broken.action, broken.group, broken.kind, broken.destination) == ("skipped", "unsorted", "", "")
    assert broken.reason.startswith("broken.JPG: corrupt JPEG")
    assert rows["IR_0001.jpg"].kind == "thermal" and rows["A1.JPG"].kind == "rgb"
    assert rows["A1.JPG"].reason.startswith("flight 1 (10:00:00-10:01:30), plot1 (automatic")
    assert rows["N1.JPG"].reason == "flight 1 (10:00:00-10:01:30), no GPS position"
    assert calls == [(i, 14) for i in range(1, 15)]
    written = photo_files(dest)
    assert len(written) == 12 and written[f"{f1}_plot1/rgb/A2.JPG"] == photo_files(card)["A2.JPG"]
    assert not list(dest.rglob(".*"))  # no temporary files left


def test_manifest_csv_and_json_match_the_result(card, tmp_path):
    placements = sort_photos(card, tmp_path / "sorted")
    with open(tmp_path / "sorted" / "manifest.csv", newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == MANIFEST_FIELDS
        assert [Placement(**row) for row in reader] == placements
    data = json.loads((tmp_path / "sorted" / "manifest.json").read_text())
    assert data == [dataclasses.asdict(p) for p in placements]


def test_rerun_keeps_everything_and_writes_nothing(card, tmp_path):
    dest = tmp_path / "sorted"
    first = sort_photos(card, dest)
    before = {p: (p.stat().st_mtime_ns, p.stat().st_ino) for p in dest.rglob("*.[jJ][pP][gG]")}
    second = sort_photos(card, dest)
    after = {p: (p.stat().st_mtime_ns, p.stat().st_ino) for p in dest.rglob("*.[jJ][pP][gG]")}
    assert after == before and len(after) == 12
    actions = [p.action for p in second]
    assert actions.count("kept") == 12 and actions.count("duplicate") == 1 and actions.count("skipped") == 1
    assert [p.destination for p in second if p.action == "kept"] == \
        [p.destination for p in first if p.action == "copied"]
    assert "already in DEST with the same content" in by_name(second)["A1.JPG"].reason
    rows = list(csv.DictReader((dest / "manifest.csv").read_text(encoding="utf-8").splitlines()))
    assert sum(r["action"] == "kept" for r in rows) == 12


def test_geojson_polygons(card, tmp_path):
    def square(centre, half_m):
        corners = [offset(centre, n, e) for n, e in
                   ((-half_m, -half_m), (-half_m, half_m), (half_m, half_m), (half_m, -half_m))]
        ring = [[lon, lat] for lat, lon in corners]
        return ring + ring[:1]

    plots = tmp_path / "plots.geojson"
    plots.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"name": "south"},
         "geometry": {"type": "Polygon", "coordinates": [square(A, 30)]}},
        {"type": "Feature", "properties": {},  # no name: plot2
         "geometry": {"type": "MultiPolygon", "coordinates": [[square(B, 30)]]}},
    ]}))
    placements = sort_photos(card, tmp_path / "sorted", plots=plots)
    f1, f2, f3 = (f"{DAY}_flight{n}" for n in (1, 2, 3))
    assert layout(placements) == {
        f"{f1}_south/rgb": {"A1.JPG", "A2.JPG", "A3.JPG", "A4.JPG"},
        f"{f1}_nogps/rgb": {"N1.JPG"},
        f"{f2}_plot2/rgb": {"B1.JPG", "B2.JPG", "B3.JPG"},
        f"{f2}_plot2/thermal": {"IR_0001.jpg"},
        f"{f2}_outside/rgb": {"F1.JPG"},  # photo by photo: flight 2 spans two groups
        f"{f3}_south/rgb": {"A5.JPG", "A6.JPG"},
    }
    assert by_name(placements)["A1.JPG"].reason == "flight 1 (10:00:00-10:01:30), south (inside its polygon)"
    assert "outside every plot" in by_name(placements)["F1.JPG"].reason


def test_csv_centres(card, tmp_path):
    plots = tmp_path / "centres.csv"
    plots.write_text(f"name,lat,lon\nField A,{A[0]},{A[1]}\nField B,{B[0]},{B[1]}\n")
    placements = sort_photos(card, tmp_path / "sorted", plots=plots)
    f1, f2, f3 = (f"{DAY}_flight{n}" for n in (1, 2, 3))
    assert layout(placements) == {
        f"{f1}_Field_A/rgb": {"A1.JPG", "A2.JPG", "A3.JPG", "A4.JPG"},
        f"{f1}_nogps/rgb": {"N1.JPG"},
        f"{f2}_Field_B/rgb": {"B1.JPG", "B2.JPG", "B3.JPG"},
        f"{f2}_Field_B/thermal": {"IR_0001.jpg"},
        f"{f2}_outside/rgb": {"F1.JPG"},
        f"{f3}_Field_A/rgb": {"A5.JPG", "A6.JPG"},
    }
    rows = by_name(placements)
    assert rows["A1.JPG"].reason.endswith("Field_A (nearest centre 0 m)")
    assert rows["A3.JPG"].reason.endswith("Field_A (nearest centre 9 m)")  # hypot(5, 8) = 9.4 m
    # a tolerance smaller than the offsets leaves only the photo on the centre inside
    tight = by_name(sort_photos(card, tmp_path / "tight", plots=plots, tolerance_deg=1e-6))
    assert tight["A1.JPG"].group == f"{f1}_Field_A" and tight["A3.JPG"].group == f"{f1}_outside"


def test_existing_different_file_gets_suffix_and_stays(card, tmp_path):
    dest = tmp_path / "sorted"
    taken = dest / f"{DAY}_flight1_plot1" / "rgb" / "A1.JPG"
    taken.parent.mkdir(parents=True)
    taken.write_bytes(b"someone else's photo")
    rows = by_name(sort_photos(card, dest))
    assert rows["A1.JPG"].action == "copied"
    assert rows["A1.JPG"].destination == f"{DAY}_flight1_plot1/rgb/A1_1.JPG"
    assert taken.read_bytes() == b"someone else's photo"
    assert (taken.parent / "A1_1.JPG").read_bytes() == (card / "A1.JPG").read_bytes()
    again = by_name(sort_photos(card, dest))["A1.JPG"]
    assert (again.action, again.destination) == ("kept", f"{DAY}_flight1_plot1/rgb/A1_1.JPG")


def test_content_already_elsewhere_in_dest_is_a_duplicate(card, tmp_path):
    dest = tmp_path / "sorted"
    (dest / "older").mkdir(parents=True)
    (dest / "older" / "B1_backup.jpg").write_bytes((card / "B1.JPG").read_bytes())
    row = by_name(sort_photos(card, dest))["B1.JPG"]
    assert (row.action, row.destination) == ("duplicate", "")
    assert "same content as older/B1_backup.jpg" in row.reason
    assert not (dest / f"{DAY}_flight2_plot2" / "rgb" / "B1.JPG").exists()


def test_move(card, tmp_path):
    dest = tmp_path / "sorted"
    originals = photo_files(card)
    placements = sort_photos(card, dest, move=True)
    moved = [p for p in placements if p.action == "moved"]
    assert len(moved) == 12 and not any(p.action == "copied" for p in placements)
    assert set(photo_files(card)) == {DUPLICATE, CORRUPT}  # not written, so not removed
    written = photo_files(dest)
    for p in moved:
        assert written[p.destination] == originals[Path(p.source).relative_to(card).as_posix()]


def test_move_symlinked_photo_copies_content_and_removes_only_the_link(tmp_path):
    real = make_photo(tmp_path / "elsewhere" / "P1.JPG", "10:00:00", A, 1)
    src = tmp_path / "card"
    src.mkdir()
    (src / "P1.JPG").symlink_to(real)
    (row,) = sort_photos(src, tmp_path / "sorted", move=True)
    written = tmp_path / "sorted" / row.destination
    assert row.action == "moved" and not written.is_symlink()
    assert written.read_bytes() == real.read_bytes()
    assert not (src / "P1.JPG").exists() and not (src / "P1.JPG").is_symlink() and real.exists()


def test_src_inside_dest_is_not_its_own_duplicate(card, tmp_path):
    dest = tmp_path / "archive"
    dest.mkdir()
    incoming = card.rename(dest / "incoming")
    actions = [p.action for p in sort_photos(incoming, dest)]
    assert actions.count("copied") == 12 and actions.count("duplicate") == 1


def test_day_change_and_missing_time(tmp_path):
    src = tmp_path / "card"
    make_photo(src / "late.jpg", "2021:05:01 23:59:00", A, 1)
    make_photo(src / "early.jpg", "2021:05:02 00:01:00", A, 2)  # 2 min later, but a new day
    make_photo(src / "notime.jpg", None, offset(A, 4, 4), 3)
    groups = {Path(p.source).name: p.group for p in sort_photos(src, tmp_path / "out")}
    assert groups == {"late.jpg": "2021-05-01_flight1_plot1", "early.jpg": "2021-05-02_flight1_plot1",
                      "notime.jpg": "notime_plot1"}
    flights = split_flights([read_photo(p) for p in sorted(src.iterdir())], gap_s=600)
    assert [(f.label, len(f.photos)) for f in flights] == \
        [("2021-05-01_flight1", 1), ("2021-05-02_flight1", 1), ("notime", 1)]


def test_recursive_symlinks_and_case_insensitive_extensions(tmp_path):
    real = tmp_path / "elsewhere"
    make_photo(real / "X.JPEG", "10:00:00", A, 1)
    make_photo(real / "y.jpg", "10:00:10", A, 2)
    src = tmp_path / "card"
    (src / "DCIM").mkdir(parents=True)
    (src / "DCIM" / "link.Jpg").symlink_to(real / "y.jpg")
    (src / "DCIM" / "folder").symlink_to(real, target_is_directory=True)
    (src / "DCIM" / "loop").symlink_to(src, target_is_directory=True)  # must not loop forever
    (src / "notes.txt").write_text("not a photo")
    placements = sort_photos(src, tmp_path / "out")
    assert sorted(Path(p.source).name for p in placements) == ["X.JPEG", "link.Jpg", "y.jpg"]
    assert sorted(p.action for p in placements) == ["copied", "copied", "duplicate"]


@pytest.mark.parametrize("content, suffix, message", [
    ("{not json", ".geojson", "not valid GeoJSON"),
    ('{"type": "FeatureCollection", "features": []}', ".geojson", "no plots"),
    ('{"type": "Feature", "properties": {}, "geometry": {"type": "LineString", '
     '"coordinates": [[0, 0], [1, 1]]}}', ".geojson", "LineString"),
    ('{"type": "Feature", "geometry": {"type": "Polygon", "coordinates": "x"}}', ".json", "no usable geometry"),
    ("plot,lat\nA,46\n", ".csv", "missing column.*lon"),
    ("name,lat,lon\nA,north,7\n", ".csv", "line 2"),
    ("name,lat,lon\nA,7,146\nB,146,7\n", ".csv", r"line 3: \(146.0, 7.0\)"),
])
def test_bad_plots_file_names_it(card, tmp_path, content, suffix, message):
    plots = tmp_path / f"plots{suffix}"
    plots.write_text(content)
    with pytest.raises(InputError, match=message) as info:
        sort_photos(card, tmp_path / "out", plots=plots)
    assert str(plots) in str(info.value)
    assert not (tmp_path / "out").exists()  # checked before anything is written


def test_input_errors(card, tmp_path):
    with pytest.raises(InputError, match="nowhere: folder not found"):
        sort_photos(tmp_path / "nowhere", tmp_path / "out")
    (tmp_path / "file.jpg").write_bytes(b"x")
    with pytest.raises(InputError, match="not a folder"):
        sort_photos(tmp_path / "file.jpg", tmp_path / "out")
    empty = tmp_path / "empty"
    (empty / "sub").mkdir(parents=True)
    (empty / "sub" / "log.txt").write_text("x")
    with pytest.raises(InputError, match="empty: no JPEG or TIFF photos found"):
        sort_photos(empty, tmp_path / "out")
    with pytest.raises(InputError, match="inside the source folder"):
        sort_photos(card, card / "sorted")
    with pytest.raises(InputError, match="inside the source folder"):
        sort_photos(card, card)
    with pytest.raises(InputError, match="missing.geojson: cannot read"):
        sort_photos(card, tmp_path / "out", plots=tmp_path / "missing.geojson")
    with pytest.raises(InputError, match="gap_s"):
        sort_photos(card, tmp_path / "out", gap_s=0)


# --- real data -------------------------------------------------------------------------------

REAL_SETS = {  # set → (folder under ../shared/data, capture date)
    "brighton": (("brighton_beach_dji", "images"), "2016-06-23"),
    "seneca": (("seneca_fixedwing_nir", "images"), "2013-06-04"),
    "odm": (("orthority_testdata", "odm", "images"), "2019-04-11"),
}


@pytest.fixture(scope="module")
def mixed_card(tmp_path_factory) -> tuple[Path, dict[str, set[str]]]:
    """One folder of symlinks to all photos of the three real sets, and each set's names."""
    src = tmp_path_factory.mktemp("mixed")
    names = {}
    for key, (parts, _) in REAL_SETS.items():
        folder = shared(*parts)
        names[key] = {p.name for p in folder.iterdir()}
        for photo in folder.iterdir():
            (src / photo.name).symlink_to(photo)
    assert sum(map(len, names.values())) == 54
    return src, names


@pytest.mark.needs_shared_data
def test_real_sets_mixed_sort_apart_and_rerun_keeps(mixed_card, tmp_path):
    src, names = mixed_card
    dest = tmp_path / "sorted"
    placements = sort_photos(src, dest)
    assert [p.action for p in placements] == ["copied"] * 54 and {p.kind for p in placements} == {"rgb"}
    # plots numbered in order of first appearance: Seneca (2013), Brighton (2016), ODM (2019)
    assert layout(placements) == {
        "2013-06-04_flight1_plot1/rgb": names["seneca"],
        "2016-06-23_flight1_plot2/rgb": names["brighton"],
        "2019-04-11_flight1_plot3/rgb": names["odm"],
    }
    files = sorted(p for p in dest.rglob("*") if p.is_file())
    stamps = [(p, p.stat().st_mtime_ns, p.stat().st_ino) for p in files if p.suffix not in (".csv", ".json")]
    assert len(files) == 56  # 54 photos + the two manifests
    again = sort_photos(src, dest)
    assert [p.action for p in again] == ["kept"] * 54
    assert [(p.source, p.destination) for p in again] == [(p.source, p.destination) for p in placements]
    assert sorted(p for p in dest.rglob("*") if p.is_file()) == files
    assert [(p, p.stat().st_mtime_ns, p.stat().st_ino) for p, _, _ in stamps] == stamps


def independent_flights(folder: Path, gap_s: float) -> list[list[tuple[float, float]]]:
    """Positions of each flight: a new one wherever consecutive capture times differ by > gap_s."""
    photos = sorted((read_photo(p) for p in folder.iterdir()), key=lambda p: p.time)
    flights = [[photos[0]]]
    for before, photo in zip(photos, photos[1:]):
        if (photo.time - before.time).total_seconds() > gap_s:
            flights.append([])
        flights[-1].append(photo)
    return [[(p.lat, p.lon) for p in flight] for flight in flights]


def count_plots(means: np.ndarray, tol: float) -> int:
    """Connected components of flight means linked when within tol in lat and in lon·cos(lat)."""
    label = list(range(len(means)))
    for i in range(len(means)):
        for j in range(len(means)):
            lat = math.radians((means[i, 0] + means[j, 0]) / 2)
            dlat, dlon = means[i, 0] - means[j, 0], (means[i, 1] - means[j, 1]) * math.cos(lat)
            if abs(dlat) <= tol and abs(dlon) <= tol:
                old, new = label[j], label[i]
                label = [new if x == old else x for x in label]
    return len(set(label))


@pytest.mark.needs_shared_data
def test_real_sets_short_gap_splits_seneca(mixed_card, tmp_path):
    src, names = mixed_card
    seneca = independent_flights(shared(*REAL_SETS["seneca"][0]), 60)
    odm = independent_flights(shared(*REAL_SETS["odm"][0]), 60)
    assert [len(f) for f in seneca] == [12, 2, 10, 3, 5]  # gaps 179, 246, 208, 119 s
    assert [len(f) for f in odm] == [1, 3]  # a 331 s gap
    seneca_plots = count_plots(np.array([np.mean(f, axis=0) for f in seneca]), 0.0005)
    odm_plots = count_plots(np.array([np.mean(f, axis=0) for f in odm]), 0.0005)
    assert (seneca_plots, odm_plots) == (1, 1)  # every flight re-flies the same field

    placements = sort_photos(src, tmp_path / "sorted", gap_s=60)
    groups = layout(placements)
    seneca_groups = sorted(g for g in groups if g.startswith("2013-06-04"))
    assert seneca_groups == [f"2013-06-04_flight{n}_plot1/rgb" for n in range(1, 6)]
    assert [len(groups[g]) for g in seneca_groups] == [len(f) for f in seneca]
    assert set().union(*(groups[g] for g in seneca_groups)) == names["seneca"]
    assert groups["2016-06-23_flight1_plot2/rgb"] == names["brighton"]
    assert {g: len(groups[g]) for g in groups if g.startswith("2019")} == {
        "2019-04-11_flight1_plot3/rgb": 1, "2019-04-11_flight2_plot3/rgb": 3}
    assert len(groups) == 5 + 1 + 2
