"""The FastAPI application: NodeODM's API as WebODM, PyODM and ClusterODM use it (every reply
HTTP 200, errors as ``{"error": "..."}``), a few aeromap additions under ``/aeromap/`` and
``/task/{uuid}/web/`` for the web app, and the web app itself at ``/``."""

from __future__ import annotations

import json
import logging
import os
import re
import time
import uuid as uuidlib
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path

import psutil
from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool

from aeromap import __version__
from aeromap.serve.options import OPTIONS, OptionError, check_options
from aeromap.serve.runner import Runner
from aeromap.serve.store import FINISHED, UUID_PATTERN, Status, Store, Task
from aeromap.serve.uploads import PHOTO_SUFFIXES, Limits, Receiver, UploadError
from aeromap.serve.viewer import TileCache

log = logging.getLogger(__name__)

#: The NodeODM API version this server speaks (PyODM uses chunked uploads from 1.4.0 on).
API_VERSION = "2.2.1"
TOKEN_ERROR = "Invalid authentication token: token does not match."
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_FORM = {"multipart/form-data": {"schema": {"type": "object", "properties": {
    "name": {"type": "string"}, "options": {"type": "string"}, "dateCreated": {"type": "string"},
    "images": {"type": "array", "items": {"type": "string", "format": "binary"}}}}}}
_UUID_BODY = {"application/x-www-form-urlencoded": {"schema": {"type": "object", "required": ["uuid"], "properties": {
    "uuid": {"type": "string"}, "options": {"type": "string"}}}}}


@dataclass(frozen=True)
class ServeConfig:
    """Options of ``aeromap serve``."""

    data: Path
    token: str | None = None
    max_images: int | None = None
    parallel: int = 1
    scheduler: str | None = None
    expire_hours: float = 48.0
    limits: Limits = field(default_factory=Limits)


def error(message: str, **extra) -> JSONResponse:
    return JSONResponse({"error": message, **extra})


