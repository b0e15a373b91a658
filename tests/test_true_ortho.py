"""True orthophotos (``--mode true``) of a simulated town with tall buildings, judged against the
simulator's truth, beside full mode and orthority over the same DSM; and ODM's DJI test frames
over their DSM."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import rasterio
from scipy import ndimage
from skimage import measure

from aeromap.photos import scan
from aeromap.pipeline import MapConfig, Mode, run_map
from aeromap.poses import frames_from_file
from aeromap.quality import colour_mismatch, measure_offsets, read_rgb_on, roof_shifts
from aeromap.rasters import Grid
from aeromap.simulate import SurveySpec, simulate
from aeromap.terrain import Terrain
from aeromap.visibility import blind_spot_counts
from tests.conftest import shared

#: 30 photos from 60 m over 14 buildings 15–30 m tall: a quarter to half the flight height.
TOWN = SurveySpec(building_height=(15.0, 30.0))
ROOF_MIN_M = 12.0           # taller than any tree: DSM above the DTM by this much is a roof


@dataclass
class Truth:
    """The town's truth on a map's grid: true colours (rows, cols, 3), the pixels hidden from
    some photo that covers them (``occluded``) or from all (``unseen``), a band of ~0.2 m
    around every wall (resampling blurs it; the roof-edge test judges it), labelled roofs and
    the heights (rows, cols) above the ground."""

    town: Path
    grid: Grid
    above: np.ndarray
    reference: np.ndarray
    occluded: np.ndarray
    unseen: np.ndarray
    walls: np.ndarray
    roofs: np.ndarray

    @classmethod
    def on(cls, town: Path, ortho: Path) -> "Truth":
        with rasterio.open(ortho) as src:
            grid = Grid(src.crs, src.bounds.left, src.bounds.top, src.res[0], (src.height, src.width))
        dsm = Terrain.from_dem(town / "truth" / "dsm.tif", grid.crs)
        above = dsm.sample(grid) - Terrain.from_dem(town / "truth" / "dtm.tif", grid.crs).sample(grid)
        _, frames = frames_from_file(scan(town / "images").photos, town / "truth" / "poses.json", [])
        covering, hiding = blind_spot_counts(frames, grid, dsm)
        walls = ndimage.maximum_filter(above, 9) - ndimage.minimum_filter(above, 9) > 1.0
        roofs = measure.label(ndimage.binary_opening(above > ROOF_MIN_M, iterations=3))
        return cls(town, grid, above, read_rgb_on(town / "truth" / "ortho.tif", grid)[0], hiding > 0,
                   (covering > 0) & (hiding == covering), walls, roofs)

    def score(self, ortho: Path) -> dict:
        """Ghosts (wrong colour on occluded ground or roofs, off the wall band) as a share of
        the occluded area, roof outline shifts and block offsets (GSD), unseen pixels filled."""
        image, valid = read_rgb_on(ortho, self.grid)
        ghosts = colour_mismatch(image, valid, self.reference) & self.occluded & ~self.walls
        shifts = np.hypot(*roof_shifts(image, valid, self.reference, self.roofs).T)
        reference = self.town / "truth" / "ortho.tif"
        ground = measure_offsets(ortho, reference, self.grid.res, 64, select=self._where(lambda h: abs(h) <= 0.1))
        roofs = measure_offsets(ortho, reference, self.grid.res, 64, select=self._where(lambda h: h >= ROOF_MIN_M))
        unseen = self.unseen & ~self.walls
        return {"ghost_share": ghosts.sum() / self.occluded.sum(), "roofs_judged": len(shifts),
                "roof_shift_max_gsd": shifts.max(), "ground_rmse_gsd": ground.rmse_m / self.grid.res,
                "roof_rmse_gsd": roofs.rmse_m / self.grid.res, "roof_blocks": len(roofs.shifts),
                "unseen_filled_share": (valid & unseen).sum() / max(unseen.sum(), 1)}


    def _where(self, test):
        """A ``select`` for :func:`measure_offsets`: blocks whose heights above the ground all pass ``test``."""
        def select(block: Grid) -> bool:
            part = self.grid.slices(block.bounds)
            return part is not None and bool(np.all(test(self.above[part])))
        return select


@pytest.fixture(scope="module")
def town(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("town")
    simulate(out, TOWN)
    return out


def _map(town: Path, out: Path, mode: Mode, **options) -> dict:
    """``aeromap map`` on the true cameras (the judged part is the orthophoto, not the poses)."""
    return run_map(town / "images", out, MapConfig(mode=mode, cameras=town / "truth" / "poses.json", **options))


@pytest.fixture(scope="module")
def true_map(town, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("true")
    return out / "orthophoto.tif", _map(town, out, Mode.TRUE, dsm=town / "truth" / "dsm.tif")


@pytest.fixture(scope="module")
def truth(town, true_map) -> Truth:
    return Truth.on(town, true_map[0])


def test_true_orthophoto_has_no_ghosts_and_true_roofs(true_map, truth, measured):
    got = truth.score(true_map[0])
    measured("true orthophoto of the simulated town (truth DSM): " + _line(got))
    assert got["ghost_share"] <= 0.01
    assert got["roofs_judged"] >= 4 and got["roof_shift_max_gsd"] <= 2.0
    assert got["ground_rmse_gsd"] <= 1.5 and got["roof_rmse_gsd"] <= 1.5 and got["roof_blocks"] >= 30
    assert got["unseen_filled_share"] <= 0.01               # what no photo sees is left no-data


def test_the_report_counts_the_blind_spots(true_map, truth):
    occlusion = true_map[1]["occlusion"]
    pixel = truth.grid.res ** 2
    assert occlusion["occluded_area_m2"] == pytest.approx(truth.occluded.sum() * pixel, rel=0.1)
    assert occlusion["unseen_area_m2"] == pytest.approx(truth.unseen.sum() * pixel, rel=0.25)
    assert occlusion["unseen_regions"] >= measure.label(truth.unseen & ~truth.walls).max() // 4 > 0
    assert 1 < occlusion["photos_hiding_mean"] < 10
    assert sum(occlusion["hidden_m2_by_photo"].values()) >= occlusion["occluded_area_m2"]


def test_full_mode_and_orthority_over_the_dsm_leave_ghosts(town, true_map, truth, tmp_path, measured):
    full = tmp_path / "full"
    _map(town, full, Mode.FULL, dem=town / "truth" / "dsm.tif")
    got = truth.score(full / "orthophoto.tif")
    measured("full mode over the same DSM:                      " + _line(got))
    assert got["ghost_share"] > 0.05                          # the roofs' ghosts on the ground they hide
    assert got["unseen_filled_share"] > 0.9
    pytest.importorskip("orthority", reason="orthority not installed (pip install --no-deps orthority)")
    from tests.peer_orthority import nearest_nadir_mosaic
    mosaic = nearest_nadir_mosaic(town / "images", town / "truth" / "poses.json", town / "truth" / "dsm.tif",
                                  truth.grid, tmp_path / "orthority")
    got = truth.score(mosaic)
    measured("orthority over the same DSM, nearest-nadir mosaic: " + _line(got))
    assert got["ghost_share"] > 0.05


def test_odm_dji_frames_over_their_dsm(tmp_path, measured):
    odm = shared("orthority_testdata", "odm")
    report = run_map(odm / "images", tmp_path, MapConfig(mode=Mode.TRUE, dsm=odm / "odm_dem" / "dsm.tif",
                                                         cameras=odm / "opensfm" / "reconstruction.json"))
    occlusion = report["occlusion"]
    measured(f"ODM DJI frames (4, gimbal -60°) over ODM's DSM: {occlusion['occluded_area_m2']:.0f} m² occluded "
             f"in {occlusion['photos_hiding_mean']:.2f} photos on average, {occlusion['unseen_area_m2']:.0f} m² "
             f"in {occlusion['unseen_regions']} places seen by none")
    assert report["photos_used"] == 4 and (tmp_path / "dsm.tif").exists()
    assert 0 < occlusion["unseen_area_m2"] < occlusion["occluded_area_m2"]
    assert all(v > 0 for v in occlusion["hidden_m2_by_photo"].values())   # oblique: each photo is blind somewhere
    stages = json.loads((tmp_path / "report.json").read_text())["stages"]
    assert stages["dsm"]["source"].endswith("dsm.tif")


def _line(score: dict) -> str:
    return (f"ghosts {100 * score['ghost_share']:.2f} % of the occluded area, roof outlines within "
            f"{score['roof_shift_max_gsd']:.2f} GSD ({score['roofs_judged']} roofs), offsets RMSE ground "
            f"{score['ground_rmse_gsd']:.2f} / roofs {score['roof_rmse_gsd']:.2f} GSD, "
            f"{100 * score['unseen_filled_share']:.1f} % of the unseen area filled")
