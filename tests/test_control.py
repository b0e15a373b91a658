"""Ground control and check points: ODM's files read as written, GCPs in the adjustment, check
points measured (and re-measured here by an independent triangulation), a planted mis-click,
clicks made on half-size photos, photos without GPS, and a block nothing places.

The survey is simulated with targets painted on open ground and clicked with 0.7 px of noise;
its GPS carries a 2–4 m bias on top of 3 m / 5 m of noise, as a consumer drone's does.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from pyproj import CRS

from aeromap.camera import load_cameras
from aeromap.cli import main
from aeromap.control import read_gcp_list, read_geo_txt
from aeromap.errors import InputError
from aeromap.pipeline import MapConfig, Mode, run_map
from aeromap.simulate import SurveySpec
from tests.test_report import check_in_chromium

BIASED = dict(gps_sigma=3.0, gps_sigma_v=5.0, gps_bias=(2.0, -2.5, 4.0))
SURVEY = SurveySpec(seed=3, lines=3, photos_per_line=10, image_width=800, image_height=600, gcps=10, **BIASED)
CHECKS = frozenset({"GCP02", "GCP05", "GCP09"})


# ------------------------------------------------------------------------------------- files


def test_gcp_list_as_people_write_it(tmp_path):
    (tmp_path / "gcp_list.txt").write_text(
        "WGS84 UTM 32N\n"
        "# surveyed 2026-05-01\n"
        "568414.72\t5205499.44\t417.83\t481.5\t239.3\tSIM_0019.JPG\tA1\n"
        "568414.72 5205499.44 417.83 468.5 409.0 sim_0020.jpg A1 extra columns ignored\n"
        "568500.00 5205600.00 418.00 100.0 200.0 SIM_0001.JPG\n"
        "568500.00 5205600.00 418.00 110.0 210.0 images/SIM_0002.JPG   # a comment\n"
        "568500.00 5205600.00 418.00 120.0 220.0 NOT_HERE.JPG\n"
        "\n")
    control = read_gcp_list(tmp_path / "gcp_list.txt", {"SIM_0001.JPG", "SIM_0002.JPG", "SIM_0019.JPG",
                                                        "SIM_0020.JPG"})
    assert control.crs == CRS.from_epsg(32632)
    points = {p.name: p for p in control.points}
    assert set(points) == {"A1", "gcp1"}                                 # unnamed: grouped by x y z
    assert [o.image for o in points["A1"].observations] == ["SIM_0019.JPG", "SIM_0020.JPG"]   # case mended
    assert len(points["gcp1"].observations) == 2 and control.skipped == ["line 7: NOT_HERE.JPG is not among the photos"]
    np.testing.assert_allclose(points["A1"].observations[1].xy, [468.5, 409.0])


@pytest.mark.parametrize("header, epsg", [("EPSG:2180", 2180), ("+proj=utm +zone=33 +datum=WGS84 +units=m +no_defs", 32633),
                                          ("WGS84 UTM 18S", 32718)])
def test_gcp_list_crs_forms(tmp_path, header, epsg):
    (tmp_path / "g.txt").write_text(f"{header}\n1 2 3 4 5 a.jpg p\n1 2 3 6 7 b.jpg p\n")
    assert read_gcp_list(tmp_path / "g.txt").crs.to_epsg() == epsg


@pytest.mark.parametrize("text, message", [
    ("EPSG:99999999\n", "line 1 should be the CRS"),
    ("EPSG:32632\n1 2 3 4 a.jpg\n", "line 2: should be 'x y z"),
    ("EPSG:32632\n1 2 x 4 5 a.jpg\n", "line 2: x y z pixel_x pixel_y should be numbers"),
    ("EPSG:32632\n1 2 3 4 5 a.jpg p\n9 2 3 4 5 b.jpg p\n", "point p is given at two")])
def test_gcp_list_faults_name_the_line(tmp_path, text, message):
    (tmp_path / "g.txt").write_text(text)
    with pytest.raises(InputError, match=message):
        read_gcp_list(tmp_path / "g.txt")


def test_geo_txt(tmp_path):
    (tmp_path / "geo.txt").write_text("EPSG:4326\nA.JPG 9.9 47.0 480.5 0 0 0 0.02 0.03\nB.JPG 9.901 47.001\n")
    crs, positions = read_geo_txt(tmp_path / "geo.txt")
    assert crs.to_epsg() == 4326
    assert positions["A.JPG"].sigma_h == 0.02 and positions["A.JPG"].sigma_v == 0.03
    assert np.isnan(positions["B.JPG"].xyz[2]) and positions["B.JPG"].sigma_h is None


# ------------------------------------------------------------------------------- the surveys


@pytest.fixture(scope="module")
def survey(rendered) -> Path:
    return rendered(SURVEY)


@pytest.fixture(scope="module")
def kite(rendered) -> Path:
    """The same survey's photos without GPS (or any XMP)."""
    return rendered(SurveySpec(**{**SURVEY.__dict__, "gps_tags": False}))


