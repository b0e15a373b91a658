"""How long a run still takes: each stage's ETA from its own rate, the run's from the stages' shares.

A run is a sequence of stages (``photos``, ``features``, … ``ortho``), each reporting
``(stage, done, total)``. A stage's ETA is its own: the time it has taken per item so far, times
the items left. The run's ETA needs the stages not started yet; they are known only by their
usual *share* of a run (:data:`SHARES`, a prior: the shares vary with the photos' size and
count). The time per share point is learnt as the run goes, from the stages finished and the
projection of the one running, so a machine twice as slow gives an ETA twice as long, and a
stage that takes longer than its share says shows in the ETA as soon as it does.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

#: Each progress stage's share of a run, by kind of run (stages that report no counts are
#: passed on the way to the next one).
SHARES = {
    "full": {"photos": 2, "features": 20, "matching": 14, "mapping": 16, "adjustment": 8, "ortho": 38, "zip": 2},
    "full+dsm": {"photos": 2, "features": 14, "matching": 10, "mapping": 12, "adjustment": 6, "dsm": 25, "ortho": 29,
                 "zip": 2},
    "quick": {"photos": 6, "ortho": 90, "zip": 4},
    "true": {"photos": 2, "features": 12, "matching": 9, "mapping": 11, "adjustment": 5, "dsm": 28, "ortho": 31, "zip": 2},
    "change": {"change": 95, "zip": 5},
}

#: The share of a task's tile pyramid (the server's ``tiles`` option), against the rest's 100.
TILES_SHARE = 40


def shares_for(kind: str, tiles: bool = False, zipped: bool = True) -> dict[str, float]:
    """The stages' shares of a run of ``kind`` (a key of :data:`SHARES`), with the tile pyramid
    before the zip if asked for, without the zip if none is made (the command line's)."""
    shares = dict(SHARES[kind])
    zip_share = shares.pop("zip")
    if tiles:
        shares["tiles"] = TILES_SHARE
    if zipped:
        shares["zip"] = zip_share
    return shares


def map_kind(mode: str, write_dsm: bool) -> str:
    """The key of :data:`SHARES` for a map run in ``mode`` (``full``, ``quick``, ``true``)."""
    return "full+dsm" if write_dsm else mode


@dataclass(frozen=True)
class Estimate:
    """Where a run stands: ``percent`` of it done (by the shares), seconds left in the running
    stage and in the whole run (None until the rate is known)."""

    percent: float
    stage_eta_s: float | None
    run_eta_s: float | None


@dataclass
class RunClock:
    """Turns ``(stage, done, total)`` reports into :class:`Estimate`; ``shares`` as in :data:`SHARES`."""

    shares: dict[str, float]
    clock: object = time.monotonic            # seconds; replaceable in tests
    stage: str = ""
    began: float = 0.0
    finished: dict[str, float] = field(default_factory=dict)   # seconds of each stage done

    def update(self, stage: str, done: int, total: int) -> Estimate:
        now = self.clock()
        if stage != self.stage:
            if self.stage:
                self.finished[self.stage] = now - self.began
            self.stage, self.began = stage, now
        fraction = min(done / total, 1.0) if total else 1.0
        spent = now - self.began
        stage_eta = spent * (1 - fraction) / fraction if fraction > 0 else None
        order = list(self.shares)
        before = sum(self.shares[s] for s in order[: order.index(stage)]) if stage in self.shares else 0.0
        all_shares = sum(self.shares.values())
        percent = 100 * (before + self.shares.get(stage, 0.0) * fraction) / all_shares if all_shares else 100 * fraction
        return Estimate(round(min(percent, 100.0), 1), stage_eta,
                        self._run_eta(stage, stage_eta, spent, order))

    def _run_eta(self, stage: str, stage_eta: float | None, spent: float, order: list[str]) -> float | None:
        """Seconds left in the run: the stage's own ETA, plus the stages after it at the time per
        share point of the stages timed so far (the running one by its projected length)."""
        if stage not in self.shares:
            return stage_eta
        timed = {s: t for s, t in self.finished.items() if self.shares.get(s, 0) > 0}
        if stage_eta is not None and self.shares[stage] > 0:
            timed[stage] = spent + stage_eta
        if not timed:
            return stage_eta
        per_point = sum(timed.values()) / sum(self.shares[s] for s in timed)
        here = stage_eta if stage_eta is not None else per_point * self.shares[stage]
        return here + per_point * sum(self.shares[s] for s in order[order.index(stage) + 1:])
