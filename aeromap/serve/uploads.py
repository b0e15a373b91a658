"""Multipart uploads streamed straight into a task's folder: each file under a checked base name,
written beside its place and renamed when whole, and the upload stopped as soon as it passes
the size limits (nothing is spooled to a temporary folder first, so a huge upload cannot fill
the disk before it is refused)."""

from __future__ import annotations

import os
import shutil
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path

from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import Request

from aeromap.files import temporary_path

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".tif", ".tiff", ".png", ".dng")
#: Beside the photos: ground control (ODM's gcp_list.txt, any .txt) and positions (geo.txt).
SIDE_SUFFIXES = (".txt",)
MAX_NAME_BYTES = 255
MAX_FIELD_BYTES = 1 << 20


class UploadError(ValueError):
    """An upload refused; ``retry`` False when sending it again cannot help (NodeODM's noRetry)."""

    def __init__(self, message: str, retry: bool = False):
        super().__init__(message)
        self.retry = retry


@dataclass(frozen=True)
class Limits:
    """What one upload may bring (bytes)."""

    max_file: int = 1 << 30
    max_task: int = 200 << 30
    keep_free: int = 1 << 30          # the disk space an upload must leave


def safe_name(filename: str) -> str:
    """The base name of an uploaded file, checked: no folder part (``../x.jpg`` → ``x.jpg``,
    ``C:\\x.jpg`` → ``x.jpg``), not hidden, no control characters, at most 255 bytes, and a
    photo or a ``.txt`` beside them. :class:`UploadError` otherwise."""
    base = unicodedata.normalize("NFC", filename.replace("\\", "/").rsplit("/", 1)[-1]).strip()
    shown = (base[:60] + "…") if len(base) > 60 else base
    if not base or base.startswith(".") or any(unicodedata.category(c)[0] == "C" for c in base):
        raise UploadError(f"{shown!r}: not an acceptable file name", retry=False)
    if len(base.encode()) > MAX_NAME_BYTES:
        raise UploadError(f"{shown!r}: the file name is longer than {MAX_NAME_BYTES} bytes", retry=False)
    if not base.lower().endswith(PHOTO_SUFFIXES + SIDE_SUFFIXES):
        raise UploadError(f"{shown}: not a photo ({', '.join(PHOTO_SUFFIXES)}) nor a .txt beside them "
                          "(gcp_list.txt, geo.txt)", retry=False)
    return base


def folder_for(name: str, task_folder: Path) -> Path:
    """Where an upload of ``name`` goes: photos into ``images/``, text files into ``gcp/``."""
    return task_folder / ("gcp" if name.lower().endswith(SIDE_SUFFIXES) else "images")


def used_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


@dataclass
class _Part:
    headers: dict[bytes, bytes] = field(default_factory=dict)
    name: str = ""
    filename: str | None = None
    value: bytearray = field(default_factory=bytearray)
    path: Path | None = None
    tmp: Path | None = None
    handle: object = None
    size: int = 0


class Receiver:
    """Parses one multipart request body into form fields (in memory, 1 MB at most each) and
    files (into ``task_folder``, see :func:`folder_for`)."""

    def __init__(self, task_folder: Path, limits: Limits):
        self.task_folder, self.limits = task_folder, limits
        self.fields: dict[str, str] = {}
        self.files: list[str] = []
        self.budget = limits.max_task - used_bytes(task_folder)
        self._part = _Part()
        self._header = [b"", b""]
        self._error: UploadError | None = None

    async def receive(self, request: Request) -> None:
        content_type, params = parse_options_header(request.headers.get("content-type", ""))
        if content_type != b"multipart/form-data" or b"boundary" not in params:
            raise UploadError("expected a multipart/form-data body")
        length = int(request.headers.get("content-length") or 0)
        if length > self.budget:
            raise UploadError(f"the upload ({length / 2**20:.0f} MB) is larger than the task may hold "
                              f"({max(self.budget, 0) / 2**20:.0f} MB more)", retry=False)
        self._check_disk(length)
        parser = MultipartParser(params[b"boundary"], {
            "on_part_begin": self._begin, "on_header_field": self._hfield, "on_header_value": self._hvalue,
            "on_header_end": self._hend, "on_headers_finished": self._headers_done, "on_part_data": self._data,
            "on_part_end": self._end}, max_header_size=MAX_FIELD_BYTES)   # a long name gets its own message
        try:
            async for chunk in request.stream():
                parser.write(chunk)
                if self._error:
                    raise self._error
            parser.finalize()
        except UploadError:
            self._abort()
            raise
        except Exception as exc:
            self._abort()
            raise UploadError(f"the upload is not valid multipart data ({exc})") from None
        if self._error:
            raise self._error

    def _check_disk(self, length: int) -> None:
        free = shutil.disk_usage(self.task_folder).free
        if free - length < self.limits.keep_free:
            raise UploadError(f"the server's disk is nearly full ({free / 2**20:.0f} MB free)", retry=False)

    # the parser's callbacks: (data, start, end) slices of the chunk
    def _begin(self) -> None:
        self._part = _Part()

    def _hfield(self, data: bytes, start: int, end: int) -> None:
        self._header[0] += data[start:end]

    def _hvalue(self, data: bytes, start: int, end: int) -> None:
        self._header[1] += data[start:end]

    def _hend(self) -> None:
        self._part.headers[self._header[0].lower()] = self._header[1]
        self._header = [b"", b""]

    def _headers_done(self) -> None:
        part = self._part
        _, params = parse_options_header(part.headers.get(b"content-disposition", b""))
        part.name = params.get(b"name", b"").decode("utf-8", "replace")
        if b"filename" in params:
            part.filename = params[b"filename"].decode("utf-8", "replace")
            try:
                base = safe_name(part.filename)
            except UploadError as exc:
                self._error = exc
                return
            part.path = folder_for(base, self.task_folder) / base
            part.path.parent.mkdir(exist_ok=True)
            part.tmp = temporary_path(part.path, keep_suffix=False)
            part.handle = open(part.tmp, "wb")  # noqa: SIM115 (closed in _end or _abort)

    def _data(self, data: bytes, start: int, end: int) -> None:
        part, size = self._part, end - start
        if self._error:
            return
        if part.handle is None:
            if len(part.value) + size > MAX_FIELD_BYTES:
                self._error = UploadError(f"the form field {part.name!r} is larger than 1 MB", retry=False)
            part.value += data[start:end]
            return
        part.size += size
        self.budget -= size
        if part.size > self.limits.max_file:
            self._error = UploadError(f"{part.path.name}: larger than {self.limits.max_file / 2**20:.0f} MB, the "
                                      "most one file may be", retry=False)
        elif self.budget < 0:
            self._error = UploadError(f"{part.path.name}: the task would hold more than "
                                      f"{self.limits.max_task / 2**30:.1f} GB", retry=False)
        else:
            part.handle.write(data[start:end])

    def _end(self) -> None:
        part = self._part
        if self._error:
            return
        if part.handle is None:
            self.fields[part.name] = part.value.decode("utf-8", "replace")
            return
        part.handle.close()
        if part.size == 0:
            part.tmp.unlink()
            self._error = UploadError(f"{part.path.name}: the file is empty", retry=False)
            return
        os.replace(part.tmp, part.path)
        self.files.append(part.path.name)

    def _abort(self) -> None:
        part = self._part
        if part.handle is not None:
            part.handle.close()
            part.tmp.unlink(missing_ok=True)
