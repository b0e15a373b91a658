"""Shared fixtures: the real data folder and small simulated surveys (rendered once per session)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from aeromap.simulate import SurveySpec, simulate

#: The real data sets: $AEROMAP_SHARED_DATA, else ../shared/data beside the repository.
SHARED_DATA = Path(os.environ.get("AEROMAP_SHARED_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data")

#: A small survey: 2 lines of 4 photos, 800 × 600 px, GSD ≈ 8 cm; renders in a few seconds.
SMALL_SURVEY = SurveySpec(seed=7, lines=2, photos_per_line=4, image_width=800, image_height=600,
                          altitude=50.0, buildings=6, trees=25)


def shared(*parts: str) -> Path:
    """A path under the shared data folder, or skip the test with the reason."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"../shared/data not found: {path} (the real test data sets live there)")
    return path


@pytest.fixture(scope="session")
def small_survey(tmp_path_factory) -> Path:
    """Folder with images/ and truth/ of :data:`SMALL_SURVEY`."""
    out = tmp_path_factory.mktemp("survey")
    simulate(out, SMALL_SURVEY)
    return out