def _map(survey: Path, out: Path, gcp: Path | None = None, reuse: Path | None = None, **options) -> dict:
    """Map ``survey``; with ``reuse`` (an earlier map of the same photos), its features, matches and
    mapping are taken over and only the adjustment onwards runs again."""
    if reuse is not None:
        shutil.copytree(reuse / "sfm", out / "sfm")
    return run_map(survey / "images", out, MapConfig(gcp=gcp, **options))


@pytest.fixture(scope="module")
def with_control(survey, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("with_control")
    _map(survey, out, survey / "gcp_list.txt", checkpoints=CHECKS)
    return out


def _truth(survey: Path) -> dict[str, np.ndarray]:
    return {p["name"]: np.array(p["xyz"]) for p in json.loads((survey / "truth" / "gcps.json").read_text())}


def _clicks(gcp_list: Path) -> dict[str, list[tuple[str, np.ndarray]]]:
    out: dict[str, list] = {}
    for line in gcp_list.read_text().splitlines()[1:]:
        x, y, z, px, py, image, name = line.split()
        out.setdefault(name, []).append((image, np.array([float(px), float(py)])))
    return out


def independent_triangulation(cameras_json: Path, clicks: list[tuple[str, np.ndarray]]) -> np.ndarray:
    """The point (3,) nearest to the clicks' rays: OpenCV undistorts each click (from the corner
    convention to pixel centres), aeromap's poses turn it into a world ray; least squares."""
    _, known = load_cameras(cameras_json)
    A, b = np.zeros((3, 3)), np.zeros(3)
    for image, xy in clicks:
        camera, pose = known[image]
        normal = cv2.undistortPoints((xy - 0.5).reshape(1, 1, 2), camera.K, camera.dist_coeffs).ravel()
        ray = pose.R_wc @ np.array([normal[0], normal[1], 1.0])
        ray /= np.linalg.norm(ray)
        P = np.eye(3) - np.outer(ray, ray)
        A += P
        b += P @ pose.C
    return np.linalg.solve(A, b)


def _check_rmse(report: dict) -> tuple[float, float]:
    check = report["control"]["rmse_m"]["check"]
    return check["horizontal"], check["z"]


# -------------------------------------------------------------------------------- accuracy


@pytest.mark.slow
def test_check_points_within_the_bar_and_the_gps_only_map_metres_off(survey, with_control, tmp_path):
    report = json.loads((with_control / "report.json").read_text())
    gsd = report["gsd_m"]
    horizontal, vertical = _check_rmse(report)
    assert report["control"]["rmse_m"]["check"]["count"] == 3
    assert horizontal <= 1.5 * gsd and vertical <= 3 * gsd, (horizontal, vertical, gsd)
    assert report["stages"]["sfm"]["gps_offset_m"] is not None

    gps_only = tmp_path / "gps_only"
    _map(survey, gps_only, reuse=with_control)
    truth, clicks = _truth(survey), _clicks(survey / "gcp_list.txt")
    off = [independent_triangulation(gps_only / "cameras.json", clicks[name]) - truth[name] for name in CHECKS]
    assert np.sqrt(np.mean(np.sum(np.square(off)[:, :2], axis=1))) > 1.0      # metres off without control


@pytest.mark.slow
def test_reported_check_points_equal_an_independent_triangulation(survey, with_control):
    report = json.loads((with_control / "report.json").read_text())
    truth, clicks = _truth(survey), _clicks(survey / "gcp_list.txt")
    residuals = []
    for point in report["control"]["points"]:
        np.testing.assert_allclose(point["surveyed"], truth[point["name"]], atol=1e-3)
        mine = independent_triangulation(with_control / "cameras.json", clicks[point["name"]])
        np.testing.assert_allclose(point["measured"], mine, atol=0.005)           # 5 mm: 1/25 of the GSD
        if point["role"] == "check":
            residuals.append(mine - truth[point["name"]])
    residuals = np.array(residuals)
    rmse = report["control"]["rmse_m"]["check"]
    assert rmse["horizontal"] == pytest.approx(np.sqrt(np.mean(np.sum(residuals[:, :2] ** 2, axis=1))), abs=0.003)
    assert rmse["z"] == pytest.approx(np.sqrt(np.mean(residuals[:, 2] ** 2)), abs=0.003)


@pytest.mark.slow
def test_the_report_of_a_map_with_control_in_chromium(with_control):
    check_in_chromium(with_control)


@pytest.mark.slow
def test_a_planted_misclick_is_named_and_does_not_bend_the_block(survey, with_control, tmp_path):
    lines = (survey / "gcp_list.txt").read_text().splitlines()
    victim = next(i for i, line in enumerate(lines) if line.endswith(" GCP04"))
    fields = lines[victim].split()
    fields[3] = f"{float(fields[3]) + 40:.2f}"                                # 40 px to the right
    lines[victim] = " ".join(fields)
    (tmp_path / "gcp_list.txt").write_text("\n".join(lines) + "\n")
    report = _map(survey, tmp_path / "map", tmp_path / "gcp_list.txt", reuse=with_control, checkpoints=CHECKS)
    point = next(p for p in report["control"]["points"] if p["name"] == "GCP04")
    assert [d["image"] for d in point["dropped"]] == [fields[5]]
    assert point["dropped"][0]["error_px"] > 20
    assert any("GCP04" in m and fields[5] in m for m in report["control"]["messages"])
    clean = json.loads((with_control / "report.json").read_text())
    for planted, reference in zip(_check_rmse(report), _check_rmse(clean)):
        assert planted <= 1.1 * reference + 0.002                               # within 10 %
    assert fields[5] in (tmp_path / "map" / "report.html").read_text()


@pytest.mark.slow
def test_a_gcp_with_a_wrong_coordinate_is_left_out_and_named(survey, with_control, tmp_path):
    lines = (survey / "gcp_list.txt").read_text().splitlines()
    typo = [lines[0]] + [(f"{float(line.split()[0]) + 5:.3f} " + line.split(" ", 1)[1]) if line.endswith(" GCP06")
                         else line for line in lines[1:]]                  # 5 m east: a typo
    (tmp_path / "gcp_list.txt").write_text("\n".join(typo) + "\n")
    report = _map(survey, tmp_path / "map", tmp_path / "gcp_list.txt", reuse=with_control, checkpoints=CHECKS)
    point = next(p for p in report["control"]["points"] if p["name"] == "GCP06")
    assert point["role"] == "rejected" and point["residual"][0] == pytest.approx(-5.0, abs=0.2)
    assert any(m.startswith("GCP06: its surveyed position is") for m in report["control"]["messages"])
    assert report["control"]["rmse_m"]["gcp"]["count"] == SURVEY.gcps - len(CHECKS) - 1
    horizontal, vertical = _check_rmse(report)
    assert horizontal <= 1.5 * report["gsd_m"] and vertical <= 3 * report["gsd_m"]


@pytest.mark.slow
def test_clicks_on_half_size_photos_are_found_and_mended(survey, with_control, tmp_path):
    lines = (survey / "gcp_list.txt").read_text().splitlines()
    halved = [lines[0]]
    for line in lines[1:]:
        f = line.split()
        halved.append(" ".join([*f[:3], f"{float(f[3]) / 2:.2f}", f"{float(f[4]) / 2:.2f}", *f[5:]]))
    (tmp_path / "gcp_list.txt").write_text("\n".join(halved) + "\n")
    report = _map(survey, tmp_path / "map", tmp_path / "gcp_list.txt", reuse=with_control, checkpoints=CHECKS)
    assert report["control"]["pixel_scale"] == 2.0
    assert any("multiplied by 2" in m for m in report["control"]["messages"])
    assert _check_rmse(report)[0] <= 1.5 * report["gsd_m"]


@pytest.mark.slow
def test_photos_without_gps_placed_on_the_gcps(kite, tmp_path):
    report = _map(kite, tmp_path / "map", kite / "gcp_list.txt", checkpoints=CHECKS)
    assert report["photos_used"] == 30 and report["georeferenced"] is True
    horizontal, vertical = _check_rmse(report)
    assert horizontal <= 1.5 * report["gsd_m"] and vertical <= 3 * report["gsd_m"], (horizontal, vertical)
    assert report["stages"]["sfm"]["gps_offset_m"] is None


@pytest.mark.slow
def test_photos_without_gps_or_control_map_level_and_to_scale(kite, tmp_path):
    runner = CliRunner()
    result = runner.invoke(main, ["map", str(kite / "images"), "-o", str(tmp_path / "map"), "--flight-height", "60",
                                  "--quiet"])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "map" / "report.json").read_text())
    assert report["georeferenced"] is False and "not georeferenced" in report["note"]
    assert "not georeferenced" in result.output
    _, mapped = load_cameras(tmp_path / "map" / "cameras.json")
    _, true = load_cameras(kite / "truth" / "poses.json")
    names = sorted(mapped)
    spans = [np.linalg.norm(mapped[a][1].C - mapped[b][1].C) / np.linalg.norm(true[a][1].C - true[b][1].C)
             for a, b in zip(names, names[9:])]
    assert np.median(spans) == pytest.approx(1.0, abs=0.05)                    # to scale within 5 %
    heights = [p.C[2] for _, p in mapped.values()]
    assert np.median(heights) == pytest.approx(60.0, abs=3.0)                  # levelled: z above the ground


