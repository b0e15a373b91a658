"""What runs in a task's own process: ``python -m aeromap.serve.job TASK_FOLDER``.

It reads ``job.json`` (written by the runner), maps ``images/`` into ``map/`` with
:func:`~aeromap.pipeline.run_map` (or detects changes between two finished tasks), tiles the
result into ``web/`` with its viewer, and writes ``all.zip``. Its stdout and stderr are the
task's console output; ``progress.json`` holds the stage being run, its counts and the task's
percentage. Exit status 0 when the results are complete, 1 with an ``Error: …`` line otherwise.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from aeromap.errors import AeromapError
from aeromap.eta import SHARES, RunClock, map_kind, shares_for
from aeromap.files import atomic_path

log = logging.getLogger("aeromap.serve.job")

@dataclass
class ProgressFile:
    """A ``(stage, done, total)`` callback that keeps ``progress.json`` up to date (at most twice a
    second: the stage, its counts, the task's percentage and the ETAs of :class:`RunClock`) and
    prints a line as each stage starts, every tenth of it, and as it ends."""

    path: Path
    shares: dict[str, float]
    written: float = 0.0
    tenth: int = -1
    state: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.clock = RunClock(self.shares)

    def __call__(self, stage: str, done: int, total: int) -> None:
        if stage != self.clock.stage:
            self.tenth = -1
        estimate = self.clock.update(stage, done, total)
        now = time.time()
        self.state = {"stage": stage, "done": done, "total": total, "percent": estimate.percent,
                      "stage_eta_s": _round(estimate.stage_eta_s), "eta_s": _round(estimate.run_eta_s), "time": now}
        fraction = done / total if total else 1.0
        tenth = int(10 * fraction)
        if tenth != self.tenth:
            self.tenth = tenth
            eta = f", about {estimate.run_eta_s:.0f} s left" if estimate.run_eta_s is not None else ""
            print(f"[{stage}] {done}/{total}{eta}", flush=True)
        if now - self.written > 0.5 or fraction >= 1:
            self.written = now
            self.write()

    def write(self) -> None:
        with atomic_path(self.path) as tmp:
            tmp.write_text(json.dumps(self.state))


def _round(seconds: float | None) -> float | None:
    return None if seconds is None else round(seconds, 1)


def run_map_task(folder: Path, job: dict) -> None:
    from aeromap.pipeline import Mode, run_map
    from aeromap.serve.options import map_config, option_values
    from aeromap.serve.results import write_all_zip
    from aeromap.serve.viewer import write_task_viewer
    from aeromap.web.tiles import render_layer

    config = map_config(job["options"], job.get("scheduler"), job.get("resume", False))
    values = option_values(job["options"])
    progress = ProgressFile(folder / "progress.json",
                            shares_for(map_kind(config.mode.value, config.write_dsm), bool(values.get("tiles"))))
    config = with_side_files(config, folder / "gcp")
    project = folder / "map"
    report = run_map(folder / "images", project, config, progress)
    print(f"orthophoto: {report['size_px'][1]} x {report['size_px'][0]} px at {report['resolution_m']:.3f} m, "
          f"{report['crs']}; {report['photos_used']} of {report['photos_total']} photos used", flush=True)
    write_task_viewer(folder / "web", project / "orthophoto.tif", job.get("name", "aeromap"), dtm=project / "dtm.tif")
    if values.get("tiles"):
        render_layer(project / "orthophoto.tif", folder / "web" / "ortho", workers=config.workers,
                     progress=lambda i, n: progress("tiles", i, n))
    progress("zip", 0, 1)
    write_all_zip(folder, dtm=bool(values.get("dtm")), dsm=bool(values.get("dsm")) or config.mode is Mode.TRUE,
                  tiles=bool(values.get("tiles")))
    progress("zip", 1, 1)


def with_side_files(config, side: Path):
    """``config`` with the text files uploaded beside the photos, as ODM takes them: ``geo.txt``
    the photos' positions, any other ``.txt`` the ground control (full and true mode)."""
    from dataclasses import replace

    from aeromap.pipeline import Mode

    texts = sorted(side.glob("*.txt")) if side.is_dir() else []
    geo = next((p for p in texts if p.name.lower() == "geo.txt"), None)
    gcp = next((p for p in texts if p.name.lower() != "geo.txt"), None)
    if gcp is not None and config.mode is Mode.QUICK:
        print(f"{gcp.name}: ground control needs full mode (without fast-orthophoto): not used", flush=True)
        gcp = None
    for path, what in ((gcp, "ground control"), (geo, "photo positions")):
        if path is not None:
            print(f"{path.name}: {what}", flush=True)
    return replace(config, gcp=gcp, geo=geo)


def run_change_task(folder: Path, job: dict) -> None:
    from aeromap.change import run_change
    from aeromap.serve.results import write_change_zip
    from aeromap.serve.viewer import write_task_viewer

    progress = ProgressFile(folder / "progress.json", SHARES["change"])
    before, after = (Path(p) for p in job["inputs"])
    report = run_change([before, after], folder / "change", progress=lambda i, n: progress("change", i, n))
    print(f"changes: {report['changes']} areas, {report['changed_area_m2']:.0f} m²", flush=True)
    write_task_viewer(folder / "web", after, job.get("name", "changes"), change=folder / "change" / "change.tif")
    progress("zip", 0, 1)
    write_change_zip(folder)
    progress("zip", 1, 1)


def _quiet_libraries() -> None:
    """COLMAP's and OpenCV's own logs off: aeromap reports their figures, a line per stage."""
    import cv2
    import pycolmap

    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    pycolmap.logging.minloglevel = pycolmap.logging.Level.ERROR.value


def main(folder: str) -> int:
    folder = Path(folder)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout, force=True)
    for noisy in ("distributed", "numba", "rasterio", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    _quiet_libraries()
    job = json.loads((folder / "job.json").read_text())
    try:
        (run_change_task if job.get("kind") == "change" else run_map_task)(folder, job)
    except AeromapError as exc:
        print(f"Error: {exc}", flush=True)
        return 1
    except Exception as exc:
        log.exception("unexpected %s", type(exc).__name__)
        print(f"Error: unexpected {type(exc).__name__}: {exc}", flush=True)
        return 1
    print("done", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
