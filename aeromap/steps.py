"""Seconds per step inside a stage, for its report: where the time goes."""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager


class StepTimes:
    """Wall seconds summed by step name (``with steps("matching"): ...``). Steps timed in worker
    processes come back as plain dicts and are added with :meth:`add`."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start

    def add(self, seconds: Mapping[str, float]) -> None:
        """Add another set of step seconds (e.g. one window's, from a worker)."""
        for name, value in seconds.items():
            self.seconds[name] = self.seconds.get(name, 0.0) + value

    def report(self) -> dict[str, float]:
        """The seconds by step, rounded to 10 ms."""
        return {name: round(value, 2) for name, value in self.seconds.items()}
