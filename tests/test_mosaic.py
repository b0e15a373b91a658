"""Seamlines, gain compensation and multiband blending of mosaic windows (aeromap.mosaic)."""

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from rasterio.windows import Window

from aeromap.mosaic import (
    _gain_window,
    _Scene,
    blend_box,
    blend_window,
    cache_budget,
    edge_distance,
    label_pad,
    levels_for,
    overlap_means,
    overlap_stats,
    pad_for,
    seam_labels,
    solve_gains,
    window_pad,
)
from aeromap.rasters import Grid


def smooth_image(rows, cols, seed=0, lo=40.0, hi=200.0, texture=0.0):
    """A smooth (rows, cols, 3) float32 scene in [lo, hi], optionally with fine texture."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(lo, hi, (rows // 64 + 4, cols // 64 + 4, 3)).astype(np.float32)
    img = cv2.resize(coarse, ((cols // 64 + 4) * 64, (rows // 64 + 4) * 64), interpolation=cv2.INTER_CUBIC)
    img = img[64:64 + rows, 64:64 + cols]
    if texture:
        img = img + cv2.GaussianBlur(rng.normal(0, texture, img.shape).astype(np.float32), (0, 0), 1.0)
    return np.ascontiguousarray(np.clip(img, lo, hi), np.float32)


def columns(rows, cols, lo, hi):
    """Mask of the columns lo <= x < hi."""
    x = np.arange(cols)
    return np.broadcast_to((x >= lo) & (x < hi), (rows, cols)).copy()


def nadir_cost(valid, centre):
    """tan-like cost: distance to a nadir point (row, col), +inf off ``valid``."""
    rows, cols = valid.shape
    dy = (np.arange(rows, dtype=np.float32) - np.float32(centre[0]))[:, None]
    dx = (np.arange(cols, dtype=np.float32) - np.float32(centre[1]))[None, :]
    return np.where(valid, np.hypot(dy, dx) / np.float32(500.0), np.float32(np.inf))


def disk(shape, centre, radius):
    """Mask of a filled circle at (row, col)."""
    mask = np.zeros(shape, np.uint8)
    cv2.circle(mask, (int(centre[1]), int(centre[0])), int(radius), 1, -1)
    return mask.astype(bool)


def seam_columns(labels, left, right):
    """Per row, the first column labelled ``right`` after the last labelled ``left``."""
    out = []
    for row in labels:
        last_left = np.nonzero(row == left)[0].max()
        assert (row[last_left + 1:] != left).all()
        assert row[last_left + 1] == right
        out.append(last_left + 1)
    return np.array(out)


# --- seam_labels --------------------------------------------------------------------------------

def test_window_border_is_not_a_photo_edge():
    valid = np.ones((50, 80), bool)
    assert (edge_distance(valid, 20.0) == 20.0).all()
    valid[:, 40] = False
    d = edge_distance(valid, 20.0)
    assert d[0, 41] == 1.0 and d[0, 45] == 5.0 and d[0, 39] == 1.0
    assert (d[:, :15] == 20.0).all() and (d[:, 66:] == 20.0).all()     # border rows/cols too


def two_photos(rows=120, cols=1000, a=(0, 600), b=(400, 1000), nadir_a=(60, 100), nadir_b=(60, 450)):
    va, vb = columns(rows, cols, *a), columns(rows, cols, *b)
    return [va, vb], [nadir_cost(va, nadir_a), nadir_cost(vb, nadir_b)]


def test_seam_at_middle_of_narrow_overlap():
    # B is nearer nadir all over the overlap: nadir alone would give B everything from col 400.
    valid, nadir = two_photos()
    labels = seam_labels(valid, nadir, edge_clip=150)
    assert labels.dtype == np.int16 and labels.shape == (120, 1000)
    assert (labels[:, :400] == 0).all() and (labels[:, 600:] == 1).all()
    seam = seam_columns(labels, 0, 1)
    assert (np.abs(seam - 500) <= 1).all()                 # d_A = 600 - x = d_B = x - 399


@pytest.mark.parametrize("nadir_a, nadir_b, expected", [
    ((60, 100), (60, 450), 449),       # nadir seam at 275: clamped to 50 px inside B
    ((60, 300), (60, 700), 500),       # nadir seam at 500, inside the zone where both are at the clip
    ((60, 600), (60, 950), 551),       # nadir seam at 775: clamped to 50 px inside A
])
def test_wide_overlap_follows_nadir_clamped_away_from_edges(nadir_a, nadir_b, expected):
    # Overlap 400-600, clip 50: both photos are at the clip on 449-550, where nadir decides.
    valid, nadir = two_photos(nadir_a=nadir_a, nadir_b=nadir_b)
    labels = seam_labels(valid, nadir, edge_clip=50)
    assert (np.abs(seam_columns(labels, 0, 1) - expected) <= 1).all()


def test_nadir_seam_inside_the_clipped_zone():
    valid, nadir = two_photos(a=(0, 800), b=(200, 1000), nadir_a=(60, 300), nadir_b=(60, 640))
    labels = seam_labels(valid, nadir, edge_clip=50)
    assert (np.abs(seam_columns(labels, 0, 1) - 470) <= 1).all()      # midway between nadirs


def test_blind_spot_goes_to_the_other_photo_with_a_margin():
    rows, cols = 300, 1100
    valid, nadir = two_photos(rows, cols)
    hole = disk((rows, cols), (150, 470), 15)
    valid[0] &= ~hole
    nadir[0][hole] = np.inf
    labels = seam_labels(valid, nadir, edge_clip=150)
    near = cv2.dilate(hole.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (41, 41))) > 0
    assert (labels[near] == 1).all()                       # the hole and 20 px around it
    assert (labels[:30, :499] == 0).all()                  # > d_B from it: the middle seam holds
    assert (labels[:, 1000:] == -1).all()                  # no photo
    assert ((labels >= 0) == (valid[0] | valid[1])).all()


def random_survey(rows, cols, seed, grid=(2, 3), holes=10):
    """Photos on a jittered grid, overlapping by ≈ 50 %, with round blind spots: (valid, nadir)."""
    rng = np.random.default_rng(seed)
    cell = np.array([rows / grid[0], cols / grid[1]])
    yy, xx = np.arange(rows)[:, None], np.arange(cols)[None, :]
    valid, nadir = [], []
    for i in range(grid[0]):
        for j in range(grid[1]):
            centre = (np.array([i, j]) + 0.5 + rng.uniform(-0.15, 0.15, 2)) * cell
            half = 0.75 * cell * rng.uniform(0.85, 1.15, 2)
            v = (np.abs(yy - centre[0]) < half[0]) & (np.abs(xx - centre[1]) < half[1])
            for _ in range(holes):
                v &= ~disk((rows, cols), (rng.integers(0, rows), rng.integers(0, cols)), rng.integers(5, 25))
            valid.append(v)
            nadir.append(nadir_cost(v, centre))
    return valid, nadir


def crop(arrays, c0, c1):
    return [a[:, c0:c1] for a in arrays]


def test_labels_of_padded_half_windows_match_the_whole():
    rows, cols, clip = 300, 1200, 40
    valid, nadir = random_survey(rows, cols, seed=3)
    hole = disk((rows, cols), (150, 615), 8)               # just beyond the split of a window
    k = seam_labels(valid, nadir, clip)[150, 600]          # padded too little: it cannot see it
    assert k >= 0
    valid[k] &= ~hole
    nadir[k][hole] = np.inf
    whole = seam_labels(valid, nadir, clip)
    assert len(np.unique(whole)) == 7                      # six photos and -1

    def halves(pad):
        left = seam_labels(crop(valid, 0, 600 + pad), crop(nadir, 0, 600 + pad), clip)
        right = seam_labels(crop(valid, 600 - pad, cols), crop(nadir, 600 - pad, cols), clip)
        return left[:, :600], right[:, pad:]

    assert label_pad(clip) == 41
    left, right = halves(label_pad(clip))
    assert (left == whole[:, :600]).all() and (right == whole[:, 600:]).all()
    left, right = halves(4)                                # too little padding: they differ
    assert not ((left == whole[:, :600]).all() and (right == whole[:, 600:]).all())


# --- gains --------------------------------------------------------------------------------------

def test_overlap_stats_match_a_loop_over_pairs():
    rng = np.random.default_rng(1)
    patches = [rng.uniform(0, 255, (20, 30, 3)).astype(np.float32) for _ in range(3)]
    valid = [rng.random((20, 30)) < p for p in (0.3, 0.6, 0.9)]
    patches[0][~valid[0]] = np.nan                         # garbage off the valid area
    index = [4, 0, 2]
    sums, counts = np.zeros((5, 5, 3)), np.zeros((5, 5))
    overlap_stats(patches, valid, index, sums, counts)
    overlap_stats(patches, valid, index, sums, counts)     # accumulates
    for a, i in enumerate(index):
        for b, j in enumerate(index):
            both = valid[a] & valid[b]
            assert counts[i, j] == 2 * both.sum()
            np.testing.assert_allclose(sums[i, j], 2 * patches[a][both].astype(np.float64).sum(0), rtol=1e-9)
    assert counts[1].sum() == 0 and counts[3].sum() == 0
    means = overlap_means(sums, counts)
    assert np.isfinite(means).all() and (means[1] == 0).all()


GAINS = np.array([1.0, 1.2, 0.8])


def gain_survey():
    """Three photos of one scene (gains 1, 1.2, 0.8) in a row, and a fourth that overlaps none."""
    rows, cols = 200, 900
    truth = smooth_image(rows, cols, seed=5, lo=60, hi=160)
    ranges = [(0, 400), (250, 650), (500, 900)]
    valid = [columns(rows, cols, *r) for r in ranges]
    patches = [truth * g for g in GAINS]
    sums, counts = np.zeros((4, 4, 3)), np.zeros((4, 4))
    for rs in (slice(0, 120), slice(120, rows)):           # two low-resolution windows
        overlap_stats([p[rs] for p in patches], [v[rs] for v in valid], [0, 1, 2], sums, counts)
    overlap_stats([truth[:50, :50]], [np.ones((50, 50), bool)], [3], sums, counts)
    return overlap_means(sums, counts), counts


def test_solve_gains_equalises_overlaps():
    means, counts = gain_survey()
    gains = solve_gains(means, counts, sigma_n=10.0, sigma_g=1.0)
    assert gains.shape == (4, 3) and gains.dtype == np.float64
    corrected = gains[:3] * GAINS[:, None]                 # should be equal for all photos
    np.testing.assert_allclose(corrected / corrected[0], 1.0, atol=0.01)
    for i, j in [(0, 1), (1, 2)]:
        np.testing.assert_allclose(gains[i] * means[i, j], gains[j] * means[j, i], rtol=0.01)
    np.testing.assert_array_equal(gains[3], 1.0)           # no overlaps: unchanged


def test_default_prior_shrinks_the_correction():
    # OpenCV's defaults: the prior keeps gains near 1 and leaves part of the mismatch.
    means, counts = gain_survey()
    gains = solve_gains(means, counts)
    corrected = gains[:3] * GAINS[:, None]
    spread = corrected.max(0) / corrected.min(0) - 1
    assert (spread < 0.15).all() and (spread > 0.02).all()          # 50 % before
    assert np.abs(gains[:3] - 1).max() < 0.25


def test_gain_windows_span_about_a_footprint_whatever_the_survey_size():
    """The gain statistics stack the patches of every photo in a window: their windows follow the
    photos' footprints (80 × 60 m here), not the coarse grid's extent, so a larger survey means
    more windows, not more photos in each."""
    boxes = [(x, 0.0, x + 80.0, 60.0) for x in np.arange(0.0, 2000.0, 20.0)]
    scene = _Scene([], boxes, np.ones((len(boxes), 3)))
    assert _gain_window(scene, 0.5) == 120
    assert _gain_window(scene, 0.05) == 512 and _gain_window(scene, 5.0) == 64     # clipped
    assert _gain_window(_Scene([], [], np.ones((0, 3))), 0.5) == 512


def block_scene(lines: int, per_line: int) -> _Scene:
    """Footprints (80 × 60 m) of a survey block, lines 32 m apart, photos 15 m apart; 1200 × 900 px."""
    boxes = [(32.0 * i, 15.0 * j, 32.0 * i + 80.0, 15.0 * j + 60.0) for i in range(lines) for j in range(per_line)]
    frames = [SimpleNamespace(camera=SimpleNamespace(width=1200, height=900))] * len(boxes)
    return _Scene(frames, boxes, np.ones((len(boxes), 3)))


def test_photo_cache_follows_the_overlap_not_the_survey_size():
    """Each worker's cache holds twice the photos of the busiest padded window: once the block is
    longer and wider than a window's reach, four times the photos need no more, and the budget
    given is the most it takes."""
    budgets = {}
    for lines, per_line in ((10, 10), (20, 25), (40, 50)):
        scene = block_scene(lines, per_line)
        west, south, east, north = np.array(scene.boxes).T
        grid = Grid(None, west.min(), north.max(), 0.2, (int((north.max() - south.min()) / 0.2),
                                                          int((east.max() - west.min()) / 0.2)))
        windows = list(grid.windows(512))
        budgets[lines] = cache_budget(scene, grid, windows, 40, 1, 1e6)
        assert cache_budget(scene, grid, windows, 40, 2, 1e6) == pytest.approx(budgets[lines] / 4)  # decoded at 1/2
        assert cache_budget(scene, grid, windows, 40, 1, 100.0) == 100.0
        if lines == 10:                       # the busiest padded window's photos, counted one by one
            busiest = max(sum(grid.window_grid(Window(w.col_off - 40, w.row_off - 40, w.width + 80, w.height + 80))
                              .slices(box) is not None for box in scene.boxes) for w in windows)
            assert budgets[lines] == pytest.approx(2 * busiest * 1200 * 900 * 3 / 1e6)
    assert budgets[20] == budgets[40] < 1000          # 84 photos of 3.24 MB, twice; the 2,000 are 6.5 GB


# --- blend_window -------------------------------------------------------------------------------

def test_identical_patches_blend_to_the_input():
    rows, cols = 400, 600
    img = smooth_image(rows, cols, seed=2, lo=0, hi=255, texture=20).round().astype(np.uint8)
    valid, nadir = random_survey(rows, cols, seed=8, holes=6)
    labels = seam_labels(valid, nadir, 30)
    assert (labels < 0).any() and len(np.unique(labels)) == 7
    patches = [np.where(v[..., None], img, 255 - img) for v in valid]     # garbage off valid
    rgb, alpha = blend_window(patches, valid, labels, 5)
    assert rgb.dtype == np.uint8 and alpha.dtype == np.uint8 and rgb.shape == img.shape
    seen = labels >= 0
    assert (np.abs(rgb.astype(int) - img)[seen] <= 1).all()
    assert (alpha == np.where(seen, 255, 0)).all() and (rgb[~seen] == 0).all()


def test_labels_cleared_over_valid_data_blend_cleanly():
    # The caller may clear labels where photos do see the ground (e.g. outside an area of interest).
    rows, cols = 256, 1024
    img = smooth_image(rows, cols, seed=3, lo=0, hi=255, texture=20).round().astype(np.uint8)
    valid = [np.ones((rows, cols), bool), ~columns(cols, rows, 0, 64).T]          # B: not rows < 64
    labels = np.where(np.arange(cols) < 512, 0, 1).astype(np.int16)[None].repeat(rows, 0)
    labels[:64] = -1
    rgb, alpha = blend_window([img, np.where(valid[1][..., None], img, 0)], valid, labels, 5)
    assert (np.abs(rgb.astype(int) - img)[64:] <= 1).all() and (alpha[:64] == 0).all()


def test_brightness_step_is_spread_over_many_pixels():
    rows, cols = 128, 1024
    base = smooth_image(rows, cols, seed=4, lo=30, hi=200, texture=10).round()
    labels = np.where(np.arange(cols) < 512, 0, 1).astype(np.int16)[None].repeat(rows, 0)
    patches = [base.astype(np.uint8), (base + 20).astype(np.uint8)]
    rgb, _ = blend_window(patches, [np.ones((rows, cols), bool)] * 2, labels, 5)
    ramp = rgb.astype(float) - base
    assert np.abs(ramp[:, :300]).max() <= 1 and np.abs(ramp[:, -300:] - 20).max() <= 1
    assert np.abs(np.diff(ramp, axis=1)).max() <= 2       # a hard seam would step by 20
    profile = ramp.mean(axis=(0, 2))
    assert 8 < profile[512] < 12                           # centred on the seam,
    assert np.argmax(profile > 19) - np.argmax(profile > 1) > 64      # ≈ 2.7 · 2**levels wide


def garbage_scene(rows=300, cols=1024):
    truth = smooth_image(rows, cols, seed=6, lo=40, hi=200, texture=12).round()
    valid = [columns(rows, cols, 0, 600), columns(rows, cols, 400, 1024)]
    valid[0] &= ~disk((rows, cols), (150, 470), 60)        # a blind spot of A across the overlap
    valid[1] &= ~disk((rows, cols), (80, 900), 30)         # one of B where only B sees: no photo
    nadir = [nadir_cost(valid[0], (150, 300)), nadir_cost(valid[1], (150, 700))]
    labels = seam_labels(valid, nadir, 64)
    return truth, valid, labels


def test_garbage_in_invalid_areas_never_reaches_the_output():
    truth, valid, labels = garbage_scene()
    rng = np.random.default_rng(0)
    noisy = [np.where(v[..., None], truth, rng.choice([0, 255], truth.shape)).astype(np.uint8) for v in valid]
    noisy[1] = np.where(valid[1][..., None], noisy[1], np.nan).astype(np.float32)
    zeros = [np.where(v[..., None], truth, 0).astype(np.uint8) for v in valid]
    rgb, alpha = blend_window(noisy, valid, labels, 5)
    np.testing.assert_array_equal(rgb, blend_window(zeros, valid, labels, 5)[0])
    seen = labels >= 0
    assert not seen.all()
    assert (alpha[seen] == 255).all() and (alpha[~seen] == 0).all() and (rgb[~seen] == 0).all()
    # One scene seen by both photos: the true image, blind spots, seams and gap notwithstanding.
    assert (np.abs(rgb.astype(float) - truth)[seen] <= 1).all()


def test_labels_must_lie_within_valid():
    truth, valid, labels = garbage_scene()
    with pytest.raises(ValueError, match="not valid"):
        blend_window([truth, truth], [valid[0], valid[1] & ~columns(300, 1024, 700, 710)], labels)


def tiling_scene(rows=1024, cols=2048, seed=11):
    """Photos of a textured scene with ±10 % gains and blind spots: (patches, valid, nadir)."""
    truth = smooth_image(rows, cols, seed=seed, lo=30, hi=200, texture=12)
    valid, nadir = random_survey(rows, cols, seed=seed, grid=(2, 4), holes=10)
    rng = np.random.default_rng(seed)
    garbage = rng.integers(0, 256, truth.shape, dtype=np.uint8)
    patches = [np.where(v[..., None], truth * np.float32(rng.uniform(0.9, 1.1)), garbage) for v in valid]
    return patches, valid, nadir


@pytest.fixture(scope="module")
def tiling():
    patches, valid, nadir = tiling_scene()
    labels = seam_labels(valid, nadir, 64)
    assert len(np.unique(labels)) == 9
    return patches, valid, nadir, labels, blend_window(patches, valid, labels, 5)[0]


def halves_differ(whole, blend_half, pad, cols=2048):
    """Max |difference| between the whole scene and its two padded half windows, interior only."""
    half = cols // 2
    left = blend_half(0, half + pad)[:, :half]
    right = blend_half(half - pad, cols)[:, pad:]
    return max(np.abs(left.astype(int) - whole[:, :half]).max(), np.abs(right.astype(int) - whole[:, half:]).max())


def test_padded_windows_blend_like_the_whole(tiling):
    patches, valid, _, labels, whole = tiling

    def blend_half(c0, c1):
        return blend_window(crop(patches, c0, c1), crop(valid, c0, c1), labels[:, c0:c1], 5)[0]

    assert pad_for(5) == 128
    assert halves_differ(whole, blend_half, pad_for(5)) <= 1
    assert halves_differ(whole, blend_half, 32) > 1        # the padding matters


def test_windows_that_compute_their_own_labels_blend_like_the_whole(tiling):
    patches, valid, nadir, _, whole = tiling
    pad = window_pad(64, 5)
    assert pad == 224 and pad % 32 == 0                    # 66 + 128, on the lattice

    def blend_half(c0, c1):
        labels = seam_labels(crop(valid, c0, c1), crop(nadir, c0, c1), 64)
        return blend_window(crop(patches, c0, c1), crop(valid, c0, c1), labels, 5)[0]

    assert halves_differ(whole, blend_half, pad) <= 1


def test_each_photo_blended_over_its_own_box_blends_like_the_whole(tiling):
    patches, valid, _, labels, whole = tiling
    boxes = [blend_box(labels == k, 5) for k in range(len(patches))]
    areas = [(b[0].stop - b[0].start) * (b[1].stop - b[1].start) for b in boxes]
    assert sum(areas) < 0.75 * len(patches) * labels.size          # the point of it
    for k, (rows, cols) in enumerate(boxes):
        assert rows.start % 32 == 0 and cols.start % 32 == 0
        assert (labels[rows, cols] == k).sum() == (labels == k).sum()
    rgb, _ = blend_window([p[b] for p, b in zip(patches, boxes)], [v[b] for v, b in zip(valid, boxes)],
                          labels, 5, boxes)
    assert np.abs(rgb.astype(int) - whole).max() <= 1
    with pytest.raises(ValueError, match="lattice"):
        shifted = [(slice(r.start + 1, r.stop), c) for r, c in boxes]
        blend_window([p[b] for p, b in zip(patches, shifted)], [v[b] for v, b in zip(valid, shifted)],
                     labels, 5, shifted)


def test_a_box_too_tight_for_the_pyramid_changes_the_blend(tiling):
    patches, valid, _, labels, whole = tiling

    def tighter(axis: slice, size: int) -> slice:      # 32 px of margin left instead of 128
        return slice(axis.start + 96 if axis.start else 0, axis.stop - 96 if axis.stop < size else size)

    tight = [(tighter(r, labels.shape[0]), tighter(c, labels.shape[1]))
             for r, c in (blend_box(labels == k, 5) for k in range(len(patches)))]
    rgb, _ = blend_window([p[b] for p, b in zip(patches, tight)], [v[b] for v, b in zip(valid, tight)],
                          labels, 5, tight)
    assert np.abs(rgb.astype(int) - whole).max() > 1


def test_padding_rule():
    assert [pad_for(n) for n in (3, 4, 5, 6)] == [32, 64, 128, 256]
    assert levels_for(128) == 5 and levels_for(255) == 5 and levels_for(256) == 6 and levels_for(10) == 1
    assert window_pad(50, 5) == 192 and window_pad(64, 4) == 144 and window_pad(62, 5) == 192
    assert label_pad(64) == 66 and label_pad(100) == 102
