"""Flight planning against hand-computed figures and shapely coverage counts."""

import csv
import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import shapely
from click.testing import CliRunner
from shapely.geometry import Polygon

from aeromap.cli import main
from aeromap.errors import InputError
from aeromap.plan import LITCHI_COLUMNS, CameraSpec, PlanSpec, plan_survey, write_plan

FC300S = CameraSpec.from_model("FC300S")


def square(lon: float, lat: float, half_deg: float = 0.0015) -> Polygon:
    return Polygon([(lon - half_deg, lat - half_deg), (lon + half_deg, lat - half_deg),
                    (lon + half_deg, lat + half_deg), (lon - half_deg, lat + half_deg)])


def coverage_counts(plan, n: int = 40) -> np.ndarray:
    """How many photo footprints contain each of ~n² points spread over the area."""
    w, s, e, north = plan.area.bounds
    xx, yy = np.meshgrid(np.linspace(w, e, n), np.linspace(s, north, n))
    inside = shapely.contains_xy(plan.area, xx, yy)
    x, y = xx[inside], yy[inside]
    counts = np.zeros(len(x), int)
    for fp in plan.footprints():
        counts += shapely.contains_xy(fp, x, y)
    return counts


def required(spec: PlanSpec) -> int:
    return math.floor(1 / (1 - spec.front) + 1e-9) * math.floor(1 / (1 - spec.side) + 1e-9)


def test_gsd_footprint_spacing_by_hand():
    # DJI FC300S: 6.17 mm sensor, 3.61 mm lens, 4000 px → 1.71 cm at 40 m
    assert FC300S.gsd(40) * 100 == pytest.approx(6.17 * 40 / (3.61 * 4000) * 100) == pytest.approx(1.709, abs=1e-3)
    assert FC300S.altitude_for(0.02) == pytest.approx(0.02 * 3.61 * 4000 / 6.17)
    plan = plan_survey(square(-91.99, 46.84), FC300S, PlanSpec(altitude=40, front=0.8, side=0.7, speed=5))
    across, along = 40 * 6.17 / 3.61, 40 * 6.17 / 3.61 * 3000 / 4000
    assert plan.footprint == pytest.approx((across, along))
    assert plan.line_spacing == pytest.approx(across * 0.3)
    assert plan.photo_spacing == pytest.approx(along * 0.2)
    assert plan.photo_interval_s == pytest.approx(along * 0.2 / 5)
    steps = [np.hypot(*np.diff(line.photos, axis=0).T) for line in plan.lines if len(line.photos) > 1]
    assert np.allclose(np.concatenate(steps), plan.photo_spacing)


@pytest.mark.parametrize("name, area", [
    ("square", square(-91.99, 46.84)),
    ("concave L", Polygon([(10.0, 47.0), (10.006, 47.0), (10.006, 47.0015), (10.002, 47.0015),
                           (10.002, 47.004), (10.0, 47.004)])),
    ("hole", Polygon(square(8.5, 47.3, 0.003).exterior.coords, [square(8.5, 47.3, 0.0012).exterior.coords[::-1]])),
    ("across UTM zones 15/16", square(-90.0, 46.84)),
])
def test_every_point_of_the_area_gets_the_requested_overlap(name, area):
    spec = PlanSpec(altitude=60, front=0.75, side=0.65)
    plan = plan_survey(area, FC300S, spec)
    counts = coverage_counts(plan)
    assert len(counts) > 200
    assert counts.min() >= required(spec), f"{name}: a point seen by only {counts.min()} photos"
    # and no photo is wasted where its footprint misses the area altogether
    assert all(fp.intersects(plan.area) for fp in plan.footprints())


def test_photos_over_a_large_hole_are_dropped():
    outer = square(8.5, 47.3, 0.004)
    area = Polygon(outer.exterior.coords, [square(8.5, 47.3, 0.003).exterior.coords[::-1]])
    with_hole = plan_survey(area, FC300S, PlanSpec(altitude=30))
    solid = plan_survey(outer, FC300S, PlanSpec(altitude=30))
    assert with_hole.photo_count < 0.8 * solid.photo_count
    assert coverage_counts(with_hole).min() >= required(with_hole.spec)


