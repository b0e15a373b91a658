"""Files written whole or not at all: a hidden temporary name beside the target, renamed into place
once complete, so a stop or a full disk never leaves a half-written artefact under its real name."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def temporary_path(path: str | os.PathLike, keep_suffix: bool = True) -> Path:
    """A hidden name beside ``path``, unique to this call. It keeps ``path``'s suffix (GDAL and
    OpenCV choose the format by it), or with ``keep_suffix=False`` ends in ``.part`` (so that a
    scan for photos never takes a half-copied one)."""
    path = Path(path)
    token = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    name = f".{path.stem}.tmp-{token}{path.suffix}" if keep_suffix else f".{path.name}.{token}.part"
    return path.with_name(name)


@contextmanager
def atomic_path(path: str | os.PathLike, keep_suffix: bool = True) -> Iterator[Path]:
    """Yield a :func:`temporary_path` beside ``path`` (its folder made if missing); rename it to
    ``path`` only if the block succeeds, remove it otherwise."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path, keep_suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8", newline="")
