"""Animation routes: in-process (`TestClient`; the body service, job manager and clip library
injected with `dependency_overrides`), and against a real uvicorn server on loopback (a subprocess
serving `small_model_dir`, configured through the environment) for a worker killed mid-job and a
server restart.

The animation work is `api_work` below: the real `animate_body`, with a few frame rates that first
stall (a slow job for cancellation, 409 and a full queue; a job still running when the server
restarts), crash the worker process, or fail (a bare ValueError: the service's fault; an
InputRejected: the client's).
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from gltf_validator import assert_valid
from live_server import REPO, LiveServer

from service.api.app import create_app
from service.api.body_service import BodyService
from service.api.deps import get_bodies, get_jobs, get_library
from service.api.problems import PROBLEM_TYPES
from service.api.routers.animations import error_problem
from service.assembly.animate import animate_body
from service.errors import InputRejected
from service.jobs.manager import JobManager
from service.jobs.store import ERROR_KINDS, FAILED, Job, job_error
from service.motion.library import ClipLibrary
from service.settings import Settings

PROBLEM = "application/problem+json"
GLB = "model/gltf-binary"
IMMUTABLE = "public, max-age=31536000, immutable"
SLOW_FPS, CRASH_FPS, RESTART_FPS, BUG_FPS, REFUSE_FPS = 1.5, 2.5, 3.5, 4.5, 5.5


def api_work(vertices, rig, bvh, options, progress=None):
    """The animation work of these tests: the real `animate_body`, stalled, crashed or failed by `options.fps`."""
    fps = float(options.fps)
    if fps in (SLOW_FPS, RESTART_FPS):
        seconds = 60.0 if fps == SLOW_FPS else 3.0
        for i in range(100):
            if progress:
                progress(i / 100)
            time.sleep(seconds / 100)
    if fps == CRASH_FPS:
        os._exit(7)
    if fps == BUG_FPS:
        np.zeros(3).reshape(2)  # a bare ValueError: a bug, not bad input
    if fps == REFUSE_FPS:
        raise InputRejected("the clip cannot drive this body")
    return animate_body(vertices, rig, bvh, options, progress)


class Server(LiveServer):
    """The API with animation settings for the tests: 2 worker slots, a queue of 3, scripted work."""

    def __init__(self, model_dir: Path, data_dir: Path, log_path: Path):
        env = {"BODIES_DATA": str(data_dir), "BODIES_ANIMATION_WORKERS": "2", "BODIES_ANIMATION_QUEUE": "3",
               "BODIES_ANIMATION_WORK": "test_animations_api:api_work",
               "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), str(REPO / "tests"), str(REPO), os.environ.get("PYTHONPATH", "")])}
        os.environ.pop("BODIES_CLIPS", None)
        super().__init__(model_dir, log_path, env=env, stop_signal=signal.SIGINT)


@pytest.fixture(scope="module")
def paths(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("anim")
    return {"data": base / "data", "log": base / "server.log"}


@pytest.fixture(scope="module")
def server(small_model_dir, paths):
    with Server(small_model_dir, paths["data"], paths["log"]) as srv:
        yield srv


@pytest.fixture(scope="module")
def live(server) -> httpx.Client:
    return server.client


@pytest.fixture(scope="module")
def client(small_model_dir, tmp_path_factory):
    """The app in-process (no lifespan: the routes start the job manager), with its body service over
    the small model, a job manager (2 slots, a queue of 3, `api_work`) and a clip library injected."""
    data = tmp_path_factory.mktemp("inproc")
    app = create_app(Settings(model=small_model_dir, data=data))
    bodies = BodyService(small_model_dir, app.state.metrics)
    bodies.load()
    jobs = JobManager(data / "jobs", workers=2, max_queued=3, work=api_work)
    library = ClipLibrary(data / "clips")
    app.dependency_overrides.update({get_bodies: lambda: bodies, get_jobs: lambda: jobs,
                                     get_library: lambda: library})
    c = TestClient(app, raise_server_exceptions=False)  # not `with`: that would run the lifespan
    yield c
    c.close()
    jobs.close()


@pytest.fixture(scope="module")
def body_id(client) -> str:
    r = client.post("/bodies", json={"measurements": {"height": 175.0, "weight": 70.0}})
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.fixture(scope="module")
def walk_bvh(client) -> bytes:
    r = client.get("/clips/walk.bvh")
    assert r.status_code == 200
    return r.content


def assert_problem(r: httpx.Response, status: int, slug: str | None = None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    p = r.json()
    assert {"type", "title", "status", "detail", "instance", "errors", "request_id"} <= set(p)
    assert p["status"] == status and p["request_id"] == r.headers["x-request-id"]
    if slug:
        assert p["type"] == f"/problems/{slug}", p
    return p


def animate(client, body_id: str, **options) -> httpx.Response:
    return client.post(f"/bodies/{body_id}/animations", json=options)


def upload(client, body_id: str, data: bytes, name: str = "clip.bvh", **fields) -> httpx.Response:
    return client.post(f"/bodies/{body_id}/animations", files={"file": (name, data, "application/octet-stream")},
                       data={k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in fields.items()})


def wait_job(client, job_id: str, states=("done", "failed", "cancelled"), timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = client.get(f"/jobs/{job_id}")
        assert r.status_code == 200, r.text
        job = r.json()
        if job["status"] in states:
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} still {job['status']} after {timeout} s")


# ----------------------------------------------------------------------------- tests

def test_clips(client):
    r = client.get("/clips")
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    clips = {c["id"]: c for c in r.json()["clips"]}
    assert {"walk", "run", "jump", "wave", "idle"} <= set(clips)
    walk = clips["walk"]
    assert walk["fps"] == 30.0 and walk["joints"] == 22 and 2.0 <= walk["duration_s"] <= 5.0 and walk["builtin"]
    assert walk["links"]["bvh"] == "/clips/walk.bvh"
    r = client.get("/clips/walk.bvh")
    assert r.status_code == 200 and r.content.startswith(b"HIERARCHY") and r.headers["etag"]
    assert client.get("/clips/walk.bvh", headers={"If-None-Match": r.headers["etag"]}).status_code == 304
    assert_problem(client.get("/clips/moonwalk.bvh"), 404, "clip-not-found")
    assert client.get("/problems/invalid-bvh").status_code == 200


def test_library_clip_end_to_end(client, body_id):
    r = animate(client, body_id, clip="walk")
    assert r.status_code == 202, r.text
    job = r.json()
    jid = job["job_id"]
    assert r.headers["location"] == f"/jobs/{jid}" and job["status"] in ("queued", "running")
    assert job["links"] == {"self": f"/jobs/{jid}", "result": f"/animations/{jid}.glb", "body": f"/bodies/{body_id}"}
    assert job["clip"]["source"] == "library" and job["clip"]["id"] == "walk" and job["rig"] == "game_engine"
    assert job["options"] == {"end": None, "format": "glb", "fps": 30.0, "in_place": False, "start": None}
    done = wait_job(client, jid)
    assert done["status"] == "done", done
    assert done["progress"] == 1.0 and done["error"] is None and done["result"]["media_type"] == GLB
    r = client.get(f"/animations/{jid}.glb")
    assert r.status_code == 200 and r.headers["content-type"] == GLB
    assert r.headers["cache-control"] == IMMUTABLE and r.headers["etag"] == done["result"]["etag"]
    assert len(r.content) == done["result"]["bytes"]
    assert client.get(f"/animations/{jid}.glb", headers={"If-None-Match": r.headers["etag"]}).status_code == 304
    assert_problem(client.get(f"/animations/{jid}.npz"), 404, "animation-not-found")
    assert_problem(client.get(f"/animations/{'0' * 32}.glb"), 404, "animation-not-found")
    assert r.content[:4] == b"glTF"
    assert_valid(r.content)
    assert done["result"]["frames"] >= 60
    again = animate(client, body_id, clip="walk", fps=30.0, rig="game_engine")  # the same request
    assert again.status_code == 200 and again.json()["job_id"] == jid and again.json()["status"] == "done"
    assert_problem(client.delete(f"/jobs/{jid}"), 409, "job-finished")


def test_upload_and_content_addressed_ids(client, body_id, walk_bvh, mocap_dir):
    r = upload(client, body_id, walk_bvh, "my walk.bvh", fps=24, in_place=True, format="npz")
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["clip"]["source"] == "upload" and job["clip"]["filename"] == "my walk.bvh"
    assert job["options"]["fps"] == 24.0 and job["options"]["in_place"] and job["options"]["format"] == "npz"
    assert job["links"]["result"].endswith(".npz")
    same = animate(client, body_id, clip="walk", fps=24, in_place=True, format="npz")  # same bytes, same options
    assert same.status_code in (200, 202) and same.json()["job_id"] == job["job_id"]
    done = wait_job(client, job["job_id"])
    assert done["status"] == "done", done
    r = client.get(f"/animations/{job['job_id']}.npz")
    assert r.status_code == 200 and r.headers["etag"] == done["result"]["etag"]
    big = (mocap_dir / "cmu_01_01.bvh").read_bytes()
    assert len(big) > 64 * 1024  # over the API's JSON body limit: uploads have their own
    r = upload(client, body_id, big, "cmu_01_01.bvh", start=1.0, end=3.0)
    assert r.status_code == 202, r.text
    assert wait_job(client, r.json()["job_id"])["status"] == "done"


def test_bad_bvh_is_refused_with_its_line(client, body_id, walk_bvh):
    lines = walk_bvh.decode().splitlines()
    lines[6] = "\tOFFSET 0.09 minus 0"
    p = assert_problem(upload(client, body_id, ("\n".join(lines) + "\n").encode()), 422, "invalid-bvh")
    assert p["errors"][0]["field"] == "file" and p["errors"][0]["line"] == 7 and "line 7" in p["detail"]
    p = assert_problem(upload(client, body_id, b"HIERARCHY\nROOT Hips\n{\n"), 422, "invalid-bvh")
    assert p["errors"][0]["line"] is not None
    p = assert_problem(upload(client, body_id, walk_bvh[: len(walk_bvh) // 2]), 422, "invalid-bvh")
    assert p["errors"][0]["line"] > 100 and f"line {p['errors'][0]['line']}" in p["detail"]


def test_request_validation(client, body_id, walk_bvh, mocap_dir):
    url = f"/bodies/{body_id}/animations"
    p = assert_problem(animate(client, body_id, clip="moonwalk"), 422)
    assert p["errors"][0]["field"] == "clip" and "walk" in p["errors"][0]["allowed"]
    p = assert_problem(animate(client, body_id), 422)
    assert p["errors"][0]["field"] == "clip"
    for bad, field in (({"fps": 0}, "fps"), ({"fps": 1000}, "fps"), ({"format": "fbx"}, "format"),
                       ({"rig": "nope"}, "rig"), ({"start": -1}, "start"), ({"bogus": 1}, "bogus"),
                       ({"start": 10.0}, "start"), ({"end": 99.0}, "end"), ({"start": 2.0, "end": 1.0}, "end")):
        p = assert_problem(animate(client, body_id, clip="walk", **bad), 422)
        assert p["errors"][0]["field"] == field, (bad, p)
    long_clip = (mocap_dir / "cmu_01_01.bvh").read_bytes()  # 22.9 s; the NPZ frame limit is checked before queuing
    p = assert_problem(upload(client, body_id, long_clip, format="npz", fps=120), 422)
    assert p["errors"][0]["field"] == "fps" and "NPZ" in p["detail"]
    p = assert_problem(animate(client, body_id, clip="walk", fps=0.00004), 422)  # rounds to 0 in the job
    assert p["errors"][0]["field"] == "fps"
    p = assert_problem(animate(client, body_id, clip="walk", format="fbx"), 422)
    assert p["errors"][0]["allowed"] == ["glb", "npz"]
    assert_problem(upload(client, body_id, walk_bvh, clip="walk"), 422)
    assert_problem(upload(client, body_id, walk_bvh, fps="fast"), 422)
    assert_problem(client.post(url, content=b"{nope", headers={"Content-Type": "application/json"}), 422)
    assert_problem(client.post(url, json=["walk"]), 422)
    p = assert_problem(client.post(url, content=b"walk", headers={"Content-Type": "text/plain"}), 415)
    assert "multipart/form-data" in p["errors"][0]["allowed"]
    assert_problem(animate(client, "0123456789abnope", clip="walk"), 404, "body-not-found")
    r = client.post(url, files={"file": ("huge.bvh", b"0" * (16 * 1024 * 1024 + 1))})
    assert_problem(r, 413, "payload-too-large")


def test_slow_job_not_ready_then_cancelled(client, body_id):
    r = animate(client, body_id, clip="idle", fps=SLOW_FPS)
    assert r.status_code == 202
    jid = r.json()["job_id"]
    wait_job(client, jid, ("running",), timeout=30)
    r = client.get(f"/animations/{jid}.glb")
    assert_problem(r, 409, "animation-not-ready")
    assert r.headers["retry-after"] == "1"
    assert client.get(f"/jobs/{jid}").headers["retry-after"] == "1"
    assert client.delete(f"/jobs/{jid}").status_code == 204
    assert client.delete(f"/jobs/{jid}").status_code == 204  # already cancelled
    job = client.get(f"/jobs/{jid}").json()
    assert job["status"] == "cancelled" and job["result"] is None
    assert_problem(client.get(f"/animations/{jid}.glb"), 409, "animation-unavailable")
    assert_problem(client.delete(f"/jobs/{'f' * 32}"), 404, "job-not-found")
    assert_problem(client.get("/jobs/whatever"), 404, "job-not-found")


def test_crashed_worker_fails_its_job_only(live, body_id):
    crash = animate(live, body_id, clip="jump", fps=CRASH_FPS).json()["job_id"]
    ok = animate(live, body_id, clip="jump", fps=RESTART_FPS).json()["job_id"]
    job = wait_job(live, crash)
    assert job["status"] == "failed"
    assert job["error"] == {"type": "/problems/worker-crashed", "title": "Animation worker crashed", "status": 500,
                            "detail": "the worker process running this job exited unexpectedly with status 7; "
                                      "other jobs were not affected", "instance": f"/jobs/{crash}", "errors": []}
    assert wait_job(live, ok)["status"] == "done"
    assert_problem(live.get(f"/animations/{crash}.glb"), 409, "animation-unavailable")


def test_failed_jobs_answer_problem_documents(client, body_id):
    """Only InputRejected is the client's fault (422); a bare ValueError inside the work is a 500."""
    bug = wait_job(client, animate(client, body_id, clip="jump", fps=BUG_FPS).json()["job_id"])
    assert bug["status"] == "failed"
    assert bug["error"] == {"type": "/problems/animation-error", "title": "Animation failed", "status": 500,
                            "detail": "ValueError: cannot reshape array of size 3 into shape (2,)",
                            "instance": f"/jobs/{bug['job_id']}", "errors": []}
    refused = wait_job(client, animate(client, body_id, clip="jump", fps=REFUSE_FPS).json()["job_id"])
    assert refused["error"] == {"type": "/problems/animation-refused", "title": "Animation refused", "status": 422,
                                "detail": "the clip cannot drive this body", "instance": f"/jobs/{refused['job_id']}",
                                "errors": [{"field": "clip", "reason": "InputRejected: the clip cannot drive this "
                                                                      "body"}]}
    p = assert_problem(client.get(f"/animations/{bug['job_id']}.glb"), 409, "animation-unavailable")
    assert p["detail"] == f"the animation's job failed: {bug['error']['detail']}; see /jobs/{bug['job_id']}"


