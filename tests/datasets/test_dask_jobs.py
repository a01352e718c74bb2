"""Animation jobs on the Dask cluster (issue item 6): the manager's slots on remote workers, and
the API with `BODIES_SCHEDULER` set, the job store staying the source of truth."""

from __future__ import annotations

import os
import sqlite3
import time

import numpy as np
import pytest
from gltf_validator import format_messages, validate
from live_server import LiveServer

from service.jobs.manager import JobManager
from service.jobs.store import DONE

pytestmark = pytest.mark.slow
OPTIONS = {"fps": 30, "format": "glb"}


def _dask_pids(address: str) -> set[int]:
    from distributed import Client

    with Client(address, timeout="30s") as client:
        return set(client.run(os.getpid).values())


def _run(manager: JobManager, vertices: np.ndarray, clip: bytes) -> bytes:
    try:
        job, _ = manager.submit("body-test", "game_engine", clip, OPTIONS, vertices)
        job = manager.wait(job.id, timeout=180)
        assert job.state == DONE, job.error
        return manager.result_path(job).read_bytes()
    finally:
        manager.close()


def test_a_job_on_the_cluster_gives_the_local_workers_bytes(dask_cluster, small_model, clip_library, tmp_path):
    vertices = small_model.decode(np.zeros(small_model.k))
    clip = (clip_library / "walk.bvh").read_bytes()
    remote = _run(JobManager(tmp_path / "remote", workers=2, scheduler=dask_cluster), vertices, clip)
    with sqlite3.connect(tmp_path / "remote" / "jobs.sqlite3") as con:
        pids = {row[0] for row in con.execute("SELECT worker_pid FROM jobs")}
    assert pids <= _dask_pids(dask_cluster) and pids  # the job ran in a Dask worker process
    local = _run(JobManager(tmp_path / "local", workers=1), vertices, clip)
    assert remote == local
    report = validate(remote)
    assert report["issues"]["numErrors"] == 0, format_messages(report, {0})


def test_the_api_runs_animation_jobs_on_the_cluster(dask_cluster, small_model_dir, tmp_path):
    env = {"BODIES_DATA": str(tmp_path / "data"), "BODIES_SCHEDULER": dask_cluster, "BODIES_ANIMATION_WORKERS": "2"}
    os.environ.pop("BODIES_CLIPS", None)
    with LiveServer(small_model_dir, tmp_path / "server.log", env=env) as server:
        body = server.client.post("/bodies", json={"measurements": {"height": 175}})
        assert body.status_code in (200, 201), body.text
        job = server.client.post(f"/bodies/{body.json()['id']}/animations", json={"clip": "walk"})
        assert job.status_code == 202, job.text
        link = job.json()["links"]["self"]
        deadline = time.monotonic() + 180
        while (state := server.client.get(link).json())["status"] not in ("done", "failed"):
            assert time.monotonic() < deadline, state
            time.sleep(0.2)
        assert state["status"] == "done", state
        glb = server.client.get(state["links"]["result"])
        assert glb.status_code == 200 and glb.content[:4] == b"glTF"
    db = next((tmp_path / "data").rglob("*.sqlite3"))
    with sqlite3.connect(db) as con:
        pids = {row[0] for row in con.execute("SELECT worker_pid FROM jobs")}
    assert pids and pids <= _dask_pids(dask_cluster)
