"""The project folder: the one place that knows where each artefact lives, stage reports, resume.

A stage that finishes records its report in ``stages/NAME.json`` after its artefacts are written,
with the inputs it was made from (options, and the size and time of the files it read: see
:func:`file_signature`). A resumed project reads those back; a stage is reused only if it finished
and its inputs are the same, so a changed option or file re-runs the stages it affects.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import psutil

from aeromap.execute import trim_heap
from aeromap.files import atomic_path, make_folder, remove_stale_temporaries

log = logging.getLogger(__name__)


def _rss_mb() -> float:
    """Resident memory in MB of this process and its worker processes (the local pool's)."""
    me = psutil.Process()
    total = 0
    for process in [me, *me.children(recursive=True)]:
        try:
            total += process.memory_info().rss
        except psutil.Error:        # a worker that just ended
            pass
    return total / 1e6


def file_signature(path: str | os.PathLike | None) -> dict | None:
    """What a stage records of an input file: its absolute path, size and modification time."""
    if path is None:
        return None
    info = Path(path).stat()
    return {"path": str(Path(path).resolve()), "bytes": info.st_size, "mtime_ns": info.st_mtime_ns}


def digest(inputs: dict) -> str:
    """A short fingerprint of a stage's inputs, for the stages that follow it to record."""
    return hashlib.sha256(_canonical(inputs).encode()).hexdigest()[:16]


def _canonical(inputs: dict) -> str:
    return json.dumps(inputs, sort_keys=True, default=str)


class _PeakSampler(threading.Thread):
    """Samples resident memory every ``interval`` seconds while a stage runs."""

    def __init__(self, interval: float = 0.05):
        super().__init__(daemon=True)
        self.interval = interval
        self.peak = _rss_mb()
        self._stop_event = threading.Event()

    def run(self) -> None:
        while not self._stop_event.wait(self.interval):
            self.peak = max(self.peak, _rss_mb())

    def stop(self) -> float:
        self._stop_event.set()
        self.join()
        return max(self.peak, _rss_mb())


class Project:
    """An output folder of ``aeromap map``: artefact paths, stage reports, the final report."""

    def __init__(self, root: str | os.PathLike, resume: bool = False):
        self.root = Path(root)
        make_folder(self.root)
        if removed := remove_stale_temporaries(self.root, self.stage_dir, self.sfm_dir):
            log.info("removed %d half-written files of an earlier run that was stopped", removed)
        self.stages: dict[str, dict] = {}
        self.current: str | None = None     # the stage running now
        if resume:
            for path in sorted(self.stage_dir.glob("*.json")):
                self.stages[path.stem] = {**json.loads(path.read_text()), "resumed": True}
        else:
            shutil.rmtree(self.stage_dir, ignore_errors=True)
            shutil.rmtree(self.sfm_dir, ignore_errors=True)

    orthophoto = property(lambda self: self.root / "orthophoto.tif")
    dtm = property(lambda self: self.root / "dtm.tif")
    dsm = property(lambda self: self.root / "dsm.tif")
    unseen = property(lambda self: self.root / "unseen.geojson")
    cameras = property(lambda self: self.root / "cameras.json")
    report_path = property(lambda self: self.root / "report.json")
    sfm_dir = property(lambda self: self.root / "sfm")
    points = property(lambda self: self.root / "sfm" / "points.npy")
    stage_dir = property(lambda self: self.root / "stages")

    def finished(self, name: str, inputs: dict) -> bool:
        """Whether stage ``name`` finished, from the same ``inputs``, in the run being resumed."""
        earlier = self.stages.get(name, {})
        if not earlier.get("resumed"):
            return False
        before = earlier.get("inputs", {})
        now = json.loads(_canonical(inputs))
        if before == now:
            return True
        changed = sorted(k for k in before.keys() | now.keys() if before.get(k) != now.get(k))
        log.warning("--resume: stage %s runs again, its inputs changed (%s)", name,
                    ", ".join("earlier stages" if k == "after" else k for k in changed))
        return False

    @contextmanager
    def stage(self, name: str, inputs: dict | None = None) -> Iterator[dict]:
        """Time a stage and sample its peak memory; the yielded dict collects its counts.
        ``inputs`` (what :meth:`finished` compares on resume) are recorded with them. The heap
        the stage freed goes back to the system when it ends (:func:`~aeromap.execute.trim_heap`):
        the DTM fitted to 1.3 M points left 0.4 GB with the process, and the next stage's
        workers need it."""
        info: dict = {} if inputs is None else {"inputs": json.loads(_canonical(inputs))}
        sampler = _PeakSampler()
        sampler.start()
        start = time.perf_counter()
        log.info("stage %s: started", name)
        self.current = name
        try:
            yield info
            self.current = None
        finally:
            info["seconds"] = round(time.perf_counter() - start, 3)
            info["peak_mb"] = round(sampler.stop(), 1)
            trim_heap()
            self.stages[name] = info
            log.info("stage %s: %.1f s, peak %.0f MB", name, info["seconds"], info["peak_mb"])
        self.write_json(self.stage_dir / f"{name}.json", info)

    def write_json(self, path: Path, data: dict) -> None:
        """Write ``data`` as JSON atomically."""
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(data, indent=1, default=str))

    def write_report(self, report: dict) -> dict:
        """Write ``report.json`` with the stage reports added; returns what was written."""
        report = {**report, "stages": self.stages}
        self.write_json(self.report_path, report)
        return report
