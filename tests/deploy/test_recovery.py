"""kill -9 on a real `bodies serve`: of a worker process mid-job (the job is retried and ends
`done`), then of the whole server mid-job (a new server on the same data folder finishes it);
nothing is left half-written. The work is test_animations_api's `api_work`: the real
`animate_body`, stalled 3 s first at its RESTART_FPS so there is time to kill."""

from __future__ import annotations

import os
import signal
import sqlite3
import time
from pathlib import Path

import httpx
import pytest
from live_server import REPO, LiveServer

from service.settings import Settings

RESTART_FPS = 3.5
API_TESTS = Path(__file__).resolve().parents[1] / "api"


def serve(model_dir: Path, data: Path, log: Path) -> LiveServer:
    env = {"BODIES_DATA": str(data), "BODIES_ANIMATION_WORKERS": "1",
           "BODIES_ANIMATION_WORK": "test_animations_api:api_work",
           "PYTHONPATH": os.pathsep.join([str(API_TESTS), str(REPO / "tests"), str(REPO)])}
    return LiveServer(model_dir, log, cli=True, env=env)


def job_row(data: Path, jid: str) -> sqlite3.Row:
    con = sqlite3.connect(data / "jobs.sqlite3")
    con.row_factory = sqlite3.Row
    try:
        return con.execute("SELECT state, attempts, worker_pid FROM jobs WHERE id = ?", (jid,)).fetchone()
    finally:
        con.close()


def until(client: httpx.Client, jid: str, states: tuple[str, ...], timeout: float = 90.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/jobs/{jid}").json()
        if job["status"] in states:
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {jid} still {job['status']}")


def running_pid(data: Path, jid: str) -> int:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        row = job_row(data, jid)
        if row["state"] == "running" and row["worker_pid"]:
            return int(row["worker_pid"])
        time.sleep(0.05)
    raise AssertionError("the job never ran")


def leftovers(data: Path) -> list[Path]:
    return [*(data / "results" / ".tmp").glob("*"), *(data / "uploads").glob("*")]


@pytest.mark.slow
def test_kill_9_of_a_worker_and_of_the_server(small_model_dir, tmp_path):
    assert Settings().animation_retries == 1
    data = tmp_path / "data"
    srv = serve(small_model_dir, data, tmp_path / "server1.log")
    with srv:
        body = srv.client.post("/bodies", json={"measurements": {"height": 180}}).json()["id"]
        jid = srv.client.post(f"/bodies/{body}/animations", json={"clip": "walk", "fps": RESTART_FPS}).json()["job_id"]
        os.kill(running_pid(data, jid), signal.SIGKILL)  # the worker, mid-job
        job = until(srv.client, jid, ("done", "failed"))
        assert job["status"] == "done" and job_row(data, jid)["attempts"] == 2, job
        assert "job_retried" in (tmp_path / "server1.log").read_text()
        second = srv.client.post(f"/bodies/{body}/animations", json={"clip": "run", "fps": RESTART_FPS}).json()
        running_pid(data, second["job_id"])
        srv.proc.send_signal(signal.SIGKILL)  # the whole server, mid-job
        srv.proc.wait(10)
        srv.stop_signal = signal.SIGKILL
    with serve(small_model_dir, data, tmp_path / "server2.log") as again:
        job = until(again.client, second["job_id"], ("done", "failed"))
        assert job["status"] == "done", job
        assert again.client.get(f"/animations/{jid}.glb").status_code == 200, "finished results survive"
        assert again.client.get(f"/animations/{second['job_id']}.glb").status_code == 200
        assert leftovers(data) == [], "nothing left half-written"
