"""Coverage check: a plan flown in the simulator achieves the planned overlaps; gaps are found."""

import numpy as np
import pytest
from shapely.geometry import Polygon, box

from aeromap.coverage import check_coverage, coverage_gaps, coverage_geojson
from aeromap.plan import CameraSpec, PlanSpec, photo_stations, plan_survey
from aeromap.simulate import SurveySpec, simulate

AREA = Polygon([(9.9, 47.0), (9.9008, 47.0), (9.9008, 47.0006), (9.9, 47.0006)])     # ≈ 61 × 67 m
PLAN = PlanSpec(altitude=50, front=0.75, side=0.6)


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """The plan for AREA with an 800 × 600 camera, flown in the simulator (tags with noise)."""
    plan = plan_survey(AREA, CameraSpec(6.4, 4.8, 800, 600), PLAN)
    out = tmp_path_factory.mktemp("flown")
    spec = SurveySpec(seed=3, image_width=800, image_height=600, altitude=PLAN.altitude, buildings=3,
                      trees=10, texture_res=0.06)
    simulate(out, spec, stations_lla=photo_stations(plan))
    return plan, out


@pytest.mark.slow
def test_achieved_overlap_matches_the_plan(flown):
    plan, out = flown
    photos, gaps, crs = check_coverage(out / "images", area_lonlat=AREA)
    assert len(photos) == plan.photo_count and crs == plan.summary()["crs"]
    front = np.median([p.front for p in photos])
    side = np.median([p.side for p in photos])
    print(f"planned front {PLAN.front}, side {PLAN.side}; achieved {front:.3f}, {side:.3f}")
    assert front == pytest.approx(PLAN.front, abs=0.05)
    assert side == pytest.approx(PLAN.side, abs=0.05)
    assert np.median([p.gsd_m for p in photos]) == pytest.approx(plan.gsd, rel=0.05)
    assert gaps == []                 # the plan covers its area, tag noise and all


def test_gaps_are_the_holes_in_the_coverage():
    ring = [box(0, 0, 10, 3), box(0, 7, 10, 10), box(0, 0, 3, 10), box(7, 0, 10, 10)]
    gaps = coverage_gaps(ring)
    assert len(gaps) == 1 and gaps[0].area == pytest.approx(16.0)
    assert coverage_gaps(ring[:2]) == []                       # no hole: open on two sides
    gaps = coverage_gaps(ring[:2], area=box(0, 0, 10, 10))
    assert sum(g.area for g in gaps) == pytest.approx(40.0)


def test_geojson(small_survey):
    photos, gaps, crs = check_coverage(small_survey / "images")
    gj = coverage_geojson(photos, gaps, crs)
    footprints = [f for f in gj["features"] if f["properties"]["kind"] == "footprint"]
    assert len(footprints) == 8
    lon, lat = np.mean(footprints[0]["geometry"]["coordinates"][0], axis=0)
    assert lat == pytest.approx(47.0, abs=0.01) and lon == pytest.approx(9.9, abs=0.01)
    assert all(0.4 < f["properties"]["front_overlap"] < 0.95 for f in footprints)


def test_cli(small_survey, tmp_path):
    import json

    from click.testing import CliRunner

    from aeromap.cli import main

    result = CliRunner().invoke(main, ["coverage", str(small_survey / "images"), "-o", str(tmp_path / "c.geojson")])
    assert result.exit_code == 0, result.output
    assert "8 photos, GSD 8.3" in result.stdout and "gaps: 0" in result.stdout
    assert len(json.loads((tmp_path / "c.geojson").read_text())["features"]) == 8