def create_app(config: ServeConfig) -> FastAPI:
    store = Store(config.data)
    runner = Runner(store, config.parallel, config.scheduler, config.expire_hours)
    progress_shown: dict[str, float] = {}        # NodeODM's progress never goes back within a run
    tiles = TileCache()

    @asynccontextmanager
    async def lifespan(_app):
        runner.start()
        yield
        runner.stop()

    app = FastAPI(title="aeromap processing node", version=__version__, lifespan=lifespan,
                  description="NodeODM's API (WebODM, PyODM and ClusterODM drive it unchanged) and aeromap's web app.")
    app.mount("/app", StaticFiles(directory=str(resources.files("aeromap.serve") / "static")), name="app")

    @app.middleware("http")
    async def check_token(request: Request, call_next):
        if config.token and not _open_path(request.url.path):
            given = request.query_params.get("token") or request.cookies.get("aeromap_token")
            if given != config.token:
                return error(TOKEN_ERROR)
        return await call_next(request)

    @app.exception_handler(Exception)
    async def unexpected(_request: Request, exc: Exception):      # NodeODM's catch-all: a 200 with the message
        log.exception("unexpected error")
        return error(f"{type(exc).__name__}: {exc}")

    # ------------------------------------------------------------------- the node

    @app.get("/info")
    def info() -> dict:
        memory = psutil.virtual_memory()
        return {"version": API_VERSION, "taskQueueCount": store.queue_length(), "totalMemory": memory.total,
                "availableMemory": memory.available, "cpuCores": os.cpu_count() or 1,
                "maxImages": config.max_images, "maxParallelTasks": config.parallel,
                "engine": "aeromap", "engineVersion": __version__}

    @app.get("/options")
    def options() -> list[dict]:
        return [{"name": o.name, "type": o.type, "value": o.value, "domain": o.domain, "help": o.help}
                for o in OPTIONS]

    # ------------------------------------------------------------------- new tasks

    @app.post("/task/new/init", openapi_extra={"requestBody": {"content": _FORM}})
    async def task_new_init(request: Request):
        try:
            form = await request.form(max_files=0, max_fields=20, max_part_size=1 << 20)
        except Exception as exc:
            return error(f"the form could not be read ({exc})")
        new = _new_uuid(request, store)
        if isinstance(new, JSONResponse):
            return new
        try:
            opts = _options_of(form.get("options"))
        except OptionError as exc:
            return error(str(exc))
        store.create(new, _name(form.get("name")), opts, _date(form.get("dateCreated")))
        return {"uuid": new}

    @app.post("/task/new/upload/{uuid}", openapi_extra={"requestBody": {"content": _FORM}})
    async def task_new_upload(uuid: str, request: Request):
        task = store.get(uuid)
        if task is None or task.committed:
            return error("Invalid uuid (not found)")
        receiver = Receiver(task.folder, config.limits)
        try:
            await receiver.receive(request)
        except UploadError as exc:
            return error(str(exc), **({} if exc.retry else {"noRetry": True}))
        if not receiver.files:
            return error("Need at least 1 file.", noRetry=True)
        return {"success": True}

    @app.post("/task/new/commit/{uuid}")
    def task_new_commit(uuid: str):
        task = store.get(uuid)
        if task is None or task.committed:
            return error("Invalid uuid (not found)")
        count = _count_images(task)
        if count == 0:
            store.delete(uuid)
            return error("Need at least 1 file.")
        _commit(task, count)
        return {"uuid": uuid}

    @app.post("/task/new", openapi_extra={"requestBody": {"content": _FORM}})
    async def task_new(request: Request):
        new = _new_uuid(request, store)
        if isinstance(new, JSONResponse):
            return new
        task = store.create(new, "", [], _date(None))
        receiver = Receiver(task.folder, config.limits)
        try:
            await receiver.receive(request)
            opts = _options_of(receiver.fields.get("options"))
        except (UploadError, OptionError) as exc:
            store.delete(new)
            return error(str(exc))
        count = _count_images(task)
        if count == 0:
            store.delete(new)
            return error("Need at least 1 file or a zip file url.")
        if too_many(count):
            store.delete(new)
            return error(too_many(count))
        store.update(new, name=_name(receiver.fields.get("name")), options=opts,
                     date_created=_date(receiver.fields.get("dateCreated")))
        _commit(store.get(new), count)
        return {"uuid": new}

    def too_many(count: int) -> str | None:
        if config.max_images and count > config.max_images:
            return f"{count} images uploaded, but this node can only process up to {config.max_images}."
        return None

    def _commit(task: Task, count: int) -> None:
        """The task may run (or, over ``--max-images``, has FAILED, as NodeODM answers a commit)."""
        if too_many(count):
            store.update(task.uuid, committed=1, images=count, status=int(Status.FAILED), finished=time.time(),
                         error=too_many(count))
        else:
            store.update(task.uuid, committed=1, images=count)
            runner.wake()

    # ------------------------------------------------------------------- one task

    @app.get("/task/list")
    def task_list() -> list[dict]:
        return [{"uuid": t.uuid} for t in store.all("committed = 1")]

    @app.get("/task/{uuid}/info")
    def task_info(uuid: str, request: Request):
        task = _committed(store, uuid)
        if task is None:
            return error(f"{uuid} not found")
        status = {"code": int(task.status), **({"errorMessage": task.error} if task.error else {})}
        answer = {"uuid": task.uuid, "name": task.name, "dateCreated": task.date_created,
                  "processingTime": task.processing_time() if task.started or task.processing_ms else -1,
                  "status": status, "options": task.options, "imagesCount": task.images,
                  "progress": _progress(task)}
        if "with_output" in request.query_params:
            answer["output"] = _output(task, request.query_params["with_output"])
        return answer

    def _progress(task: Task) -> float:
        if task.status in FINISHED:
            return 100
        if task.status is Status.QUEUED:
            progress_shown.pop(task.uuid, None)
            return 0
        shown = max(progress_shown.get(task.uuid, 0.0), min(99.0, _stage(task).get("percent", 0.0)))
        progress_shown[task.uuid] = shown
        return shown

    @app.get("/task/{uuid}/output")
    def task_output(uuid: str, line: str = "0"):
        task = _committed(store, uuid)
        if task is None:
            return error(f"{uuid} not found")
        return _output(task, line)

    @app.post("/task/cancel", openapi_extra={"requestBody": {"content": _UUID_BODY}})
    async def task_cancel(request: Request):
        return await _task_action(request, lambda task, _: runner.cancel(task))

    @app.post("/task/remove", openapi_extra={"requestBody": {"content": _UUID_BODY}})
    async def task_remove(request: Request):
        return await _task_action(request, lambda task, _: runner.remove(task))

    @app.post("/task/restart", openapi_extra={"requestBody": {"content": _UUID_BODY}})
    async def task_restart(request: Request):
        def restart(task: Task, body: dict):
            opts = _options_of(body["options"]) if body.get("options") else None
            if task.status not in FINISHED:
                return JSONResponse({"success": False, "error": "Task cannot be restarted"})
            runner.restart(task, opts)
            runner.wake()
            progress_shown.pop(task.uuid, None)
        return await _task_action(request, restart)

    async def _task_action(request: Request, action):
        try:
            body = await request.json() if "json" in request.headers.get("content-type", "") else \
                dict(await request.form(max_files=0, max_part_size=1 << 20))
        except Exception:
            body = {}
        if not isinstance(body, dict) or not body.get("uuid"):
            return error("uuid param missing.")
        task = _committed(store, str(body["uuid"]))
        if task is None:
            return JSONResponse({"success": False, "error": f"{body['uuid']} not found"})
        try:                                     # a cancel waits for the task's processes: not on the event loop
            answer = await run_in_threadpool(action, task, body)
        except OptionError as exc:
            return error(str(exc))
        return answer or {"success": True}

    @app.get("/task/{uuid}/download/{asset}")
    def task_download(uuid: str, asset: str):
        task = _committed(store, uuid)
        if task is None:
            return error(f"{uuid} not found")
        if asset != "all.zip":
            return error("Invalid asset")
        path = task.folder / "all.zip"
        if task.status is not Status.COMPLETED or not path.is_file():
            return error("Asset not ready")
        return FileResponse(path, media_type="application/zip", filename="all.zip")

    # ------------------------------------------------------------------- aeromap's additions

    @app.get("/task/{uuid}/stage")
    def task_stage(uuid: str):
        """The stage being run, its counts and ETA (seconds), for the web app."""
        task = _committed(store, uuid)
        if task is None:
            return error(f"{uuid} not found")
        report = task.folder / ("change" if task.kind == "change" else "map") / "report.json"
        return {"status": int(task.status), "kind": task.kind, **_stage(task),
                "has_map": (task.folder / "web" / "index.html").is_file(),
                "report": _read_json(report) if task.status is Status.COMPLETED and report.is_file() else None}

    @app.get("/task/{uuid}/web/{layer}/{z:int}/{x:int}/{y:int}.png")
    def task_tile(uuid: str, layer: str, z: int, x: int, y: int):
        """A tile of the task's map, rendered when first asked for (404 where there is no data)."""
        task = _committed(store, uuid)
        png = tiles.tile(task.folder / "web", layer, z, x, y) if task is not None else None
        return Response(png, media_type="image/png") if png else Response(status_code=404)

    @app.get("/task/{uuid}/web/{path:path}")
    def task_web(uuid: str, path: str):
        """The task's tiles and viewer (``web/``), every path resolved inside that folder."""
        task = _committed(store, uuid)
        if task is None:
            return Response(status_code=404)
        root = (task.folder / "web").resolve()
        target = (root / path).resolve()
        if not target.is_relative_to(root) or not target.is_file():
            return Response(status_code=404)
        return FileResponse(target)

    @app.post("/aeromap/change", openapi_extra={"requestBody": {"content": _UUID_BODY}})
    async def change(request: Request):
        """A change-detection task between two finished map tasks (form ``before``, ``after``)."""
        form = await request.form(max_files=0, max_part_size=1 << 20)
        pair = [_committed(store, str(form.get(key, ""))) for key in ("before", "after")]
        if any(t is None or t.kind != "map" or t.status is not Status.COMPLETED for t in pair):
            return error("before and after must be two completed map tasks")
        if pair[0].uuid == pair[1].uuid:
            return error("before and after are the same task")
        new = str(uuidlib.uuid4())
        task = store.create(new, _name(form.get("name")) if form.get("name") else
                            f"Changes {pair[0].name} → {pair[1].name}", [], _date(None), kind="change")
        inputs = [str(t.folder / "map" / "orthophoto.tif") for t in pair]
        (task.folder / "inputs.json").write_text(json.dumps(inputs))
        store.update(new, committed=1, images=0)
        return {"uuid": new}

    @app.get("/", include_in_schema=False)
    def web_app(request: Request):
        page = HTMLResponse((resources.files("aeromap.serve") / "static" / "index.html").read_text())
        if config.token and request.query_params.get("token") == config.token:
            page.set_cookie("aeromap_token", config.token, httponly=True, samesite="strict")
        return page

    return app


