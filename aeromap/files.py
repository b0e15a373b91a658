"""Files written whole or not at all: a hidden temporary name beside the target, renamed into place
once complete, so a stop or a full disk never leaves a half-written artefact under its real name."""

from __future__ import annotations

import errno
import os
import re
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import psutil

from aeromap.errors import AeromapError, OutputError

#: Free space below which a failed write is put down to a full disk, whatever the library said.
NEARLY_FULL_BYTES = 16 * 2**20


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
    ``path`` only if the block succeeds, remove it otherwise. A write that fails on a full disk
    raises :class:`OutputError` naming ``path`` and "no space left"."""
    path = Path(path)
    make_folder(path.parent)
    tmp = temporary_path(path, keep_suffix)
    try:
        with full_disk_named(path):
            yield tmp
            os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextmanager
def full_disk_named(path: str | os.PathLike) -> Iterator[None]:
    """Turn a failure of the block on a full disk (:func:`disk_full`) or for want of permission
    into an :class:`OutputError` naming ``path`` and the cause; other errors pass unchanged."""
    folder = Path(path).parent
    try:
        yield
    except AeromapError:
        raise
    except Exception as exc:
        if disk_full(exc, folder):
            free = shutil.disk_usage(folder).free
            raise OutputError(f"{path}: no space left on the device ({free / 2**20:.1f} MB free)") from exc
        if isinstance(exc, PermissionError) or "permission denied" in str(exc).lower():
            raise OutputError(f"{path}: cannot be written here (permission denied)") from exc
        raise


def remove_stale_temporaries(*folders: str | os.PathLike) -> int:
    """Delete the :func:`temporary_path` files in ``folders`` (not below) left by processes that
    are gone (killed mid-write); returns how many."""
    removed = 0
    for path in (p for folder in folders for p in Path(folder).glob(".*")):
        match = _TEMPORARY.search(path.name)
        if match and path.is_file() and not psutil.pid_exists(int(match["kept"] or match["part"])):
            path.unlink(missing_ok=True)
            removed += 1
    return removed


#: The names :func:`temporary_path` gives, with the writing process's id.
_TEMPORARY = re.compile(r"\.(?:tmp-(?P<kept>\d+)-[0-9a-f]{8}(?:\.\w+)?|(?P<part>\d+)-[0-9a-f]{8}\.part)$")


def make_folder(folder: str | os.PathLike) -> None:
    """Make ``folder`` and its parents; :class:`OutputError` if a file is in the way."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as exc:
        in_the_way = next((p for p in [folder, *folder.parents] if p.exists() and not p.is_dir()), folder)
        raise OutputError(f"{in_the_way}: is a file, not a folder: give another output folder") from exc


def disk_full(exc: BaseException, folder: Path) -> bool:
    """Whether ``exc`` (or an exception it came from) is a full disk: ENOSPC, GDAL's or libtiff's
    "No space left", or an I/O error with almost nothing free in ``folder``."""
    chain, seen = [], set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        chain.append(exc)
        exc = exc.__cause__ or exc.__context__
    if any(getattr(e, "errno", None) == errno.ENOSPC or "no space left" in str(e).lower()
           or "disk is full" in str(e).lower() for e in chain):        # SQLite's words (the COLMAP database)
        return True
    if not any(isinstance(e, OSError) or type(e).__module__.startswith("rasterio") for e in chain):
        return False
    try:
        return shutil.disk_usage(folder).free < NEARLY_FULL_BYTES
    except OSError:
        return False


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8", newline="")
