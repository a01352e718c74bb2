"""`POST /bodies:batch` on a real server: one NDJSON line per item in order, each body exactly what
`POST /bodies` answers (same id, same measurements), refused items as problem lines that leave
the others alone, envelope errors as one problem, the GLBs fetchable by id."""

from __future__ import annotations

import json

import pytest
from gltf_validator import assert_valid
from live_server import LiveServer

from service.api.schemas import MAX_BATCH

PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def server(small_model_dir, tmp_path_factory):
    with LiveServer(small_model_dir, tmp_path_factory.mktemp("batch") / "server.log") as srv:
        yield srv


def lines(r) -> list[dict]:
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/x-ndjson"
    assert r.text.endswith("\n")
    return [json.loads(line) for line in r.text.splitlines()]


def test_batch_lines_match_single_requests(server, small_model):
    lo, hi = small_model.ranges["height"]
    items = [{"measurements": {"height": lo + (hi - lo) * i / 80, "weight": 70.0 + i % 7}} for i in range(80)]
    items[3] = {"measurements": {"height": hi + 50}}  # outside the range: a problem line
    items[5] = {"measurements": {"height": 170.0}, "sex": "female", "age": 40, "rig": "mixamo"}
    got = lines(server.client.post("/bodies:batch", json={"bodies": items}))
    assert [line["index"] for line in got] == list(range(len(items)))  # in order
    problem = got[3]["problem"]
    assert "body" not in got[3] and problem["status"] == 422
    assert problem["errors"][0]["field"] == "measurements.height" and problem["errors"][0]["max"] == hi
    for i in (0, 5, 79):
        single = server.client.post("/bodies", json=items[i])
        assert single.status_code == 201, single.text
        assert got[i]["body"] == single.json()
    glb = server.client.get(got[5]["body"]["links"]["glb"])
    assert glb.status_code == 200 and glb.headers["content-type"] == "model/gltf-binary"
    assert_valid(glb.content)


def test_batch_envelope_errors(server):
    r = server.client.post("/bodies:batch", json={"bodies": [{}] * (MAX_BATCH + 1)})
    assert r.status_code == 422 and r.headers["content-type"].startswith(PROBLEM)
    assert r.json()["errors"][0]["field"] == "bodies"
    r = server.client.post("/bodies:batch", json={"bodies": [{"measurements": {"height": "tall"}}]})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "bodies.0.measurements.height"
    r = server.client.post("/bodies:batch", content=b"height=170", headers={"content-type": "text/plain"})
    assert r.status_code == 415
    big = json.dumps({"bodies": [{"measurements": {"height": 170.0}}] * 1000}).encode() + b" " * (1 << 20)
    r = server.client.post("/bodies:batch", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["errors"][0]["max"] == 1 << 20


def test_batch_of_the_maximum_size(server):
    items = [{"measurements": {"height": 150.0 + i * 0.04}} for i in range(MAX_BATCH)]
    got = lines(server.client.post("/bodies:batch", json={"bodies": items}))
    assert len(got) == MAX_BATCH and all("body" in line for line in got)
    assert len({line["body"]["id"] for line in got}) == MAX_BATCH
