"""Dataset fixtures: a clip library, the example spec's plan on the test model, one local run of
it (shared by the tests that only read the output), and a real Dask cluster on loopback."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service.datasets.executors import WORKER_ENV

REPO = Path(__file__).resolve().parents[2]
SMALL_SPEC = REPO / "examples" / "datasets" / "small.yaml"


@pytest.fixture(scope="session")
def clip_library(tmp_path_factory) -> Path:
    from service.motion.library import build_library

    path = tmp_path_factory.mktemp("clips")
    build_library(path)
    return path


@pytest.fixture(scope="session")
def small_plan(small_model_dir, clip_library):
    from service.datasets.planning import make_plan
    from service.datasets.spec import load_spec

    return make_plan(load_spec(SMALL_SPEC), small_model_dir, clip_library)


@pytest.fixture(scope="session")
def local_run(small_plan, tmp_path_factory) -> Path:
    """The example spec computed once by the local executor with 2 processes."""
    from service.datasets.runner import run_dataset

    out = tmp_path_factory.mktemp("local") / "small"
    manifest = run_dataset(small_plan, out, workers=2)
    assert manifest["complete"]
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_workers(address: str, count: int, timeout: float = 90.0) -> None:
    from distributed import Client

    with Client(address, timeout="30s") as client:
        client.wait_for_workers(count, timeout=timeout)


@pytest.fixture(scope="session")
def dask_cluster(tmp_path_factory):
    """`dask scheduler` + two `dask worker` processes (one thread each, with a nanny that
    restarts a killed worker, the README's worker environment) on 127.0.0.1; yields the scheduler address."""
    port, logs = _free_port(), tmp_path_factory.mktemp("dask")
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--dashboard-address", ":0", "--no-show"],
                              stdout=open(logs / "scheduler.log", "wb"), stderr=subprocess.STDOUT, env=env,
                              start_new_session=True)]
    time.sleep(1.0)
    for i in range(2):
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", address, "--nthreads", "1",
                                       "--nworkers", "1", "--host", "127.0.0.1", "--dashboard-address", ":0",
                                       "--name", f"w{i}", "--local-directory", str(logs / f"w{i}")],
                                      stdout=open(logs / f"worker{i}.log", "wb"), stderr=subprocess.STDOUT,
                                      env={**env, **WORKER_ENV}, start_new_session=True))
    try:
        _wait_workers(address, 2)
        yield address
    finally:
        for p in reversed(procs):
            os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
