"""Shadows cast by a surface model under the sun, and the sun found from where a map is dark.

Two maps of one site flown on two dates are lit from two directions: what one shows in shadow the
other shows in the sun. With each map's DSM (``aeromap map --mode true`` writes one) the shadows
of either date follow from the sun's direction, which the map gives away by itself: the direction
whose cast shadows fall where the orthophoto is darker than its surroundings. Nothing depends on
the photos' clocks or time zones. Grids are north-up, rows southward; the sun is (azimuth from
north clockwise, elevation), degrees.
"""

from __future__ import annotations

import cv2
import numpy as np

#: A cell is in shadow when the shadow volume's top is this far above it (m): below the DSM's noise.
CLEARANCE_M = 0.3
#: Darkness is measured against the median grey level of the surroundings within this radius (m).
SURROUNDINGS_M = 8.0
#: Shadows are followed this far from their casters (m).
MAX_REACH_M = 60.0
#: The sun search: azimuths every AZIMUTH_STEP degrees, these elevations, then a finer look around the best.
AZIMUTH_STEP = 10.0
ELEVATIONS = (15.0, 25.0, 35.0, 45.0, 55.0, 65.0)


def shadow_heights(dsm: np.ndarray, res: float, sun: tuple[float, float], reach_m: float = np.inf) -> np.ndarray:
    """The top of the shadow volume over each DSM cell, (rows, cols) float32 (−inf: none).

    ``dsm`` (rows, cols) float32 heights on a north-up grid of ``res`` m. Marching toward the sun
    one cell at a time up to the height range / tan(elevation), or ``reach_m``, a cell lies in
    shadow when the DSM shifted by the step rises above its height + step · tan(elevation): the
    result is the highest of those shifted heights less the rise, so a cell is shadowed where it
    exceeds the DSM.
    """
    azimuth, elevation = np.radians(sun[0]), np.radians(sun[1])
    rise = np.tan(elevation)
    steps = int(np.ceil(min(float(dsm.max() - dsm.min()) / rise, reach_m) / res)) + 1
    low = float(dsm.min())
    top = np.full(dsm.shape, -np.inf, np.float32)
    for k in range(1, steps + 1):
        shift = np.float32([[1, 0, k * np.sin(azimuth)], [0, 1, -k * np.cos(azimuth)]])
        shifted = cv2.warpAffine(dsm, shift, (dsm.shape[1], dsm.shape[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=low)
        np.maximum(top, shifted - np.float32(k * res * rise), out=top)
    return top


def cast_shadows(dsm: np.ndarray, res: float, sun: tuple[float, float], reach_m: float = np.inf) -> np.ndarray:
    """Cells (rows, cols) bool of ``dsm`` (float32, ``res`` m cells) in the shadow of others
    (at most ``reach_m`` away)."""
    return shadow_heights(dsm, res, sun, reach_m) > dsm + CLEARANCE_M


def shadow_reach_m(relief_m: float, elevation_deg: float) -> float:
    """How far (m) a shadow reaches from a caster ``relief_m`` above the ground, at most
    MAX_REACH_M (the shadows of hills are not what two dates' maps are compared for)."""
    return min(relief_m / np.tan(np.radians(elevation_deg)), MAX_REACH_M)


def darkness(grey: np.ndarray, valid: np.ndarray, res: float) -> np.ndarray:
    """How much darker than its surroundings each cell is, (rows, cols) float32: the median
    log grey level within SURROUNDINGS_M less the cell's own (``grey`` (rows, cols) float, ``res``
    m cells); 0 where not ``valid``."""
    level = np.log(np.maximum(grey, 0) + 8.0).astype(np.float32)
    if not valid.any():
        return np.zeros(grey.shape, np.float32)
    low, span = float(level[valid].min()), max(float(np.ptp(level[valid])), 1e-3)
    scaled = np.clip((level - low) / span * 255, 0, 255).astype(np.uint8)
    size = 2 * max(1, int(SURROUNDINGS_M / res)) + 1
    median = cv2.medianBlur(scaled, size).astype(np.float32) / 255 * span + low
    return np.where(valid, median - level, 0).astype(np.float32)


def find_sun(dsm: np.ndarray, grey: np.ndarray, valid: np.ndarray, res: float) -> tuple[float, float] | None:
    """The sun (azimuth, elevation) whose shadows of ``dsm`` fall where ``grey`` is dark.

    ``dsm``, ``grey``, ``valid``: (rows, cols) on one north-up grid of ``res`` m (a metre or two
    is plenty). Each candidate is scored by how much darker than their surroundings the cells it
    shades are than the cells it leaves lit, weighted by √(p (1 − p)) of its shaded share p (the
    t statistic's dependence on the split), so a sun that shades one dark cell does not win. None
    when the DSM has no relief that casts a shadow.
    """
    dark = darkness(grey, valid, res)

    def score(sun: tuple[float, float]) -> float:
        shade = cast_shadows(dsm, res, sun, MAX_REACH_M) & valid
        share = shade.sum() / max(valid.sum(), 1)
        if shade.sum() < 10 or share > 0.5:
            return -np.inf
        return float((dark[shade].mean() - dark[valid & ~shade].mean()) * np.sqrt(share * (1 - share)))

    candidates = [(az, el) for el in ELEVATIONS for az in np.arange(0.0, 360.0, AZIMUTH_STEP)]
    scores = [score(c) for c in candidates]
    if not np.isfinite(np.max(scores)):
        return None
    az0, el0 = candidates[int(np.argmax(scores))]
    fine = [((az0 + da) % 360, float(np.clip(el0 + de, 5, 85)))
            for da in np.arange(-AZIMUTH_STEP, AZIMUTH_STEP + 1e-6, AZIMUTH_STEP / 4) for de in (-5.0, 0.0, 5.0)]
    best = max(fine, key=score)
    return float(best[0]), float(best[1])