def test_lines_follow_the_longest_axis():
    # a 600 m × 100 m strip turned 30° from east
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    corners = [(x * c - y * s, x * s + y * c) for x, y in [(-300, -50), (300, -50), (300, 50), (-300, 50)]]
    m_per_deg_lat, m_per_deg_lon = 111_200, 111_200 * math.cos(math.radians(47))
    area = Polygon([(9.9 + x / m_per_deg_lon, 47.0 + y / m_per_deg_lat) for x, y in corners])
    plan = plan_survey(area, FC300S, PlanSpec(altitude=50))
    # 30° from east = heading 60° from (true) north; grid convergence is ≈ −0.66° at 9.9° E
    headings = {round(line.heading % 180) for line in plan.lines}
    assert headings <= {59, 60}
    assert all(len(line.photos) > 10 for line in plan.lines) and len(plan.lines) < 8


def test_flights_fit_the_battery():
    spec = PlanSpec(altitude=40, battery_min=8, reserve=0.2, speed=6)
    plan = plan_survey(square(-91.99, 46.84, 0.003), FC300S, spec)
    assert len(plan.flights) > 1
    assert max(plan.flight_seconds) <= 8 * 60 * 0.8
    assert sorted(i for f in plan.flights for i in f) == list(range(len(plan.lines)))
    one_battery = plan_survey(square(-91.99, 46.84, 0.003), FC300S, PlanSpec(altitude=40, battery_min=600, speed=6))
    assert len(one_battery.flights) == 1
    assert sum(plan.flight_seconds) > one_battery.flight_seconds[0]     # transit home between batteries


def test_exports(tmp_path):
    plan = plan_survey(square(-91.99, 46.84), FC300S, PlanSpec(altitude=40, battery_min=8))
    paths = write_plan(plan, tmp_path / "plan")
    assert {p.name for p in paths} >= {"plan.geojson", "plan.kml", "plan.csv", "plan_flight1.csv"}
    gj = json.loads((tmp_path / "plan.geojson").read_text())
    kinds = [f["properties"]["kind"] for f in gj["features"]]
    assert kinds.count("route") == len(plan.flights) and kinds.count("photo") == plan.photo_count
    assert all(f["geometry"]["type"] == "LineString" for f in gj["features"] if f["properties"]["kind"] == "route")
    rows = list(csv.DictReader((tmp_path / "plan.csv").open()))
    assert list(rows[0]) == LITCHI_COLUMNS and len(rows) == 2 * len(plan.lines)
    first = rows[0]
    assert float(first["altitude(m)"]) == 40 and float(first["gimbalpitchangle"]) == -90
    assert float(first["photo_distinterval"]) == pytest.approx(plan.photo_spacing, abs=1e-6)
    assert abs(float(first["latitude"]) - 46.84) < 0.01 and abs(float(first["longitude"]) + 91.99) < 0.01
    kml = ET.parse(tmp_path / "plan.kml").getroot()
    ns = {"k": "http://www.opengis.net/kml/2.2"}
    assert len(kml.findall(".//k:LineString", ns)) == len(plan.flights)
    assert len(kml.findall(".//k:Point", ns)) == plan.photo_count


def test_bad_plans_are_refused():
    with pytest.raises(InputError, match="overlaps"):
        PlanSpec(altitude=40, front=1.0)
    with pytest.raises(InputError, match="unknown camera"):
        CameraSpec.from_model("NOPE")
    with pytest.raises(InputError, match="longer than a battery"):
        plan_survey(square(-91.99, 46.84, 0.01), FC300S, PlanSpec(altitude=40, battery_min=1, speed=2))


def test_cli(tmp_path):
    area = tmp_path / "area.geojson"
    area.write_text(json.dumps({"type": "Feature", "properties": {},
                                "geometry": shapely.geometry.mapping(square(-91.99, 46.84))}))
    runner = CliRunner()
    result = runner.invoke(main, ["plan", str(area), "--sensor", "6.17", "--focal", "3.61", "--image", "4000x3000",
                                  "--altitude", "40", "-o", str(tmp_path / "p")])
    assert result.exit_code == 0, result.output
    assert "GSD 1.71 cm" in result.stdout and (tmp_path / "p.csv").exists()
    result = runner.invoke(main, ["plan", str(area), "--camera", "FC300S", "-o", str(tmp_path / "q")])
    assert result.exit_code == 1 and "--altitude" in result.stderr
    (tmp_path / "bad.geojson").write_text("{}")
    result = runner.invoke(main, ["plan", str(tmp_path / "bad.geojson"), "--camera", "FC300S", "--gsd", "2",
                                  "-o", str(tmp_path / "r")])
    assert result.exit_code == 1 and "no polygon" in result.stderr
