"""Shared fixtures: the real data folder and small simulated surveys (rendered once per session)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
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
def rendered(tmp_path_factory) -> Callable[[SurveySpec], Path]:
    """``rendered(spec)``: the folder (images/, truth/) of the survey ``spec``, rendered once per run."""
    folders: dict[SurveySpec, Path] = {}

    def render(spec: SurveySpec) -> Path:
        if spec not in folders:
            folders[spec] = tmp_path_factory.mktemp("survey")
            simulate(folders[spec], spec)
        return folders[spec]

    return render


@pytest.fixture(scope="session")
def small_survey(rendered) -> Path:
    """Folder with images/ and truth/ of :data:`SMALL_SURVEY`."""
    return rendered(SMALL_SURVEY)


def map_command(images: Path, out: Path, resolution: float, *options: str) -> list[str]:
    """``aeromap map`` as a command line for a fresh process (its peak memory is its own)."""
    return [sys.executable, "-c", "from aeromap.cli import main; main()", "map", str(images), "-o", str(out),
            "--resolution", str(resolution), "--quiet", *options]


def map_in_process(images: Path, out: Path, resolution: float, *options: str) -> dict:
    """Run :func:`map_command` to the end; the stage reports of its ``report.json``."""
    subprocess.run(map_command(images, out, resolution, *options), check=True, capture_output=True)
    return json.loads((out / "report.json").read_text())["stages"]


#: The modules that take longest, started first, so that a parallel run (a module per worker)
#: does not end with one worker waiting for the other.
LONGEST_FIRST = ("test_full.py", "test_true_ortho.py", "test_full_real.py", "test_digit_sequence.py",
                 "test_pipeline.py", "test_dsm.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))     # stable: in-module order kept


#: Lines measured by tests for the report at the end of the run (see :func:`measured`).
_MEASURED: list[str] = []


@pytest.fixture()
def measured(request):
    """``measured(line)`` adds a line to the "measured" section printed at the end of the run
    (side-by-side comparisons worth reading even when every test passes). The line travels with
    the test's report, so it reaches the summary from xdist's worker processes too."""
    return lambda line: request.node.user_properties.append(("measured", line))


def pytest_runtest_logreport(report):
    if report.when == "call":
        _MEASURED.extend(value for key, value in report.user_properties if key == "measured")


def pytest_terminal_summary(terminalreporter):
    if _MEASURED:
        terminalreporter.section("measured")
        for line in _MEASURED:
            terminalreporter.write_line(line)
