"""The REST API: in-process (`TestClient`, the body service over `small_model_dir` injected with
`dependency_overrides`), and against a real uvicorn server on loopback for what needs one (several
workers, a restart, its log, real sockets and the HTTP parser)."""

from __future__ import annotations

import io
import json
import multiprocessing
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import psutil
import pytest

from fastapi.testclient import TestClient

from service.api.app import create_app
from service.api.body_ids import canonical_request, decode_id, encode_id
from service.api.body_service import BodyService
from service.api.deps import get_bodies
from service.api.http import MAX_BODY_BYTES
from service.api import server as server_module
from service.api.readiness import Siblings
from service.body.refine import TOLERANCE
from service.rig.rig import RIG_NAMES
from service.settings import Settings
from gltf_validator import assert_valid
import readiness_child
from live_server import REPO, LiveServer, free_port

GLB = "model/gltf-binary"
PROBLEM = "application/problem+json"
IMMUTABLE = "public, max-age=31536000, immutable"


@pytest.fixture(scope="module")
def server(small_model_dir, tmp_path_factory):
    with LiveServer(small_model_dir, tmp_path_factory.mktemp("api") / "server.log") as srv:
        yield srv


@pytest.fixture(scope="module")
def client(small_model_dir, tmp_path_factory) -> TestClient:
    """The app in-process (no lifespan: no animation workers), its body service over the small model."""
    app = create_app(Settings(model=small_model_dir, data=tmp_path_factory.mktemp("data")))
    bodies = BodyService(small_model_dir, app.state.metrics)
    bodies.load()
    app.dependency_overrides[get_bodies] = lambda: bodies
    c = TestClient(app, raise_server_exceptions=False)  # not `with`: that would run the lifespan
    yield c
    c.close()


def post(client: httpx.Client, body: dict, **headers) -> httpx.Response:
    return client.post("/bodies", json=body, headers=headers)


@pytest.fixture(scope="module")
def body(client) -> dict:
    r = post(client, {"measurements": {"height": 180.0, "weight": 80.0, "waist_girth": 90.0}})
    assert r.status_code == 201, r.text
    return r.json()


