"""The queue: committed tasks run, at most ``parallel`` at once, each as ``python -m
aeromap.serve.job`` in a process group of its own (so a cancel ends it and every worker it
started). A thread starts queued tasks, collects finished ones and expires old ones; a server
started again kills what a killed server left running and resumes those tasks (``--resume``:
each from its last finished stage)."""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil

from aeromap.serve.options import STAGES, option_values
from aeromap.serve.store import FINISHED, Status, Store, Task

log = logging.getLogger(__name__)

#: What a task process's exit status means when it printed no error (NodeODM's wording).
EXIT_MEANINGS = {-signal.SIGKILL: "Not enough memory", 137: "Not enough memory"}


class Runner:
    """Runs the tasks of ``store``; :meth:`start` its thread, :meth:`stop` it."""

    def __init__(self, store: Store, parallel: int = 1, scheduler: str | None = None,
                 expire_hours: float = 48.0, poll_s: float = 0.1):
        self.store, self.parallel, self.scheduler = store, parallel, scheduler
        self.expire_s, self.poll_s = expire_hours * 3600, poll_s
        self.processes: dict[str, subprocess.Popen] = {}
        self.lock = threading.RLock()
        self._stop, self._wake = threading.Event(), threading.Event()
        self._expired = 0.0                      # when expire() last ran
        self._thread = threading.Thread(target=self._loop, name="aeromap-runner", daemon=True)

    # ----------------------------------------------------------------------- lifecycle

    def start(self) -> None:
        self.recover()
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and end the running tasks (they resume on the next start)."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5)
        for uuid in list(self.processes):
            self._end_process(uuid)

    def recover(self) -> None:
        """After a restart: end what the last server left running, and queue it to resume."""
        for task in self.store.all("status = ?", int(Status.RUNNING)):
            if task.pid and _is_task_process(task.pid, task.folder):
                log.info("task %s: ending the process a stopped server left running", task.uuid)
                _kill_group(task.pid)
            self.store.update(task.uuid, status=int(Status.QUEUED), resume=1, pid=None,
                              processing_ms=task.processing_time(), started=None)

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:                  # the queue must outlive any one task's trouble
                log.exception("runner")
            self._wake.wait(self.poll_s)
            self._wake.clear()

    def wake(self) -> None:
        """Start what was queued without waiting for the next round."""
        self._wake.set()

    def tick(self) -> None:
        """One round: collect ended processes, start queued tasks, expire old ones."""
        with self.lock:
            for uuid, process in list(self.processes.items()):
                if process.poll() is not None:
                    self._collect(uuid, process.returncode)
            for task in self.store.all("status = ? AND committed = 1", int(Status.QUEUED)):
                if len(self.processes) >= self.parallel:
                    break
                self._launch(task)
        if time.time() - self._expired > 60:
            self.expire()

    # ----------------------------------------------------------------------- one task

    def _launch(self, task: Task) -> None:
        inputs = json.loads((task.folder / "inputs.json").read_text()) if task.kind == "change" else None
        job = {"kind": task.kind, "name": task.name, "options": task.options, "scheduler": self.scheduler,
               "resume": task.resume, "inputs": inputs}
        (task.folder / "job.json").write_text(json.dumps(job))
        (task.folder / "progress.json").unlink(missing_ok=True)
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "DASK_LOGGING__DISTRIBUTED": "critical"}
        with open(task.folder / "task_output.txt", "ab") as output:
            process = subprocess.Popen([sys.executable, "-m", "aeromap.serve.job", str(task.folder)],
                                       stdout=output, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                       start_new_session=True, env=env, cwd=task.folder)
        self.processes[task.uuid] = process
        self.store.update(task.uuid, status=int(Status.RUNNING), pid=process.pid, started=time.time(), error=None)
        log.info("task %s: started (pid %d)", task.uuid, process.pid)

    def _collect(self, uuid: str, code: int) -> None:
        del self.processes[uuid]
        task = self.store.get(uuid)
        if task is None or task.status is not Status.RUNNING:      # cancelled or removed meanwhile
            return
        done = {"processing_ms": task.processing_time(), "started": None, "pid": None, "finished": time.time()}
        if code == 0:
            self.store.update(uuid, status=int(Status.COMPLETED), **done)
        else:
            self.store.update(uuid, status=int(Status.FAILED), error=_error_of(task, code), **done)
        log.info("task %s: exit %d", uuid, code)

    def cancel(self, task: Task) -> None:
        """CANCELED from any state; a running task's process group ends within a few seconds."""
        with self.lock:
            self.store.update(task.uuid, status=int(Status.CANCELED), processing_ms=-1, started=None, pid=None,
                              finished=time.time())
            if task.uuid in self.processes:
                self._end_process(task.uuid)

    def restart(self, task: Task, options: list[dict] | None) -> None:
        """QUEUED again (from FAILED, COMPLETED or CANCELED), resuming its finished stages; with
        ``rerun-from`` in the options, from that stage on. The output starts afresh."""
        with self.lock:
            options = task.options if options is None else options
            rerun = option_values(options).get("rerun-from")
            if rerun:
                forget_stages(task.folder / "map", rerun)
            for stale in ("all.zip", "progress.json"):
                (task.folder / stale).unlink(missing_ok=True)
            output = task.folder / "task_output.txt"
            self.store.update(task.uuid, status=int(Status.QUEUED), options=options, resume=1, error=None,
                              processing_ms=0, started=None, finished=None,
                              date_created=int(time.time() * 1000),
                              output_offset=output.stat().st_size if output.exists() else 0)

    def remove(self, task: Task) -> None:
        with self.lock:
            self.cancel(task)
            self.store.delete(task.uuid)

    def _end_process(self, uuid: str, grace_s: float = 2.0) -> None:
        process = self.processes.pop(uuid)
        _kill_group(process.pid, grace_s)
        process.wait()

    def expire(self) -> None:
        """Remove finished tasks, and uploads never committed, older than the expiry time."""
        self._expired = time.time()
        old = self._expired - self.expire_s
        for task in self.store.all("(status IN (?, ?, ?) AND finished < ?) OR (committed = 0 AND date_created < ?)",
                                   *(int(s) for s in FINISHED), old, int(old * 1000)):
            log.info("task %s: expired", task.uuid)
            self.store.delete(task.uuid)