def test_checkpoints_must_be_points_of_the_file(survey, tmp_path):
    with pytest.raises(InputError, match="--checkpoints NOPE: not in"):
        run_map(survey / "images", tmp_path / "m", MapConfig(gcp=survey / "gcp_list.txt", checkpoints=frozenset({"NOPE"})))


def test_simulate_writes_gcp_list_from_the_command_line(tmp_path):
    result = CliRunner().invoke(main, ["simulate", str(tmp_path), "--lines", "1", "--photos-per-line", "3",
                                       "--photo-size", "320", "240", "--gcps", "2", "--no-gps"])
    assert result.exit_code == 0, result.output
    control = read_gcp_list(tmp_path / "gcp_list.txt", {p.name for p in (tmp_path / "images").glob("*.JPG")})
    assert control.crs.to_epsg() == 32632 and len(control.points) == 2
    from aeromap.photos import read_photo
    assert not read_photo(tmp_path / "images" / "SIM_0001.JPG").has_gps


@pytest.mark.slow
def test_checkpoints_all_measures_each_point_left_out(survey, with_control, tmp_path):
    report = _map(survey, tmp_path / "map", survey / "gcp_list.txt", reuse=with_control, checkpoints="all")
    points = report["control"]["points"]
    assert len(points) == SURVEY.gcps and all(p["role"] == "check" for p in points)
    assert set(report["control"]["rmse_m"]) == {"check"}
    horizontal, vertical = _check_rmse(report)
    assert horizontal <= 1.5 * report["gsd_m"] and vertical <= 3 * report["gsd_m"]