def assert_problem(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    p = r.json()
    assert {"type", "title", "status", "detail", "instance", "errors", "request_id"} <= set(p)
    assert p["status"] == status and p["type"].startswith("/problems/")
    assert p["request_id"] == r.headers["x-request-id"]
    return p


# ----------------------------------------------------------------------------- routes

def test_health_ready_root_docs(client, small_model):
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json() == {"status": "ready", "model_version": small_model.version}
    r = client.get("/", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/studio"
    assert client.get("/docs").status_code == 200
    assert client.get("/openapi.json").json()["info"]["title"] == "Semantic Bodies"
    assert len(r.headers["x-request-id"]) == 32
    r = client.get("/healthz", headers={"X-Request-Id": "trace-abc.123"})
    assert r.headers["x-request-id"] == "trace-abc.123"
    r = client.get("/healthz", headers={"X-Request-Id": "bad id with spaces"})
    assert r.headers["x-request-id"] != "bad id with spaces"
    assert client.get(f"/problems/{assert_problem(client.get('/nope'), 404)['type'].split('/')[-1]}").status_code == 200


def test_model(client, small_model):
    r = client.get("/model")
    assert r.status_code == 200
    m = r.json()
    assert m["model_version"] == small_model.version
    assert [x["name"] for x in m["measurements"]] == small_model.names
    means = small_model.mean_values()
    for x in m["measurements"]:
        lo, hi = small_model.ranges[x["name"]]
        assert (x["min"], x["max"]) == (lo, hi)
        assert x["unit"] == small_model.measurements[x["name"]].unit
        assert x["unit"] == ("kg" if x["name"] == "weight" else "cm")
        assert x["description"] and lo <= x["mean"] <= hi
        assert x["mean"] == pytest.approx(means[x["name"]], abs=1e-4)
    assert m["input_sets"] == small_model.input_sets
    assert m["conditions"] == {"sex": {"values": ["female", "male"]}, "age": {"unit": "years", "min": 18.0, "max": 90.0}}
    assert m["rigs"] == list(RIG_NAMES) and m["solvers"] == ["refine", "forest", "linear"]
    assert m["output_formats"] == ["application/json", GLB]
    assert m["max_request_bytes"] == MAX_BODY_BYTES


def test_post_json(client, body, small_model):
    assert body["model_version"] == small_model.version
    assert body["requested"] == {"height": 180.0, "waist_girth": 90.0, "weight": 80.0}
    assert set(body["achieved"]) == set(small_model.names)
    assert set(body["residuals"]) == set(body["requested"])
    for name, value in body["requested"].items():
        assert abs(body["achieved"][name] - value) < 0.2
        assert abs(body["residuals"][name]) < 0.2
    assert body["plausibility"]["mahalanobis"] >= 0 and body["warnings"] == []
    assert (body["rig"], body["solver"], body["strict"]) == ("game_engine", "refine", False)
    assert body["links"] == {"self": f"/bodies/{body['id']}", "glb": f"/bodies/{body['id']}.glb"}
    # the same request (keys reordered, within the 1e-4 rounding) gives the same id and Location
    r = post(client, {"strict": False, "measurements": {"weight": 80.00001, "waist_girth": 90, "height": 180}})
    assert r.status_code == 201 and r.json()["id"] == body["id"]
    assert r.headers["location"] == f"/bodies/{body['id']}"
    assert post(client, {"measurements": {"height": 180.0, "weight": 80.0, "waist_girth": 90.0},
                         "rig": "mixamo"}).json()["id"] != body["id"]


def test_mean_body_and_forest_solver(client, small_model):
    r = post(client, {})
    assert r.status_code == 201 and r.json()["requested"] == {} and r.json()["residuals"] == {}
    ref = {n: round(float(np.mean(small_model.ranges[n])), 1) for n in small_model.input_sets["reference6"]}
    r = post(client, {"measurements": ref, "solver": "forest"})
    assert r.status_code == 201 and r.json()["solver"] == "forest"


def test_get_json_etag_304(client, body):
    r = client.get(body["links"]["self"])
    assert r.status_code == 200 and r.json() == body
    assert r.headers["cache-control"] == IMMUTABLE and r.headers["vary"] == "Accept"
    etag = r.headers["etag"]
    assert etag.startswith('"') and not etag.startswith("W/")
    r2 = client.get(body["links"]["self"], headers={"If-None-Match": etag})
    assert r2.status_code == 304 and r2.content == b"" and r2.headers["etag"] == etag
    assert client.get(body["links"]["self"], headers={"If-None-Match": '"other"'}).status_code == 200


def test_glb_post_get_identical_and_304(client, body):
    r = client.post("/bodies", json={"measurements": body["requested"]}, headers={"Accept": GLB})
    assert r.status_code == 200 and r.headers["content-type"] == GLB
    assert r.content[:4] == b"glTF"
    assert r.headers["x-body-id"] == body["id"]
    assert json.loads(r.headers["x-body-achieved"]) == body["achieved"]
    g = client.get(body["links"]["glb"])
    assert g.status_code == 200 and g.content == r.content  # byte-identical
    assert g.headers["etag"] == r.headers["etag"] and g.headers["cache-control"] == IMMUTABLE
    assert client.get(body["links"]["glb"], headers={"If-None-Match": g.headers["etag"]}).status_code == 304
    # content negotiation on the body itself
    n = client.get(body["links"]["self"], headers={"Accept": f"application/json;q=0.5, {GLB}"})
    assert n.headers["content-type"] == GLB and n.content == g.content
    assert client.get(body["links"]["glb"], params={"rig": "game_engine"}).content == g.content


@pytest.mark.parametrize("rig", RIG_NAMES)
def test_glb_valid_per_rig(client, body, rig):
    r = client.get(body["links"]["glb"], params={"rig": rig})
    assert r.status_code == 200, r.text
    assert_valid(r.content)


def _remeasure(glb: bytes, tmp_path: Path, small_model) -> dict[str, float]:
    """Every measurement of the GLB's (un-split) vertices: all of them read body vertices only."""
    from service.body.assets import BODY_VERTEX_COUNT
    from service.cli.body import load_mesh_vertices

    path = tmp_path / "body.glb"
    path.write_bytes(glb)
    v = load_mesh_vertices(str(path))
    assert v.shape == (BODY_VERTEX_COUNT, 3)
    ms = small_model.measurements
    names = ms.names
    assert all(int(np.max(ms[n].idx)) < BODY_VERTEX_COUNT for n in names)
    full = np.concatenate([v, np.zeros((ms.vertex_count - len(v), 3))]) if ms.vertex_count > len(v) else v
    return dict(zip(names, (float(x) for x in ms.evaluate(full, names))))


def test_glb_loads_and_remeasures(client, body, small_model, tmp_path):
    import pygltflib
    import trimesh

    glb = client.get(body["links"]["glb"]).content
    scene = trimesh.load(io.BytesIO(glb), file_type="glb")
    assert len(scene.geometry) >= 1
    gltf = pygltflib.GLTF2.load_from_bytes(glb)
    assert len(gltf.skins) == 1 and len(gltf.meshes) == 1
    extras = gltf.scenes[gltf.scene or 0].extras["semantic_bodies"]
    assert extras["id"] == body["id"] and extras["achieved"] == body["achieved"]
    measured = _remeasure(glb, tmp_path, small_model)
    for name, value in measured.items():
        assert value == pytest.approx(body["achieved"][name], abs=0.05), name


def test_extreme_body(client, small_model, tmp_path):
    hi = small_model.ranges["height"][1]
    r = client.post("/bodies", json={"measurements": {"height": hi}, "rig": "mixamo"}, headers={"Accept": GLB})
    assert r.status_code == 200, r.text
    assert_valid(r.content)
    achieved = json.loads(r.headers["x-body-achieved"])
    assert achieved["height"] == pytest.approx(hi, abs=0.2)
    measured = _remeasure(r.content, tmp_path, small_model)
    for name, value in measured.items():
        assert value == pytest.approx(achieved[name], abs=0.05), name


def test_id_stable_across_restart(server, body, small_model_dir, tmp_path):
    glb = server.client.get(body["links"]["glb"]).content
    second = LiveServer(small_model_dir, tmp_path / "second.log", cli=True, workers=2)  # `bodies serve`, 2 workers
    try:
        second.wait_ready(workers=2)
        r = second.client.get(body["links"]["self"])
        assert r.status_code == 200 and r.json() == body
        g = second.client.get(body["links"]["glb"])
        assert g.status_code == 200 and g.content == glb
    finally:
        second.stop()


def test_readiness_waits_for_every_worker(small_model_dir, tmp_path):
    """`bodies serve --workers 2`: /readyz turns 200 once both workers have loaded the model and
    stays 200 whichever worker a new connection reaches (it flapped 200/503 for half a second)."""
    server = LiveServer(small_model_dir, tmp_path / "workers.log", cli=True, workers=2)
    try:
        deadline, first = time.monotonic() + 90, None
        while first is None and time.monotonic() < deadline:
            try:
                r = httpx.get(server.url + "/readyz", timeout=5)
            except httpx.TransportError:
                time.sleep(0.02)
                continue
            if r.status_code == 200:
                first = r
            else:
                assert r.status_code == 503 and r.headers["retry-after"] and "loading" in r.json()["detail"], r.text
        assert first is not None, server.log_path.read_text()[-3000:]
        probes = [httpx.get(server.url + "/readyz", timeout=5).status_code for _ in range(100)]  # new connections
        assert probes == [200] * len(probes), probes
        made = [httpx.post(server.url + "/bodies", json={"measurements": {"height": 170.0 + i / 10}}, timeout=30)
                for i in range(10)]
        assert all(m.status_code == 201 for m in made), [m.text for m in made if m.status_code != 201]
    finally:
        server.stop()


def test_readiness_counts_the_live_workers_of_this_server(tmp_path):
    """Spawned children of this process stand in for uvicorn's workers (readiness_child)."""
    context = multiprocessing.get_context("spawn")
    channels = [(context.Queue(), context.Queue()) for _ in range(2)]
    workers = [context.Process(target=readiness_child.worker, args=(str(tmp_path), 2, orders, answers))
               for orders, answers in channels]
    for w in workers:
        w.start()
    (a_orders, a_answers), (b_orders, b_answers) = channels

    def ask() -> int:
        a_orders.put("loading")
        return a_answers.get(timeout=30)

    try:
        a_orders.put("mark")
        assert a_answers.get(timeout=60) == "marked"
        assert ask() == 1  # the other worker is still loading
        b_orders.put("mark")
        assert b_answers.get(timeout=60) == "marked"
        assert ask() == 0
        marker = tmp_path / f"ready-{workers[1].pid}"
        started = marker.read_text()
        marker.write_text("0.0")  # the pid of a process started at another time: not this worker's mark
        assert ask() == 1
        marker.write_text(started)
        (tmp_path / "ready-junk").touch()  # a stray file
        assert ask() == 0
        marker.unlink()
        assert ask() == 1
        workers[1].kill()  # a worker that died, unmarked: a zombie until reaped, no longer waited for
        deadline = time.monotonic() + 30
        while psutil.Process(workers[1].pid).status() != psutil.STATUS_ZOMBIE and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ask() == 0
        workers[1].join()
    finally:
        for (orders, _), w in zip(channels, workers):
            if w.is_alive():
                orders.put("stop")
            w.join(timeout=30)
    assert Siblings(tmp_path, workers=1).loading() == 0  # uvicorn serves a single worker in its own process
    assert Siblings(None, workers=4).loading() == 0  # an app made in-process


def test_serve_without_a_temporary_folder_warns_and_falls_back(monkeypatch, capsys):
    def refuse(**_):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(server_module.tempfile, "mkdtemp", refuse)
    assert server_module._run_dir() is None
    assert "answers for one worker each" in capsys.readouterr().err


def test_metrics(client, body):
    client.get(body["links"]["self"])
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain; version=0.0.4")
    text = r.text
    assert "# TYPE bodies_http_requests_total counter" in text
    assert 'bodies_http_requests_total{method="POST",route="/bodies",status="201"}' in text
    assert 'bodies_http_requests_total{method="GET",route="/bodies/{body_id}",status="200"}' in text
    assert "# TYPE bodies_http_request_duration_seconds histogram" in text
    assert 'bodies_http_request_duration_seconds_bucket{method="POST",route="/bodies",le="+Inf"}' in text
    assert 'bodies_generated_total{solver="refine",format="json"}' in text
    assert "bodies_model_loaded 1" in text
    for line in text.splitlines():
        assert line.startswith("#") or len(line.rsplit(" ", 1)) == 2 and float(line.rsplit(" ", 1)[1]) >= 0


def test_structured_logs(server):
    rid = "log-check-42"
    server.client.get("/healthz", headers={"X-Request-Id": rid})
    time.sleep(0.2)
    entries = []
    for line in server.log_path.read_text().splitlines():
        if line.startswith("{"):
            entries.append(json.loads(line))
    mine = [e for e in entries if e.get("request_id") == rid]
    assert mine and mine[0]["method"] == "GET" and mine[0]["path"] == "/healthz" and mine[0]["status"] == 200
    assert isinstance(mine[0]["latency_ms"], float)
    assert any(e.get("event") == "model_loaded" for e in entries)


# ----------------------------------------------------------------------------- errors

@pytest.mark.parametrize("payload, field, keys", [
    ({"measurements": {"height": 250}}, "measurements.height", {"min", "max", "unit"}),
    ({"measurements": {"weight": 10}}, "measurements.weight", {"min", "max", "unit"}),
    ({"measurements": {"hieght": 180}}, "measurements.hieght", {"allowed"}),
    ({"measurements": {"height": "tall"}}, "measurements.height", set()),
    ({"measurements": {"height": True}}, "measurements.height", set()),
    ({"measurements": [180]}, "measurements", set()),
    ({"rig": "blender"}, "rig", {"allowed"}),
    ({"solver": "magic"}, "solver", {"allowed"}),
    ({"strict": "yes please"}, "strict", set()),
    ({"colour": "red"}, "colour", set()),
    ({"measurements": {"height": 180}, "solver": "forest"}, "measurements", set()),
])
def test_422(client, payload, field, keys):
    p = assert_problem(post(client, payload), 422)
    errors = {e["field"]: e for e in p["errors"]}
    assert field in errors and keys <= set(errors[field]), p
    if "unit" in keys:
        assert errors[field]["unit"] == ("kg" if "weight" in field else "cm")
        assert errors[field]["min"] < errors[field]["max"]
    if field == "measurements.hieght":
        assert "height" in errors[field]["allowed"]
    if field == "rig":
        assert errors[field]["allowed"] == list(RIG_NAMES)


@pytest.mark.parametrize("literal", [b"NaN", b"Infinity", b"-Infinity", b"1e999"])
def test_422_non_finite(client, literal):
    r = client.post("/bodies", content=b'{"measurements": {"height": ' + literal + b"}}",
                    headers={"Content-Type": "application/json"})
    p = assert_problem(r, 422)
    assert p["errors"][0]["field"] == "measurements.height" and "finite" in p["errors"][0]["reason"]


@pytest.mark.parametrize("content", [b'{"measurements": ', b"[" * 30000 + b"]" * 30000, b'{"rig": "\xff"}', b"null",
                                     b'{"measurements": {"height": 1' + b"0" * 400 + b"}}", b""])
def test_422_invalid_json(client, content):
    r = client.post("/bodies", content=content, headers={"Content-Type": "application/json"})
    assert assert_problem(r, 422)["errors"][0]["field"] in ("body", "measurements.height")


def test_never_500_on_junk(client):
    junk = [{"measurements": None}, {"measurements": {"": 1}}, {"measurements": {"height": []}},
            {"measurements": {"height": {"value": 180}}}, {"measurements": {str(i): i for i in range(100)}},
            {"rig": None}, {"strict": None}, {"measurements": {"height": -0.0}}, {"measurements": {"height": 1e308}},
            "just a string", 12, [], {"measurements": {"weight": 80}, "solver": "linear"}]
    for payload in junk:
        r = post(client, payload)
        assert r.status_code in (201, 422), (payload, r.status_code, r.text)
        if r.status_code == 422:
            assert_problem(r, 422)


def test_concurrent_same_request(server):
    from concurrent.futures import ThreadPoolExecutor

    def one(_):
        with httpx.Client(base_url=server.url, timeout=60) as c:
            return c.post("/bodies", json={"measurements": {"height": 165.5, "hip_girth": 100.0}}).json()["id"]

    with ThreadPoolExecutor(4) as pool:
        assert len(set(pool.map(one, range(4)))) == 1


def test_422_strict_unmet(client, small_model):
    lo, hi = small_model.ranges["height"][0], small_model.ranges["weight"][1]
    targets = {"height": lo, "weight": hi, "waist_girth": small_model.ranges["waist_girth"][0]}
    loose = post(client, {"measurements": targets})
    assert loose.status_code == 201 and loose.json()["warnings"]
    p = assert_problem(post(client, {"measurements": targets, "strict": True}), 422)
    assert p["type"] == "/problems/unmet-measurements"
    unmet = {w.split()[0] for w in loose.json()["warnings"]}
    assert all(" moved by " in w and "pooled prior" in w for w in loose.json()["warnings"])
    assert {e["field"] for e in p["errors"]} == {f"measurements.{n}" for n in unmet}
    assert all("residual" in e and e["unit"] in ("cm", "kg") for e in p["errors"])


def test_404(client, body, small_model):
    assert_problem(client.get("/bodies/not-an-id"), 404)
    assert_problem(client.get("/bodies/not-an-id.glb"), 404)
    tampered = body["id"][:-2] + ("A" if body["id"][-2] != "A" else "B") + body["id"][-1]
    assert_problem(client.get(f"/bodies/{tampered}"), 404)
    other = encode_id(canonical_request({"height": 180.0}, "game_engine", "refine", False, "0000000000000000"))
    p = assert_problem(client.get(f"/bodies/{other}"), 404)
    assert "0000000000000000" in p["detail"]
    assert_problem(client.get("/no/such/route"), 404)
    r = client.delete("/bodies")
    assert_problem(r, 405)
    assert "POST" in r.headers["allow"]


def test_406(client, body):
    p = assert_problem(post(client, {"measurements": {"height": 170}}, Accept="text/html"), 406)
    assert p["errors"][0]["allowed"] == ["application/json", GLB]
    assert_problem(client.get(body["links"]["glb"], headers={"Accept": "application/json"}), 406)
    assert_problem(client.get(body["links"]["self"], headers={"Accept": "image/png, */*;q=0"}), 406)
    assert post(client, {}, Accept="*/*").status_code == 201
    assert post(client, {}, Accept="model/*").headers["content-type"] == GLB


def test_413(client, server):
    big = b'{"measurements": {}, "pad": "' + b"x" * (MAX_BODY_BYTES + 10) + b'"}'
    r = client.post("/bodies", content=big, headers={"Content-Type": "application/json"})
    assert assert_problem(r, 413)["errors"][0]["max"] == MAX_BODY_BYTES

    def chunks():  # no Content-Length: the limit holds while reading
        for _ in range(20):
            yield b" " * 8192

    with httpx.Client(base_url=server.url, timeout=30) as fresh:
        r = fresh.post("/bodies", content=chunks(), headers={"Content-Type": "application/json"})
    assert_problem(r, 413)


def test_415(client):
    r = client.post("/bodies", content=b'{"measurements": {}}', headers={"Content-Type": "text/plain"})
    assert assert_problem(r, 415)["errors"][0]["allowed"] == ["application/json"]
    r = client.post("/bodies", data={"height": "180"})  # a form
    assert_problem(r, 415)


def test_rig_query_422(client, body):
    p = assert_problem(client.get(body["links"]["glb"], params={"rig": "nope"}), 422)
    assert p["errors"][0]["field"] == "rig" and p["errors"][0]["allowed"] == list(RIG_NAMES)


# ----------------------------------------------------------------------------- in-process units

def test_body_id_round_trip_and_canonical():
    a = canonical_request({"weight": 80, "height": 180.00001}, "mixamo", "refine", True, "v1")
    assert list(a["m"]) == ["height", "weight"] and a["m"]["height"] == 180.0
    body_id = encode_id(a)
    assert decode_id(body_id) == a
    assert "." not in body_id and "/" not in body_id and "=" not in body_id
    assert encode_id(canonical_request({"height": 180, "weight": 80.0}, "mixamo", "refine", True, "v1")) == body_id
    for bad in ("", "x" * 13, body_id[:-1], body_id[:12] + "!" + body_id[13:], "0" * 12 + body_id[12:]):
        with pytest.raises(ValueError):
            decode_id(bad)


def test_ids_without_sex_and_age_are_unchanged():
    """Ids minted before sex and age existed keep decoding to the same canonical request."""
    old = {"m": {"height": 180.0}, "r": "game_engine", "s": "refine", "t": False, "v": "v1"}
    assert canonical_request({"height": 180}, "game_engine", "refine", False, "v1") == old
    sexed = canonical_request({"height": 180}, "game_engine", "refine", False, "v1", "female", 35.00001)
    assert sexed == {**old, "sex": "female", "age": 35.0}
    assert decode_id(encode_id(sexed)) == sexed and encode_id(sexed) != encode_id(old)


def test_sex_and_age(client, small_model):
    """`sex` and `age` condition the body, are echoed, and travel in the id."""
    measurements = {"height": 170.0, "weight": 70.0}
    pooled = post(client, {"measurements": measurements}).json()
    assert pooled["sex"] is None and pooled["age"] is None and pooled["plausibility"]["prior"] == "pooled"
    bodies = {}
    for sex in ("female", "male"):
        r = post(client, {"measurements": measurements, "sex": sex, "age": 30})
        assert r.status_code == 201, r.text
        body = r.json()
        assert body["sex"] == sex and body["age"] == 30.0 and body["plausibility"]["prior"] == sex
        assert all(abs(body["residuals"][n]) < TOLERANCE[small_model.measurements[n].unit] for n in measurements)
        assert decode_id(body["id"])["sex"] == sex and client.get(body["links"]["self"]).json() == body
        bodies[sex] = body
    assert len({pooled["id"], bodies["female"]["id"], bodies["male"]["id"]}) == 3
    assert bodies["female"]["achieved"]["hip_girth"] != bodies["male"]["achieved"]["hip_girth"]
    sex_only = post(client, {"measurements": measurements, "sex": "male"}).json()
    assert sex_only["age"] is None and sex_only["achieved"] != bodies["male"]["achieved"]


@pytest.mark.parametrize("payload,field,keys", [
    ({"age": 12}, "age", {"min": 18.0, "max": 90.0, "unit": "years"}),
    ({"age": 95.5}, "age", {"min": 18.0, "max": 90.0, "unit": "years"}),
    ({"sex": "other"}, "sex", {"allowed": ["female", "male"]}),
    ({"age": "old"}, "age", {}),
])
def test_422_sex_and_age(client, payload, field, keys):
    p = assert_problem(post(client, {"measurements": {"height": 170.0}, **payload}), 422)
    (error,) = [e for e in p["errors"] if e["field"] == field]
    assert keys.items() <= error.items()


def _asgi_get(app, path: str) -> httpx.Response:
    """One request to the app in-process (no server, no lifespan)."""
    import asyncio

    async def go():
        transport = httpx.ASGITransport(app=app, raise_app_exceptions=False)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as c:
            return await c.get(path)

    return asyncio.run(go())


def test_unexpected_error_is_problem_500(tmp_path):
    app = create_app(Settings(data=tmp_path), bodies=BodyService(None))  # no model configured

    @app.get("/boom")
    def boom():
        raise RuntimeError("kaput")

    p = assert_problem(_asgi_get(app, "/boom"), 500)
    assert p["request_id"] in p["detail"] and "kaput" not in p["detail"]
    assert_problem(_asgi_get(app, "/readyz"), 503)  # no model configured
    assert_problem(_asgi_get(app, "/model"), 503)
    assert_problem(_asgi_get(app, "/bodies/x"), 404)


def test_broken_model_not_ready(tmp_path):
    (tmp_path / "manifest.json").write_text("{}")
    app = create_app(Settings(model=tmp_path, data=tmp_path / "data"))
    app.state.bodies.load()  # what the startup thread runs
    p = assert_problem(_asgi_get(app, "/readyz"), 503)
    assert "failed to load" in p["detail"]
    assert _asgi_get(app, "/healthz").status_code == 200
    assert "bodies_model_loaded 0" in _asgi_get(app, "/metrics").text


def test_serve_refuses_missing_manifest(tmp_path, capsys):
    from service.api.server import serve

    assert serve("127.0.0.1", free_port(), 1, tmp_path) == 2
    assert "no manifest.json" in capsys.readouterr().err
    assert serve("127.0.0.1", free_port(), 1, tmp_path / "absent") == 2
    r = subprocess.run([sys.executable, "-m", "service", "serve", "--model", str(tmp_path)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "manifest" in r.stderr


def test_method_not_allowed_lists_every_method_of_the_path(client):
    """Schemathesis found Starlette's 405 naming only the first route's methods."""
    r = client.request("OPTIONS", "/jobs/" + "0" * 32)
    assert r.status_code == 405
    assert {"GET", "DELETE"} <= {m.strip() for m in r.headers["allow"].split(",")}


def test_strict_must_be_a_boolean(client):
    r = client.post("/bodies", json={"measurements": {"height": 170.0}, "strict": 0})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "strict"


def test_unknown_methods_do_not_grow_the_metrics(server):
    """Methods the HTTP parser accepts but no route knows (WebDAV's, say) share one label."""
    for method in ("PROPFIND", "MKCOL", "LOCK"):
        assert server.client.request(method, "/healthz").status_code == 405
    text = server.client.get("/metrics").text
    assert "PROPFIND" not in text and "MKCOL" not in text and 'method="OTHER"' in text


def test_head_answers_like_get_without_a_body(server, body):
    get = server.client.get(body["links"]["glb"])
    head = server.client.head(body["links"]["glb"])
    assert head.status_code == 200 and head.content == b""
    assert head.headers["etag"] == get.headers["etag"]
    assert head.headers["content-length"] == str(len(get.content))
    cached = server.client.head(body["links"]["glb"], headers={"If-None-Match": get.headers["etag"]})
    assert cached.status_code == 304
