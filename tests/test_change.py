"""Change detection: scores on real benchmarks, and a simulated site with exact truth."""

import json

import cv2
import numpy as np
import pytest
import rasterio
from click.testing import CliRunner
from rasterio.transform import from_origin

from aeromap.change import ChangeConfig, Method, epoch_pairs, lasting, metrics, run_change, scores
from aeromap.cli import main
from aeromap.errors import InputError
from aeromap.geodesy import lla_to_world, utm_crs
from aeromap.simulate import SurveySpec, make_scene
from tests.conftest import shared

RES = 0.25


def write(path, rgb, transform, crs="EPSG:32632", nodata_mask=None):
    data = np.moveaxis(rgb, 2, 0)
    profile = dict(driver="GTiff", width=rgb.shape[1], height=rgb.shape[0], count=3, dtype="uint8",
                   crs=crs, transform=transform)
    if nodata_mask is not None:
        data = data.copy()
        data[:, nodata_mask] = 0
        profile["nodata"] = 0
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(data)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """Three epochs of a simulated site: buildings added and removed after the first; a shadow
    east of one building in the second epoch only, north of it in the third only."""
    out = tmp_path_factory.mktemp("site")
    spec = SurveySpec(seed=11, texture_res=RES, buildings=8, trees=30)
    crs = utm_crs(spec.lat, spec.lon)
    e, n = lla_to_world(crs, spec.lat, spec.lon, 0.0)[:2, 0]
    scene = make_scene(spec, (e - 80, n - 80, e + 80, n + 80), crs)
    base = scene.texture
    rows, cols = base.shape[:2]
    rng = np.random.default_rng(5)
    truth = np.zeros((rows, cols), bool)
    later = base.copy()
    for r, c, h, w, colour in [(60, 80, 40, 60, (170, 60, 50)), (300, 420, 50, 36, (110, 110, 120)),
                               (480, 150, 36, 56, (150, 90, 60))]:           # new roofs
        later[r:r + h, c:c + w] = colour
        truth[r:r + h, c:c + w] = True
    for r, c, h, w in [(200, 250, 44, 44)]:                                   # a demolished building
        later[r:r + h, c:c + w] = cv2.GaussianBlur(base, (0, 0), 8)[r:r + h, c:c + w] * 0 + (120, 130, 70)
        truth[r:r + h, c:c + w] = True
    epochs = [base]
    for shadow in [(slice(300, 350), slice(456, 470)), (slice(286, 300), slice(420, 456))]:
        img = later.astype(np.float32) * 1.08 + 6 + rng.normal(0, 2, later.shape)
        img[shadow] *= 0.45
        epochs.append(np.clip(img, 0, 255).astype(np.uint8))
    transform = scene.texture_grid.transform
    write(out / "t0.tif", epochs[0], transform)
    # the second epoch: half a metre off (misregistered by 2 px) and a strip of no data
    nodata = np.zeros((rows, cols), bool)
    nodata[:, -30:] = True
    write(out / "t1.tif", epochs[1], transform * rasterio.Affine.translation(2, 0), nodata_mask=nodata)
    write(out / "t2.tif", epochs[2], transform)
    return out, truth


def test_simulated_pair_is_found(site, tmp_path):
    out, truth = site
    report = run_change([out / "t0.tif", out / "t2.tif"], tmp_path)
    with rasterio.open(tmp_path / "change.tif") as src:
        found = src.read(1)
        assert src.crs.to_epsg() == 32632 and src.nodata == 255
    s = scores(found == 1, truth)
    shown = {k: round(v, 3) for k, v in s.items() if k in ("precision", "recall", "f1", "kappa")}
    print(f"simulated pair: {json.dumps(shown)}")
    assert s["f1"] >= 0.8
    polygons = json.loads((tmp_path / "changes.geojson").read_text())["features"]
    assert 4 <= len(polygons) <= 8 and report["changes"] == len(polygons)
    largest = max(p["properties"]["area_m2"] for p in polygons)
    assert 40 * 60 * RES**2 <= largest <= 1.6 * 40 * 60 * RES**2      # the largest new roof, plus the blur's halo
    assert (tmp_path / "before.png").exists() and (tmp_path / "after.png").exists()


