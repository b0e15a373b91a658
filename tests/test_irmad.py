"""IR-MAD: invariant to linear radiometric change, chi-square where nothing changed."""

import numpy as np
import pytest
from scipy.stats import chi2

from aeromap.irmad import fit_mad


def _pair(n=20_000, changed=0.1, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.multivariate_normal([100, 90, 80], [[400, 300, 200], [300, 400, 250], [200, 250, 300]], n)
    mix = np.array([[1.2, 0.1, 0.0], [0.05, 0.9, 0.1], [0.0, 0.2, 1.1]])
    y = x @ mix + [15, -5, 30] + rng.normal(0, 4, x.shape)        # other light and tint, sensor noise
    change = np.arange(n) < changed * n
    y[change] = rng.uniform(0, 255, (change.sum(), 3))             # new surfaces
    return x, y, change


def test_no_change_is_chi_square_whatever_the_light():
    x, y, change = _pair()
    mad = fit_mad(x, y)
    z = mad.chi_square(x, y)
    assert np.median(z[~change]) == pytest.approx(chi2.median(3), rel=0.15)     # χ²(3) where nothing changed
    assert np.mean(z[change] > chi2.ppf(0.999, 3)) > 0.9                         # the new surfaces stand out
    assert np.mean(z[~change] > chi2.ppf(0.999, 3)) < 0.01


def test_invariant_to_an_affine_change_of_either_date():
    x, y, change = _pair(seed=1)
    z = fit_mad(x, y).chi_square(x, y)
    x2 = x @ np.diag([0.5, 2.0, 1.0]) + 40
    z2 = fit_mad(x2, y).chi_square(x2, y)
    np.testing.assert_allclose(z2, z, rtol=1e-3, atol=1e-3)


def test_the_same_image_twice_changes_nowhere():
    x, _, _ = _pair(seed=2)
    z = fit_mad(x, x).chi_square(x, x)
    assert np.all(z < 1e-3)
