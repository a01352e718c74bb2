"""Animation routes against a real uvicorn server on loopback (a subprocess serving `small_model_dir`).

The server's animation work is `api_work` below (through `BODIES_ANIMATION_WORK`): the real
`animate_body`, with a few frame rates that first stall (a slow job for cancellation, 409 and a full
queue; a job still running when the server restarts) or crash the worker process.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import httpx
import pytest
from gltf_validator import assert_valid
from live_server import REPO, LiveServer

PROBLEM = "application/problem+json"
GLB = "model/gltf-binary"
IMMUTABLE = "public, max-age=31536000, immutable"
SLOW_FPS, CRASH_FPS, RESTART_FPS = 1.5, 2.5, 3.5


def api_work(vertices, rig, bvh, options, progress=None):
    """The server's work function: the real `animate_body`, stalled or crashed by `options.fps`."""
    from service.assembly.animate import animate_body

    fps = float(options.fps)
    if fps in (SLOW_FPS, RESTART_FPS):
        seconds = 60.0 if fps == SLOW_FPS else 3.0
        for i in range(100):
            if progress:
                progress(i / 100)
            time.sleep(seconds / 100)
    if fps == CRASH_FPS:
        os._exit(7)
    return animate_body(vertices, rig, bvh, options, progress)


class Server(LiveServer):
    """The API with animation settings for the tests: 2 worker slots, a queue of 3, scripted work."""

    def __init__(self, model_dir: Path, data_dir: Path, log_path: Path):
        env = {"BODIES_DATA": str(data_dir), "BODIES_ANIMATION_WORKERS": "2", "BODIES_ANIMATION_QUEUE": "3",
               "BODIES_ANIMATION_WORK": "test_animations_api:api_work",
               "PYTHONPATH": os.pathsep.join([str(REPO / "tests"), str(REPO), os.environ.get("PYTHONPATH", "")])}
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
def client(server) -> httpx.Client:
    return server.client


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


def test_crashed_worker_fails_its_job_only(client, body_id):
    crash = animate(client, body_id, clip="jump", fps=CRASH_FPS).json()["job_id"]
    ok = animate(client, body_id, clip="jump", fps=RESTART_FPS).json()["job_id"]
    job = wait_job(client, crash)
    assert job["status"] == "failed"
    err = job["error"]
    assert err["type"] == "/problems/worker-crashed" and err["status"] == 500 and "status 7" in err["detail"]
    assert wait_job(client, ok)["status"] == "done"
    assert_problem(client.get(f"/animations/{crash}.glb"), 409, "animation-unavailable")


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


def test_restart_keeps_results_and_reruns_unfinished(server, client, body_id, small_model_dir, paths):
    done = animate(client, body_id, clip="run").json()["job_id"]
    assert wait_job(client, done)["status"] == "done"
    etag = client.get(f"/animations/{done}.glb").headers["etag"]
    pending = animate(client, body_id, clip="run", fps=RESTART_FPS).json()["job_id"]
    wait_job(client, pending, ("running",), timeout=30)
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