def _open_path(path: str) -> bool:
    """Paths served without the token: the web app's own page and files, which hold no data."""
    return path == "/" or path.startswith("/app/")


def _committed(store: Store, uuid: str) -> Task | None:
    task = store.get(uuid)
    return task if task is not None and task.committed else None


def _new_uuid(request: Request, store: Store) -> str | JSONResponse:
    """The uuid a new task gets: the ``set-uuid`` header's (ClusterODM) if valid and not taken by a
    committed task, else a new one."""
    wanted = request.headers.get("set-uuid")
    if wanted is None:
        return str(uuidlib.uuid4())
    existing = store.get(wanted)
    if not UUID_PATTERN.match(wanted) or (existing is not None and existing.committed):
        return error(f"Invalid set-uuid: {wanted}")
    return wanted


def _options_of(raw) -> list[dict]:
    """The form's ``options`` (a JSON string) checked; a bad value is NodeODM's error text."""
    if raw in (None, ""):
        return []
    try:
        parsed = json.loads(raw)
    except ValueError as exc:
        raise OptionError(f"options is not JSON ({exc})") from None
    if not isinstance(parsed, list):
        return []
    try:
        return check_options(parsed)
    except OptionError as exc:
        raise OptionError(json.dumps([{"name": exc.option, "error": str(exc)}], ensure_ascii=False),
                          exc.option) from None


def _name(raw) -> str:
    return str(raw) if raw else f"Task of {datetime.now(UTC).isoformat(timespec='seconds')}"


def _date(raw) -> int:
    try:
        return int(str(raw))
    except ValueError:
        return int(time.time() * 1000)


def _count_images(task: Task) -> int:
    folder = task.folder / "images"
    return sum(p.suffix.lower() in PHOTO_SUFFIXES for p in folder.iterdir()) if folder.is_dir() else 0


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _stage(task: Task) -> dict:
    state = _read_json(task.folder / "progress.json")
    return {k: state[k] for k in ("stage", "done", "total", "percent", "stage_eta_s", "eta_s") if k in state}


def _output(task: Task, line: str) -> list[str]:
    """The console output's lines from ``line`` on (JavaScript ``slice``: negative = the last ones)."""
    path = task.folder / "task_output.txt"
    if not path.exists():
        return []
    with open(path, "rb") as fh:
        fh.seek(task.output_offset)
        lines = [_ANSI.sub("", s).strip() for s in fh.read().decode("utf-8", "replace").split("\n")]
    if lines and lines[-1] == "":
        lines.pop()
    try:
        start = int(float(line))
    except ValueError:
        start = 0
    return lines[start:]