def test_every_job_error_kind_has_a_problem_type_and_status():
    statuses = {}
    for kind in ERROR_KINDS:
        job = Job(id="f" * 32, state=FAILED, progress=0.0, body_id="b", rig="game_engine", clip={},
                  options={"format": "glb"}, created=0.0, updated=0.0, error=job_error(kind, "why", [{"field": "x"}]))
        problem = error_problem(job)
        assert problem == {"type": f"/problems/{kind}", "title": PROBLEM_TYPES[kind][0],
                           "status": problem["status"], "detail": "why", "instance": f"/jobs/{'f' * 32}",
                           "errors": [{"field": "x"}]}
        statuses[kind] = problem["status"]
    assert statuses == {"invalid-bvh": 422, "animation-refused": 422, "animation-error": 500,
                        "worker-crashed": 500, "job-timed-out": 504, "input-lost": 500}


def test_queue_full(client, body_id):
    ids = []
    try:
        for i in range(5):  # 2 running + 3 queued
            r = animate(client, body_id, clip="wave", fps=SLOW_FPS, start=round(0.1 * i, 1))
            assert r.status_code == 202, r.text
            ids.append(r.json()["job_id"])
        r = animate(client, body_id, clip="wave", fps=SLOW_FPS, start=0.9)
        assert_problem(r, 429, "queue-full")
        assert int(r.headers["retry-after"]) >= 1
    finally:
        for jid in ids:
            client.delete(f"/jobs/{jid}")


def test_restart_keeps_results_and_reruns_unfinished(server, live, body_id, small_model_dir, paths):
    done = animate(live, body_id, clip="run").json()["job_id"]
    assert wait_job(live, done)["status"] == "done"
    etag = live.get(f"/animations/{done}.glb").headers["etag"]
    pending = animate(live, body_id, clip="run", fps=RESTART_FPS).json()["job_id"]
    wait_job(live, pending, ("running",), timeout=30)
    server.stop()
    fresh = Server(small_model_dir, paths["data"], paths["log"])
    try:
        fresh.wait_ready()
        c = fresh.client
        r = c.get(f"/animations/{done}.glb")
        assert r.status_code == 200 and r.headers["etag"] == etag
        job = wait_job(c, pending)
        assert job["status"] == "done", job
        assert c.get(f"/animations/{pending}.glb").status_code == 200
    finally:
        fresh.stop()
        server.client = httpx.Client(base_url=fresh.url, timeout=5)  # the module's server is gone
