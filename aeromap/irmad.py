"""IR-MAD: iteratively reweighted multivariate alteration detection (Nielsen 2007).

The MAD variates are the differences of the canonical variates of two dates' bands: the linear
combinations of each date that correlate most, then next most and so on. They are invariant to
any linear (affine) radiometric change of either date's bands — exposure, gain, tint, a haze
offset — so what is left is what changed. Each iteration weights every pixel by its probability
of no change (the chi-square of its standardised MAD variates) and fits again, so the unchanged
pixels alone decide what "no change" looks like.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.linalg import eigh
from scipy.stats import chi2

#: added to the covariance matrices' diagonals (bands that are constant or copies of each other)
RIDGE = 1e-6
#: the learnt model's residuals: least variance, DN² (8-bit sensor noise and rounding), so that
#: where it predicts the later date almost exactly its small misses are not change
NOISE_FLOOR = 4.0


@dataclass(frozen=True)
class Mad:
    """A fitted MAD transform of ``p`` bands: means (p,), canonical vectors (p, p) per date and
    the MAD variates' variances (p,)."""

    mean_x: np.ndarray
    mean_y: np.ndarray
    a: np.ndarray
    b: np.ndarray
    variance: np.ndarray
    iterations: int

    @property
    def bands(self) -> int:
        return len(self.variance)

    def chi_square(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Sum of the squared standardised MAD variates of pixels ``x``, ``y`` (N, p) → (N,)
        float32: chi-square with p degrees of freedom where nothing changed."""
        mad = (x - self.mean_x) @ self.a - (y - self.mean_y) @ self.b
        return np.sum(mad * mad / self.variance, axis=1).astype(np.float32)

    def no_change_probability(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return chi2.sf(self.chi_square(x, y), self.bands)


def _weighted_covariances(x: np.ndarray, y: np.ndarray, w: np.ndarray):
    w = w / w.sum()
    mx, my = w @ x, w @ y
    xc, yc = x - mx, y - my
    ridge = RIDGE * np.eye(x.shape[1])
    return mx, my, (xc * w[:, None]).T @ xc + ridge, (yc * w[:, None]).T @ yc + ridge, (xc * w[:, None]).T @ yc


def _truncation_factor(p: int, quantile: float) -> float:
    """What the covariance of the pixels whose chi-square (p degrees) is below its ``quantile``
    must be multiplied by to be the whole distribution's: P(χ²ₚ < t) / P(χ²ₚ₊₂ < t)."""
    cut = chi2.ppf(quantile, p)
    return float(chi2.cdf(cut, p) / chi2.cdf(cut, p + 2))


def _robust_variance(variates: np.ndarray, quantile: float = 0.99) -> np.ndarray:
    """Each MAD variate's variance (p,) over the no-change majority of ``variates`` (N, p).

    Start from the median absolute deviation, then twice: keep the pixels whose chi-square is
    below its ``quantile`` and take their mean square, scaled by the consistency factor of a
    truncated chi-square, P(χ²ₚ < t) / P(χ²ₚ₊₂ < t). (The textbook 2 (1 − ρ) of the weighted fit
    is too small: weighting by the no-change probability trims the unchanged pixels' own tails,
    and shrinks further with every iteration.)"""
    p = variates.shape[1]
    deviation = np.median(np.abs(variates - np.median(variates, axis=0)), axis=0)
    variance = np.maximum((1.4826 * deviation) ** 2, RIDGE)
    cut = chi2.ppf(quantile, p)
    factor = _truncation_factor(p, quantile)
    for _ in range(2):
        inliers = np.sum(variates**2 / variance, axis=1) < cut
        if inliers.sum() <= p:
            break
        variance = np.maximum(np.mean(variates[inliers] ** 2, axis=0) * factor, RIDGE)
    return variance


def fit_mad(x: np.ndarray, y: np.ndarray, iterations: int = 30, tolerance: float = 1e-4) -> Mad:
    """Fit IR-MAD on the pixels ``x``, ``y`` (N, p) of the two dates (a sample of pixels is
    plenty: the transform has p² parameters). Stops when the canonical correlations move by
    less than ``tolerance``."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    weights, previous = np.ones(len(x)), None
    for iteration in range(1, iterations + 1):
        mx, my, sxx, syy, sxy = _weighted_covariances(x, y, weights)
        squared, a = eigh(sxy @ np.linalg.solve(syy, sxy.T), sxx)    # ρ² ascending; aᵀ Sxx a = 1
        rho = np.sqrt(np.clip(squared, 0.0, 1.0))
        b = np.linalg.solve(syy, sxy.T @ a)
        b /= np.sqrt(np.maximum(np.sum(b * (syy @ b), axis=0), RIDGE))
        variates = (x - mx) @ a - (y - my) @ b
        mad = Mad(mx, my, a, b, _robust_variance(variates), iteration)
        weights = mad.no_change_probability(x, y) + 1e-12
        if previous is not None and np.max(np.abs(rho - previous)) < tolerance:
            break
        previous = rho
    return mad


@dataclass(frozen=True)
class Regression:
    """A nonlinear model of the later date from the first, learnt from the pair itself: a small
    neural network (scikit-learn's MLP) maps each pixel's first-date features to its later-date
    bands, trained on a sample, then again on the pixels whose residual says "no change" — the
    unchanged majority teaches it how the light, the season and the sensor differ, and what it
    cannot predict is change. The residuals' robust covariance turns them into a chi-square."""

    model: object
    inverse_cholesky: np.ndarray    # (p, p): whitens the residuals of the unchanged pixels

    @property
    def bands(self) -> int:
        return len(self.inverse_cholesky)

    def chi_square(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Squared whitened residuals of the later bands ``y`` (N, p) predicted from the first
        date's features ``x`` (N, f) → (N,) float32."""
        residual = (y - self.model.predict(x).reshape(y.shape)) @ self.inverse_cholesky.T
        return np.sum(residual * residual, axis=1).astype(np.float32)


def fit_regression(x: np.ndarray, y: np.ndarray, rounds: int = 2, seed: int = 0) -> Regression:
    """Fit :class:`Regression` on first-date features ``x`` (N, f) and later bands ``y`` (N, p)."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.neural_network import MLPRegressor
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    keep = np.ones(len(x), bool)
    p = y.shape[1]
    for _ in range(rounds):
        model = make_pipeline(StandardScaler(), MLPRegressor(hidden_layer_sizes=(32, 32), max_iter=60, early_stopping=True,
                                                            random_state=seed))
        scale = y[keep].std(axis=0) + 1e-6
        with warnings.catch_warnings():                      # 60 epochs are plenty for a few weights
            warnings.simplefilter("ignore", ConvergenceWarning)
            model.fit(x[keep], np.squeeze(y[keep] / scale, axis=1) if p == 1 else y[keep] / scale)
        residual = y - model.predict(x).reshape(y.shape) * scale
        variance = _robust_variance(residual)
        inliers = np.sum(residual**2 / variance, axis=1) < chi2.ppf(0.99, p)
        covariance = np.cov(residual[inliers].T).reshape(p, p) + NOISE_FLOOR * np.eye(p)
        keep = inliers
    whitening = np.linalg.inv(np.linalg.cholesky(covariance * _truncation_factor(p, 0.99)))
    return Regression(_Scaled(model, scale), whitening)


@dataclass(frozen=True)
class _Scaled:
    model: object
    scale: np.ndarray

    def predict(self, x: np.ndarray) -> np.ndarray:
        return self.model.predict(x).reshape(len(x), -1) * self.scale
