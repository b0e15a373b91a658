"""Read a cropped row of seven-segment glyphs with the learnt recogniser (no torch needed).

The recogniser is a small fully convolutional network (``aeromap.digits.train``) that turns a
row image, resized to ``INPUT_HEIGHT`` pixels, into one column of character probabilities per
4 pixels of width; the text is decoded from them as CTC does (best path: repeats merged,
blanks dropped), so no cell has to be cut. It was trained on synthetic rows only
(:mod:`aeromap.digits.rows`) and ships as ONNX weights run by OpenCV's ``cv2.dnn``.

Input: (H, W, 3) uint8 BGR or (H, W) uint8 gray, the display's reading region (a user's crop,
or what :mod:`aeromap.digits.find` returns), upright.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

#: Output classes after the CTC blank (class 0).
CHARS = "0123456789."
#: Network input height and the widest input (pixels); narrower rows are padded.
INPUT_HEIGHT, INPUT_WIDTH = 32, 256
#: Width in input pixels of one output column.
STRIDE = 4
MODEL = Path(__file__).with_name("models") / "rows.onnx"


@dataclass(frozen=True)
class RowReading:
    """The text read (digits and '.'), and the probability that all of it is right."""

    text: str
    confidence: float


def fit_input(image: np.ndarray) -> tuple[np.ndarray, int]:
    """A row image scaled to the network's input: ((INPUT_HEIGHT, INPUT_WIDTH, 3) uint8, used width).

    The row keeps its aspect, INPUT_HEIGHT high; a row wider than INPUT_WIDTH is scaled down to
    fit and centred vertically. The rest is filled with the image's median colour.
    """
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    h, w = image.shape[:2]
    scale = min(INPUT_HEIGHT / h, INPUT_WIDTH / w)
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    small = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    out = np.empty((INPUT_HEIGHT, INPUT_WIDTH, 3), np.uint8)
    out[:] = np.median(small.reshape(-1, 3), axis=0).astype(np.uint8)
    top = (INPUT_HEIGHT - nh) // 2
    out[top:top + nh, :nw] = small
    return out, nw


def normalise(batch: np.ndarray) -> np.ndarray:
    """(N, H, W, 3) uint8 → (N, 3, H, W) float32, each image to zero mean and unit spread."""
    x = batch.astype(np.float32)
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    std = x.std(axis=(1, 2, 3), keepdims=True) + 8.0
    return np.ascontiguousarray(((x - mean) / std).transpose(0, 3, 1, 2))


def best_path(log_probs: np.ndarray, width: int | None = None) -> RowReading:
    """Decode (T, classes) log probabilities: the most likely class per column, repeats merged,
    blanks dropped (columns of padding beyond ``width`` input pixels left out). Confidence: the
    probability of that text summed over all its alignments (:func:`text_log_probability`);
    0 when nothing is read."""
    if width is not None:
        log_probs = log_probs[: max(1, -(-width // STRIDE))]
    best = log_probs.argmax(axis=1)
    keep = (best != 0) & np.r_[True, best[1:] != best[:-1]]
    text = "".join(CHARS[k - 1] for k in best[keep])
    return RowReading(text, float(np.exp(text_log_probability(log_probs, text))) if text else 0.0)


def text_log_probability(log_probs: np.ndarray, text: str) -> float:
    """log P(text) under CTC for (T, classes) column log probabilities: the forward recursion
    over the text's labels interleaved with blanks."""
    labels = np.zeros(2 * len(text) + 1, int)
    labels[1::2] = [CHARS.index(c) + 1 for c in text]
    # a label may be reached from two back unless it is a blank or repeats the label before it
    skip = np.r_[False, False, (labels[2:] != 0) & (labels[2:] != labels[:-2])]
    alpha = np.full(len(labels), -np.inf)
    alpha[:2] = log_probs[0, labels[:2]]
    for column in log_probs[1:]:
        stay, step = alpha, np.r_[-np.inf, alpha[:-1]]
        jump = np.where(skip, np.r_[-np.inf, -np.inf, alpha[:-2]], -np.inf)
        alpha = np.logaddexp(np.logaddexp(stay, step), jump) + column[labels]
    return float(np.logaddexp(alpha[-1], alpha[-2]) if len(labels) > 1 else alpha[-1])


@lru_cache(maxsize=1)
def _net(path: str) -> cv2.dnn.Net:
    return cv2.dnn.readNetFromONNX(path)


def model_info(path: Path = MODEL) -> dict:
    """What the shipped weights were trained on (``rows.json`` beside them)."""
    return json.loads(path.with_suffix(".json").read_text())


def read_rows(images: list[np.ndarray], path: Path = MODEL) -> list[RowReading]:
    """Read each row image (see the module doc): one :class:`RowReading` per image."""
    if not images:
        return []
    fitted = [fit_input(im) for im in images]
    net = _net(str(path))
    net.setInput(normalise(np.stack([f for f, _ in fitted])))
    out = net.forward()                        # (N, classes, 1, T) log probabilities
    return [best_path(o[:, 0].T, w) for o, (_, w) in zip(out, fitted)]


def read_row(image: np.ndarray, path: Path = MODEL) -> RowReading:
    """Read one row image."""
    return read_rows([image], path)[0]
