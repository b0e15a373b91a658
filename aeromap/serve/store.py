"""The job store: one SQLite database (write-ahead log, so readers never wait for the runner)
holding every task's name, options, status and timings; each task's files live in its folder."""

from __future__ import annotations

import enum
import json
import re
import shutil
import sqlite3
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from aeromap.files import make_folder

UUID_PATTERN = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$")


class Status(enum.IntEnum):
    """NodeODM's status codes."""

    QUEUED = 10
    RUNNING = 20
    FAILED = 30
    COMPLETED = 40
    CANCELED = 50


FINISHED = (Status.FAILED, Status.COMPLETED, Status.CANCELED)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS tasks (
    uuid TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    kind TEXT NOT NULL DEFAULT 'map',       -- 'map' or 'change'
    date_created INTEGER NOT NULL,          -- ms since the epoch
    options TEXT NOT NULL,                  -- JSON list of {"name", "value"}
    status INTEGER NOT NULL,
    committed INTEGER NOT NULL DEFAULT 0,   -- uploads finished: the task may run
    resume INTEGER NOT NULL DEFAULT 0,      -- run with --resume (a restart, or the server restarted)
    error TEXT,
    images INTEGER NOT NULL DEFAULT 0,
    started REAL,                           -- s since the epoch, of the current run
    processing_ms INTEGER NOT NULL DEFAULT 0,
    finished REAL,
    pid INTEGER,                            -- the task's process group while it runs
    output_offset INTEGER NOT NULL DEFAULT 0  -- bytes of task_output.txt before the current run
)"""


@dataclass
class Task:
    """One row of the store."""

    uuid: str
    name: str
    kind: str
    date_created: int
    options: list[dict]
    status: Status
    committed: bool
    resume: bool
    error: str | None
    images: int
    started: float | None
    processing_ms: int
    finished: float | None
    pid: int | None
    output_offset: int
    folder: Path = field(default=Path("."), repr=False)

    def processing_time(self) -> int:
        """Milliseconds spent processing: so far while running, in total once finished."""
        if self.status is Status.RUNNING and self.started:
            return self.processing_ms + int((time.time() - self.started) * 1000)
        return self.processing_ms


class Store:
    """Tasks in ``DATA/tasks.sqlite``, their folders in ``DATA/tasks/<uuid>/``. Safe to use from
    the server's threads (one connection per thread)."""

    def __init__(self, data: str | Path):
        self.data = Path(data)
        make_folder(self.data / "tasks")
        self.path = self.data / "tasks.sqlite"
        self._local = threading.local()
        with self._db() as db:
            db.execute("PRAGMA journal_mode=WAL")
            db.execute(_SCHEMA)

    def _db(self) -> sqlite3.Connection:
        if not hasattr(self._local, "db"):
            self._local.db = sqlite3.connect(self.path, timeout=30, isolation_level=None)
            self._local.db.row_factory = sqlite3.Row
        return self._local.db

    def folder(self, uuid: str) -> Path:
        """The task's folder (``uuid`` must match :data:`UUID_PATTERN`)."""
        if not UUID_PATTERN.match(uuid):
            raise ValueError(f"invalid uuid: {uuid!r}")
        return self.data / "tasks" / uuid

    def create(self, uuid: str, name: str, options: list[dict], date_created: int, kind: str = "map") -> Task:
        """A new task, QUEUED and not yet committed. A task of that uuid still uploading is replaced:
        ClusterODM retries the whole init, upload, commit with the same uuid, and the retry starts over."""
        leftover = self.get(uuid)
        if leftover is not None and not leftover.committed:
            self.delete(uuid)
        self.folder(uuid).mkdir(parents=True)
        self._db().execute("INSERT INTO tasks (uuid, name, kind, date_created, options, status) VALUES (?,?,?,?,?,?)",
                           (uuid, name, kind, date_created, json.dumps(options), Status.QUEUED))
        return self.get(uuid)

    def get(self, uuid: str) -> Task | None:
        if not UUID_PATTERN.match(uuid):
            return None
        row = self._db().execute("SELECT * FROM tasks WHERE uuid = ?", (uuid,)).fetchone()
        return self._task(row) if row else None

    def _task(self, row: sqlite3.Row) -> Task:
        values = dict(row)
        values.update(options=json.loads(values["options"]), status=Status(values["status"]),
                      committed=bool(values["committed"]), resume=bool(values["resume"]))
        return Task(**values, folder=self.folder(values["uuid"]))

    def all(self, where: str = "1", *args) -> list[Task]:
        rows = self._db().execute(f"SELECT * FROM tasks WHERE {where} ORDER BY date_created, rowid", args)
        return [self._task(r) for r in rows.fetchall()]

    def update(self, uuid: str, **values) -> None:
        values = {k: (json.dumps(v) if k == "options" else v) for k, v in values.items()}
        columns = ", ".join(f"{k} = ?" for k in values)
        self._db().execute(f"UPDATE tasks SET {columns} WHERE uuid = ?", (*values.values(), uuid))

    def delete(self, uuid: str) -> None:
        self._db().execute("DELETE FROM tasks WHERE uuid = ?", (uuid,))
        shutil.rmtree(self.folder(uuid), ignore_errors=True)

    def queue_length(self) -> int:
        return self._db().execute("SELECT COUNT(*) FROM tasks WHERE status IN (?, ?)",
                                  (Status.QUEUED, Status.RUNNING)).fetchone()[0]