@pytest.mark.parametrize("method", ["irmad", "learnt", "multiscale", "celik"])
def test_the_same_image_twice_has_no_change(site, tmp_path, method):
    out, _ = site
    report = run_change([out / "t0.tif", out / "t0.tif"], tmp_path, ChangeConfig(method=Method(method)))
    assert report["pixels_changed"] == 0 and report["changes"] == 0


def test_relit_tells_a_shadow_from_a_new_surface():
    """A shadow (the ground's texture kept, the light × (0.45, 0.5, 0.6), bluer) or a neutral
    dimming of a textured ground is the same ground under other light; a new roof is not, and
    neither is the unchanged ground."""
    from aeromap.change import relit

    rng = np.random.default_rng(0)
    ground = cv2.resize(rng.uniform(100, 170, (40, 40, 3)).astype(np.float32), (160, 160))
    ground = np.clip(ground + rng.normal(0, 12, ground.shape), 0, 255).astype(np.uint8)
    inside = (slice(50, 110), slice(50, 110))
    core = (slice(56, 104), slice(56, 104))
    cases = {"shadow": (np.float32([0.45, 0.5, 0.6]), True), "dimmed": (np.float32([0.5, 0.5, 0.5]), True),
             "roof": (None, False)}
    for name, (light, expected) in cases.items():
        later = ground.copy()
        later[inside] = (170, 60, 50) if light is None else np.clip(ground[inside] * light, 0, 255)
        found = relit(ground, later, np.ones(3))
        assert (found[core].mean() > 0.9) == expected, name
        assert found[:40].mean() < 0.01, name                                  # the ground around: unchanged


def test_three_epochs_drop_the_one_off_shadow(site, tmp_path):
    """The AND over epochs drops what only one epoch shows, whatever the pair method flags."""
    out, truth = site
    report = run_change([out / "t0.tif", out / "t1.tif", out / "t2.tif"], tmp_path,
                        ChangeConfig(method=Method.MULTISCALE))
    assert report["shifts_px"][1][0] == pytest.approx(2.0, abs=0.2)         # the misregistration, measured
    with rasterio.open(tmp_path / "change_1.tif") as a, rasterio.open(tmp_path / "change.tif") as both:
        first, final = a.read(1), both.read(1)
        with rasterio.open(out / "t0.tif") as t0:
            col = round((both.transform.c - t0.transform.c) / RES)     # the common area starts here
    truth = truth[:, col:col + final.shape[1]]
    shadow = np.zeros_like(truth)
    shadow[300:350, 456 - col:470 - col] = True
    shadow &= ~cv2.dilate(truth.astype(np.uint8), np.ones((13, 13), np.uint8)).astype(bool)   # off the roof's halo
    assert (first[shadow] == 1).mean() > 0.5          # the pair with the shadow flags it
    assert (final[shadow] == 1).mean() < 0.05         # the AND drops it
    assert (final[:, -28:] == 255).all()              # no data where the second epoch had none
    assert scores(final == 1, truth, final != 255)["f1"] >= 0.8


