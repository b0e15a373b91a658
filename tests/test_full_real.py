"""Full mode on real data: Brighton Beach against NodeODM, Seneca's fixed wing without attitude
(a module of its own, so that a parallel run can take it beside the simulated surveys)."""

import numpy as np
import pytest
import rasterio

from aeromap.pipeline import MapConfig, Mode, run_map
from aeromap.quality import measure_offsets
from tests.conftest import shared


@pytest.mark.needs_shared_data
@pytest.mark.slow
def test_brighton_full_map_matches_nodeodm(tmp_path):
    images = shared("brighton_beach_dji", "images")
    reference = shared("brighton_beach_dji", "reference_nodeodm", "odm_orthophoto", "odm_orthophoto.tif")
    report = run_map(images, tmp_path, MapConfig(mode=Mode.FULL, resolution=0.1))
    sfm = report["stages"]["sfm"]
    assert report["photos_used"] == sfm["registered"] == 18
    assert report["reprojection_rms_px"] <= 0.8
    offsets = measure_offsets(tmp_path / "orthophoto.tif", reference, res=0.5, block=32)
    print(f"Brighton full vs NodeODM: {offsets.to_dict()}; sfm {sfm}")
    assert np.hypot(*offsets.median_m) <= 0.5
    assert len(offsets.shifts) >= 12


@pytest.mark.needs_shared_data
@pytest.mark.slow
def test_seneca_fixed_wing_without_attitude(tmp_path):
    report = run_map(shared("seneca_fixedwing_nir", "images"), tmp_path, MapConfig(mode=Mode.FULL, resolution=0.25))
    print(f"Seneca: {report['stages']['sfm']}")
    assert report["stages"]["sfm"]["registered"] >= 30
    with rasterio.open(tmp_path / "orthophoto.tif") as src:
        assert src.crs.to_epsg() == 32617
        assert np.count_nonzero(src.read(4, out_shape=(src.height // 8, src.width // 8))) > 0.5 * src.height * src.width / 64
