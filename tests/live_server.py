"""A real uvicorn server on loopback for API tests: `bodies serve` or plain uvicorn in a subprocess."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from service.api.server import FACTORY

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """The server process, its stderr (the JSON logs) kept in `log_path`, and an httpx client."""

    def __init__(self, model_dir: Path, log_path: Path, *, cli: bool = False, workers: int = 1,
                 env: dict[str, str] | None = None, stop_signal: int = signal.SIGTERM):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_path
        self.stop_signal = stop_signal
        full_env = {**os.environ, "BODIES_MODEL": str(model_dir), "PYTHONUNBUFFERED": "1", **(env or {})}
        if cli:
            cmd = [sys.executable, "-m", "service", "serve", "--host", "127.0.0.1", "--port", str(self.port),
                   "--workers", str(workers), "--model", str(model_dir)]
        else:
            cmd = [sys.executable, "-m", "uvicorn", FACTORY, "--factory", "--host", "127.0.0.1", "--port",
                   str(self.port), "--no-access-log"]
        self._log = open(log_path, "ab")
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=full_env, stdout=self._log, stderr=subprocess.STDOUT)
        self.client = httpx.Client(base_url=self.url, timeout=60)

    def wait_ready(self, timeout: float = 60.0, workers: int = 1) -> None:
        """Until /readyz answers 200 several times in a row on new connections (so on every worker)."""
        deadline, ready = time.monotonic() + timeout, 0
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(f"server exited {self.proc.returncode}:\n{self.log_path.read_text()[-3000:]}")
            try:
                r = httpx.get(self.url + "/readyz", timeout=5)
                ready = ready + 1 if r.status_code == 200 else 0
                if ready >= 3 * workers:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        pytest.fail(f"server not ready after {timeout} s:\n{self.log_path.read_text()[-3000:]}")

    def __enter__(self) -> "LiveServer":
        try:
            self.wait_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        self.client.close()
        self.proc.send_signal(self.stop_signal)
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._log.close()