def test_errors(site, tmp_path):
    out, _ = site
    with pytest.raises(InputError, match="at least two"):
        run_change([out / "t0.tif"], tmp_path)
    far = tmp_path / "far.tif"
    write(far, np.zeros((10, 10, 3), np.uint8), from_origin(100000, 100000, 1, 1))
    with pytest.raises(InputError, match="do not overlap"):
        run_change([out / "t0.tif", far], tmp_path / "x")
    cv2.imwrite(str(tmp_path / "plain.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InputError, match="not georeferenced"):
        run_change([out / "t0.tif", tmp_path / "plain.png"], tmp_path / "y")


def test_scores_by_hand():
    assert metrics(tp=30, fp=10, fn=20, tn=940) == pytest.approx(
        {"precision": 0.75, "recall": 0.6, "f1": 2 * 0.75 * 0.6 / 1.35,
         "kappa": (0.97 - (40 * 50 + 960 * 950) / 1e6) / (1 - (40 * 50 + 960 * 950) / 1e6)})


def szada_scores(method: Method, tmp_path) -> dict:
    root = shared("cd_sztaki_airchange_szada", "szada")
    total = np.zeros(4, int)
    for i in range(1, 8):
        run_change([root / str(i) / "im1.png", root / str(i) / "im2.png"], tmp_path / str(i), ChangeConfig(method=method))
        with rasterio.open(tmp_path / str(i) / "change.tif") as src:
            found = src.read(1) == 1
        s = scores(found, cv2.imread(str(root / str(i) / "gt.png"), cv2.IMREAD_GRAYSCALE) > 128)
        total += [s["tp"], s["fp"], s["fn"], s["tn"]]
    return metrics(*total)


@pytest.mark.needs_shared_data
@pytest.mark.slow
def test_szada_scores(tmp_path):
    """The published method as the literature reports it, and the default above it. (Szada is
    one of the sets the default's parameters were chosen on; its left-out score, which is what
    carries to a new site, is printed by benchmarks/change.py --scores.)"""
    celik = szada_scores(Method.CELIK, tmp_path / "celik")
    ours = szada_scores(ChangeConfig().method, tmp_path / "default")
    for name, s in (("celik", celik), ("default", ours)):
        print(f"Szada {name}: " + ", ".join(f"{k} {v:.3f}" for k, v in s.items()))
    assert 0.15 <= celik["f1"] <= 0.30
    assert ours["f1"] >= celik["f1"] + 0.1


@pytest.mark.slow
def test_cli(site, tmp_path):
    out, _ = site
    result = CliRunner().invoke(main, ["change", str(out / "t0.tif"), str(out / "t2.tif"), "-o", str(tmp_path),
                                       "--quiet", "--method", "celik"])
    assert result.exit_code == 0, result.output
    assert "changes" in result.stdout and (tmp_path / "change.tif").exists()
    assert json.loads((tmp_path / "report.json").read_text())["method"] == "celik"
    bad = CliRunner().invoke(main, ["change", str(out / "t0.tif"), "-o", str(tmp_path / "z")])
    assert bad.exit_code == 1 and "at least two" in bad.stderr


@pytest.mark.slow
def test_pca_projection_by_filters_equals_the_explicit_one():
    from aeromap.change import Classifier, neighbourhoods

    diff = np.random.default_rng(0).random((50, 60)).astype(np.float32)
    classifier = Classifier.fit([diff], ChangeConfig())
    rows, cols = np.mgrid[0:50, 0:60]
    explicit = classifier.pca.transform(neighbourhoods(diff, 4, rows.ravel(), cols.ravel()))
    np.testing.assert_allclose(classifier.features(diff).reshape(explicit.shape), explicit, atol=1e-5)
    labels = classifier.kmeans.predict(explicit).reshape(diff.shape)
    np.testing.assert_array_equal(classifier.predict(diff), np.isin(labels, classifier.change))


def test_a_change_must_last():
    """Three epochs: pairs (0, 1), (0, 2) and (1, 2). A new roof shows against the first twice
    and not between the later two; a car parked on the second date only shows once; a pitched
    roof's faces under three suns differ every time."""
    assert epoch_pairs(3) == [(0, 1), (0, 2), (1, 2)] and epoch_pairs(2) == [(0, 1)]
    roof, car, faces = (np.zeros((4, 4), bool) for _ in range(3))
    roof[0, 0] = car[1, 1] = faces[2, 2] = True
    masks = [roof | car | faces, roof | faces, car | faces]
    np.testing.assert_array_equal(lasting(masks, 2), roof)
    np.testing.assert_array_equal(lasting(masks[:1], 1), masks[0])
