"""The ground-control bar on a 200-photo survey: 8 GCPs and 6 check points clicked with 0.7 px
of noise, GPS with 3 m / 5 m of noise on a 2–4 m bias. Check points within 1.5 GSD horizontally
and 3 GSD vertically, where the GPS-only map of the same photos is metres off; the same with no
GPS in any photo; the reported figures equal the test's own triangulation.

Each map of the 200 photos takes 2–4 minutes on two cores (the module about 8).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from aeromap.simulate import SurveySpec
from tests.test_control import BIASED, _check_rmse, _clicks, _map, _truth, independent_triangulation

pytestmark = pytest.mark.slow

LARGE = SurveySpec(seed=5, lines=10, photos_per_line=20, image_width=800, image_height=600, gcps=14, **BIASED)
CHECKS = frozenset({"GCP02", "GCP04", "GCP07", "GCP09", "GCP11", "GCP13"})


@pytest.fixture(scope="module")
def large(rendered) -> Path:
    return rendered(LARGE)


@pytest.fixture(scope="module")
def large_map(large, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("large_map")
    _map(large, out, large / "gcp_list.txt", checkpoints=CHECKS)
    return out


def _within_the_bar(report: dict) -> None:
    horizontal, vertical = _check_rmse(report)
    assert report["control"]["rmse_m"]["check"]["count"] == 6
    assert horizontal <= 1.5 * report["gsd_m"] and vertical <= 3 * report["gsd_m"], (horizontal, vertical)


def test_200_photos_check_points_within_the_bar_gps_only_metres_off(large, large_map, tmp_path):
    report = json.loads((large_map / "report.json").read_text())
    assert report["photos_used"] == 200
    _within_the_bar(report)
    truth, clicks = _truth(large), _clicks(large / "gcp_list.txt")
    for point in report["control"]["points"]:
        mine = independent_triangulation(large_map / "cameras.json", clicks[point["name"]])
        np.testing.assert_allclose(point["measured"], mine, atol=0.005)
    _map(large, tmp_path / "gps_only", reuse=large_map)
    off = np.array([independent_triangulation(tmp_path / "gps_only" / "cameras.json", clicks[name]) - truth[name]
                    for name in CHECKS])
    assert np.sqrt(np.mean(np.sum(off[:, :2] ** 2, axis=1))) > 1.0


def test_200_photos_without_gps_within_the_same_bar(rendered, tmp_path):
    kite = rendered(SurveySpec(**{**LARGE.__dict__, "gps_tags": False}))
    report = _map(kite, tmp_path / "map", kite / "gcp_list.txt", checkpoints=CHECKS)
    assert report["photos_used"] == 200
    _within_the_bar(report)
