"""Whether full mode's reconstruction can be trusted, judged against the photos' own tags.

A block with too few tie points, or whose scale, position or attitudes the GPS/IMU tags
contradict, is not used: every photo is placed by its tags (as in quick mode). A block that
broke into pieces keeps its largest piece; the photos of the lost pieces (those whose ground no
registered photo sees) are placed by their tags, the others stay out.
"""

from __future__ import annotations

import numpy as np

from aeromap.frame import Frame, footprint

#: Fewer tie points than this per registered photo: the adjustment rests on too little.
MIN_POINTS_PER_PHOTO = 50
#: The block's size may differ from the tags' by this fraction (when the tags span enough).
MAX_SCALE_ERROR = 0.2
#: Median angle between adjusted and tagged attitudes beyond which the tags contradict the block.
MAX_ATTITUDE_DEG = 10.0


def distrust(adjusted: list[Frame], tagged: dict[str, Frame], points: int, sigma: tuple[float, float],
             attitude_tagged: set[str]) -> str | None:
    """Why the adjusted block cannot be trusted, or None.

    ``tagged``: each photo's frame from its tags, by name; ``sigma``: the tags' accuracy (m, 1σ)
    horizontally and vertically; ``attitude_tagged``: the photos whose tags carry an attitude."""
    sigma_h, sigma_v = sigma
    n = len(adjusted)
    if n < 3:
        return f"only {n} photos could be registered"
    if points < MIN_POINTS_PER_PHOTO * n:
        return f"too few tie points ({points} for {n} photos)"
    adj = np.array([f.pose.C for f in adjusted])
    tag = np.array([tagged[f.name].pose.C for f in adjusted])
    spread_adj = np.linalg.norm(adj[:, :2] - adj[:, :2].mean(axis=0), axis=1).mean()
    spread_tag = np.linalg.norm(tag[:, :2] - tag[:, :2].mean(axis=0), axis=1).mean()
    if spread_tag > 10 * sigma_h and abs(spread_adj / spread_tag - 1) > MAX_SCALE_ERROR:
        return f"its size is {spread_adj / spread_tag:.2f} × what the GPS positions give"
    off = float(np.sqrt(np.mean(np.sum((adj - tag)[:, :2] ** 2, axis=1))))
    if off > max(3 * np.sqrt(2) * sigma_h, 5.0):
        return f"its cameras lie {off:.1f} m (RMS) from their GPS positions"
    up = float(np.sqrt(np.mean((adj - tag)[:, 2] ** 2)))
    if up > max(3 * sigma_v, 5.0):
        return f"its cameras lie {up:.1f} m (RMS) above or below their tagged heights"
    turned = [_angle_deg(f.pose.R_wc, tagged[f.name].pose.R_wc) for f in adjusted if f.name in attitude_tagged]
    if turned and np.median(turned) > MAX_ATTITUDE_DEG:
        return f"its camera attitudes differ from the tags' by {np.median(turned):.0f}° (median)"
    return None


def lost_pieces(unregistered: list[Frame], registered: list[Frame], ground: float) -> list[Frame]:
    """The unregistered photos whose footprint centre (on a level ground at ``ground``) no
    registered photo's footprint holds: a piece of the block that was lost, not a photo whose
    ground its neighbours already show."""
    boxes = np.array([footprint(f, ground, ground) for f in registered]).reshape(-1, 4)
    lost = []
    for frame in unregistered:
        w, s, e, n = footprint(frame, ground, ground)
        x, y = (w + e) / 2, (s + n) / 2
        inside = (boxes[:, 0] <= x) & (x <= boxes[:, 2]) & (boxes[:, 1] <= y) & (y <= boxes[:, 3])
        if not inside.any():
            lost.append(frame)
    return lost


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle of the rotation between two rotation matrices (3, 3), degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1.0, 1.0))))
