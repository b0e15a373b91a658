"""Train the seven-segment row recogniser on synthetic rows and export it to ONNX.

    pip install -e .[train]
    python -m aeromap.digits.train --steps S --schedule C  # the shipped weights: S, C in rows.json
    python -m aeromap.digits.train --samples 20000 --minutes 3 --out /tmp/rows.onnx

Data: :func:`aeromap.digits.rows.render_row` only (no real photo is seen). The run is
reproducible from ``--seed``: the rows are rendered from it, then torch is seeded with it.
The network: five 3 × 3 convolution blocks (batch norm, ReLU) pooling the 32-pixel-high input
to one row of columns, 4 input pixels each, then two 1 × 3 convolutions along the row for
context and a 1 × 1 layer to the 12 classes (the CTC blank, 0–9, '.'), trained with CTC loss.
Its confidence is calibrated on held-out synthetic rows by a temperature, baked into the export.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from aeromap.digits.recognise import CHARS, INPUT_HEIGHT, INPUT_WIDTH, MODEL, STRIDE, best_path, fit_input, normalise
from aeromap.digits.rows import render_row

try:
    import torch
    from torch import nn
except ImportError as exc:                                   # pragma: no cover
    raise SystemExit("training needs torch: pip install -e .[train]") from exc


def _render(seed: int, count: int) -> tuple[np.ndarray, np.ndarray, list[str]]:
    rng = np.random.default_rng(seed)
    images = np.empty((count, INPUT_HEIGHT, INPUT_WIDTH, 3), np.uint8)
    widths, texts = np.empty(count, np.int32), []
    for i in range(count):
        row = render_row(rng)
        images[i], widths[i] = fit_input(row.image)
        texts.append(row.text)
    return images, widths, texts


def render_set(seed: int, count: int, workers: int = 2, chunk: int = 2000) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``count`` rows fitted to the input: ((N, H, W, 3) uint8, (N,) used widths, texts)."""
    seeds = [(seed, i) for i in range(-(-count // chunk))]
    sizes = [min(chunk, count - i * chunk) for i in range(len(seeds))]
    with ProcessPoolExecutor(workers) as pool:
        parts = list(pool.map(_render, [int(np.random.SeedSequence(s).generate_state(1)[0]) for s in seeds], sizes))
    return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
            [t for p in parts for t in p[2]])


def _block(i: int, o: int) -> list[nn.Module]:
    return [nn.Conv2d(i, o, 3, padding=1, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True)]


class RowNet(nn.Module):
    """(N, 3, 32, W) normalised image → (N, classes, 1, W / 4) logits."""

    def __init__(self, width: int = 1) -> None:
        super().__init__()
        c = [16 * width, 32 * width, 64 * width, 96 * width]
        self.body = nn.Sequential(
            *_block(3, c[0]), nn.MaxPool2d(2),
            *_block(c[0], c[1]), nn.MaxPool2d(2),
            *_block(c[1], c[2]), *_block(c[2], c[2]), nn.MaxPool2d((2, 1)),
            *_block(c[2], c[3]), nn.MaxPool2d((2, 1)),
            nn.Conv2d(c[3], c[3], (2, 1), bias=False), nn.BatchNorm2d(c[3]), nn.ReLU(inplace=True),
            nn.Conv2d(c[3], c[3], (1, 3), padding=(0, 1), bias=False), nn.BatchNorm2d(c[3]), nn.ReLU(inplace=True),
            nn.Conv2d(c[3], c[3], (1, 3), padding=(0, 2), dilation=(1, 2), bias=False), nn.BatchNorm2d(c[3]),
            nn.ReLU(inplace=True),
            nn.Conv2d(c[3], len(CHARS) + 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class Calibrated(nn.Module):
    """The exported graph: log probabilities at temperature ``t``."""

    def __init__(self, net: RowNet, t: float) -> None:
        super().__init__()
        self.net, self.t = net, t

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.log_softmax(self.net(x) / self.t, dim=1)


def _targets(texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
    codes = [[CHARS.index(c) + 1 for c in t] for t in texts]
    return torch.tensor([k for c in codes for k in c], dtype=torch.long), torch.tensor([len(c) for c in codes])


def _logits(net: nn.Module, images: np.ndarray, batch: int = 512) -> np.ndarray:
    net.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(images), batch):
            out.append(net(torch.from_numpy(normalise(images[i:i + batch])))[:, :, 0].numpy())
    return np.concatenate(out)                                     # (N, classes, T)


def _log_softmax(z: np.ndarray) -> np.ndarray:
    """Log softmax of (T, classes) over the classes."""
    z = z - z.max(axis=1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=1, keepdims=True))


def calibrate(logits: np.ndarray, widths: np.ndarray, texts: list[str]) -> tuple[float, float]:
    """Temperature minimising the Brier score of the reading's confidence against its rightness,
    and the accuracy at that temperature (the decoded text does not depend on it)."""
    best = (np.inf, 1.0)
    right = None
    for t in np.arange(0.2, 4.01, 0.1):
        readings = [best_path(_log_softmax(z.T / t), w) for z, w in zip(logits, widths)]
        right = np.array([r.text == s for r, s in zip(readings, texts)])
        brier = np.mean((np.array([r.confidence for r in readings]) - right) ** 2)
        best = min(best, (brier, float(t)))
    return best[1], float(right.mean())


def train(samples: int, seed: int, out: Path, minutes: float | None = None, steps: int | None = None,
          schedule: int | None = None, width: int = 1, batch: int = 64, checkpoint: Path | None = None) -> dict:
    """Render, train, calibrate and export; returns what went into ``rows.json``.

    Training runs ``steps`` batches (or as many as ``minutes`` allow), the learning rate warming
    up over 200 batches and then falling along a cosine over ``schedule`` batches (by default
    ``steps``, or what ``minutes`` are expected to hold at the speed of the first 50 batches).
    Given the ``steps`` and ``schedule`` of a run, a run with the same seed repeats it.
    """
    start = time.perf_counter()
    images, widths, texts = render_set(seed, samples)
    val_images, val_widths, val_texts = render_set(seed + 1_000_003, max(1000, samples // 40))
    rendered = time.perf_counter() - start
    print(f"rendered {samples} + {len(val_texts)} rows in {rendered:.0f} s", flush=True)
    torch.manual_seed(seed)
    torch.set_num_threads(2)
    net = RowNet(width)
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-4)
    ctc = nn.CTCLoss(blank=0, zero_infinity=True)
    order = np.random.default_rng(seed)
    schedule = schedule or steps
    step, t0 = 0, time.perf_counter()

    def more() -> bool:
        return step < steps if steps else time.perf_counter() - t0 < minutes * 60

    while more():
        net.train()
        for idx in np.array_split(order.permutation(samples), samples // batch):
            if not more():
                break
            if schedule is None and step == 50:                   # the speed, for the schedule
                schedule = int(50 * minutes * 60 / (time.perf_counter() - t0))
            frac = min(step / schedule, 1.0) if schedule else 0.0
            for group in opt.param_groups:
                group["lr"] = 2e-3 * min(1.0, (step + 1) / 200) * 0.5 * (1 + np.cos(np.pi * frac))
            x = torch.from_numpy(normalise(images[idx]))
            log_probs = torch.log_softmax(net(x)[:, :, 0], dim=1).permute(2, 0, 1)    # (T, N, C)
            target, lengths = _targets([texts[i] for i in idx])
            t_len = torch.full((len(idx),), log_probs.shape[0], dtype=torch.long)
            loss = ctc(log_probs, target, t_len, lengths)
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            if step % 200 == 0:
                print(f"step {step}  loss {loss.item():.3f}  {(time.perf_counter() - t0) / 60:.1f} min", flush=True)
    trained = time.perf_counter() - t0
    temperature, accuracy = calibrate(_logits(net, val_images), val_widths, val_texts)
    print(f"held-out synthetic rows: {accuracy:.1%} exact; temperature {temperature:.1f}", flush=True)
    export(Calibrated(net.eval(), temperature), out)
    if checkpoint:
        torch.save(net.state_dict(), checkpoint)
    info = {"seed": seed, "samples": samples, "validation_samples": len(val_texts), "steps": step,
            "schedule": schedule, "batch": batch, "render_seconds": round(rendered), "train_seconds": round(trained),
            "temperature": round(temperature, 2), "validation_exact": round(accuracy, 4), "torch": torch.__version__,
            "parameters": sum(p.numel() for p in net.parameters())}
    out.with_suffix(".json").write_text(json.dumps(info, indent=1) + "\n")
    return info


def export(model: nn.Module, out: Path) -> None:
    """ONNX for ``cv2.dnn``: batch and width free, height INPUT_HEIGHT."""
    out.parent.mkdir(parents=True, exist_ok=True)
    x = torch.zeros(1, 3, INPUT_HEIGHT, INPUT_WIDTH)
    torch.onnx.export(model, (x,), str(out), dynamo=False, input_names=["image"], output_names=["log_probs"],
                      opset_version=13, dynamic_axes={"image": {0: "n"}, "log_probs": {0: "n"}})
    assert INPUT_WIDTH % STRIDE == 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=120_000)
    parser.add_argument("--steps", type=int, help="batches to train (the shipped weights: see rows.json)")
    parser.add_argument("--schedule", type=int, help="batches the learning rate's cosine spans (default: --steps)")
    parser.add_argument("--minutes", type=float, default=22.0, help="without --steps: train this long")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width", type=int, default=1, help="channel multiplier")
    parser.add_argument("--out", type=Path, default=MODEL)
    parser.add_argument("--checkpoint", type=Path, help="also save the torch weights here")
    args = parser.parse_args()
    info = train(args.samples, args.seed, args.out, args.minutes, args.steps, args.schedule, args.width,
                 checkpoint=args.checkpoint)
    print(json.dumps(info, indent=1))


if __name__ == "__main__":
    main()
