"""``aeromap serve`` in a subprocess on a free loopback port, for the tests that drive it as clients do."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import requests


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """``aeromap serve --data DATA --port PORT ARGS…``; :meth:`start` waits until ``/info`` answers."""

    def __init__(self, data: Path, *args: str, port: int | None = None, token: str | None = None):
        self.data, self.args, self.port, self.token = Path(data), args, port or free_port(), token
        self.process: subprocess.Popen | None = None
        self.log = self.data.parent / f"{self.data.name}-server.log"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 30.0) -> ServerProcess:
        args = [*self.args, *(["--token", self.token] if self.token else [])]
        with open(self.log, "ab") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "aeromap.cli", "serve", "--data", str(self.data), "--port", str(self.port), *args],
                stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        deadline = time.time() + timeout
        while time.time() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"aeromap serve exited: {self.log.read_text()[-2000:]}")
            try:
                requests.get(f"{self.url}/info", params={"token": self.token}, timeout=1)
                return self
            except requests.ConnectionError:
                time.sleep(0.2)
        raise RuntimeError("aeromap serve did not answer in time")

    def kill(self) -> None:
        """SIGKILL the server alone (its tasks, in their own process groups, are left running)."""
        self.process.send_signal(signal.SIGKILL)
        self.process.wait()

    def stop(self) -> None:
        if self.process and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.kill()

    def get(self, path: str, **params) -> object:
        return requests.get(self.url + path, params={"token": self.token, **params}, timeout=10).json()

    def post(self, path: str, **kwargs) -> object:
        return requests.post(self.url + path, params={"token": self.token}, timeout=30, **kwargs).json()

    def wait(self, uuid: str, codes=(30, 40, 50), timeout: float = 300.0) -> dict:
        """The task's info once its status is one of ``codes``."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            info = self.get(f"/task/{uuid}/info")
            if info.get("status", {}).get("code") in codes:
                return info
            time.sleep(0.25)
        raise TimeoutError(f"task {uuid}: still {info} after {timeout} s")

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