@pytest.mark.slow
def test_geo_txt_places_photos_without_gps(kite, tmp_path):
    crs, truth = load_cameras(kite / "truth" / "poses.json")
    rng = np.random.default_rng(0)
    lines = [crs] + [f"{name} {p.C[0] + rng.normal(0, 0.5):.3f} {p.C[1] + rng.normal(0, 0.5):.3f} "
                     f"{p.C[2] + rng.normal(0, 0.5):.3f} 0 0 0 0.5 0.5" for name, (_, p) in sorted(truth.items())]
    (tmp_path / "geo.txt").write_text("\n".join(lines) + "\n")
    report = run_map(kite / "images", tmp_path / "map", MapConfig(geo=tmp_path / "geo.txt"))
    assert report["georeferenced"] is True and report["photos_used"] == 30 and report["crs"] == crs
    _, mapped = load_cameras(tmp_path / "map" / "cameras.json")
    error = [np.linalg.norm(mapped[name][1].C - pose.C) for name, (_, pose) in truth.items()]
    assert np.sqrt(np.mean(np.square(error))) < 0.5                       # the positions' noise, averaged


def test_gcp_needs_full_mode(survey, tmp_path):
    with pytest.raises(InputError, match="--gcp needs full or true mode"):
        run_map(survey / "images", tmp_path / "m", MapConfig(gcp=survey / "gcp_list.txt", mode=Mode.QUICK))