def forget_stages(project: Path, first: str) -> None:
    """Make a resumed run of ``project`` run ``first`` and every stage after it again."""
    for name in STAGES[STAGES.index(first):]:
        (project / "stages" / f"{name}.json").unlink(missing_ok=True)
    if STAGES.index(first) <= STAGES.index("sfm"):
        shutil.rmtree(project / "sfm", ignore_errors=True)


def _error_of(task: Task, code: int) -> str:
    """The last ``Error:`` line the task printed, else what its exit status means."""
    path = task.folder / "task_output.txt"
    if path.exists():
        with open(path, "rb") as fh:
            fh.seek(max(task.output_offset, path.stat().st_size - 65536))
            errors = [line for line in fh.read().decode("utf-8", "replace").splitlines() if line.startswith("Error: ")]
        if errors:
            return errors[-1].removeprefix("Error: ")
    return EXIT_MEANINGS.get(code, f"Processing failed ({code})")


def _is_task_process(pid: int, folder: Path) -> bool:
    try:
        return str(folder) in psutil.Process(pid).cmdline()
    except (psutil.Error, OSError):
        return False


def _kill_group(pgid: int, grace_s: float = 2.0) -> None:
    """SIGTERM to the process group, SIGKILL to what is left after ``grace_s``."""
    for sig, wait in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 0)):
        try:
            os.killpg(pgid, sig)
        except (ProcessLookupError, PermissionError):
            return
        deadline = time.time() + wait
        while time.time() < deadline:
            if not _group_alive(pgid):
                return
            time.sleep(0.05)


def _group_alive(pgid: int) -> bool:
    for process in psutil.process_iter(["pid"]):
        try:
            if os.getpgid(process.info["pid"]) == pgid and process.status() != psutil.STATUS_ZOMBIE:
                return True
        except (ProcessLookupError, psutil.Error, OSError):
            continue
    return False
