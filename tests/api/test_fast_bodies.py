"""The pre-routing fast path of `POST /bodies` answers exactly as the FastAPI route: same status,
headers and bytes for every kind of request (in-process, one loaded body service, the app built
with and without the fast path), and it leaves to the route what the route must answer."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from starlette.datastructures import Headers

from service.api import fast_bodies
from service.api.app import create_app
from service.api.body_service import BodyService
from service.settings import Settings

GLB = "model/gltf-binary"
JSON_TYPE = {"content-type": "application/json"}
REQUESTS = [  # (raw body, extra headers)
    (b'{"measurements": {"height": 180, "weight": 80}}', {}),
    (b'{"measurements": {"height": 180, "weight": 80}}', {"accept": GLB}),
    (b'{"measurements": {"height": 165, "weight": 62}, "sex": "female", "age": 35}', {"accept": GLB}),
    (b'{"measurements": {"height": 172, "weight": 70}, "rig": "mixamo"}', {"accept": f"{GLB}, */*;q=0.1"}),
    (b'{"measurements": {"height": 160, "weight": 140}, "strict": true}', {}),  # unmet: 422
    (b'{"measurements": {"height": 300}}', {}),  # out of range: 422
    (b'{"measurements": {"height": 170}, "solver": "forest"}', {}),  # forest needs more: 422
    (b'{"measurements": {"height": "tall"}}', {}),  # schema: 422 by the route
    (b'{"measurements": {"wingspan": 170}}', {}),  # unknown measurement
    (b'{"measurements": {"height": NaN}}', {}),
    (b'{"measurements": {"height": 180}', {}),  # syntax error
    (b'{}', {"accept": GLB}),  # the mean body
    (b'{"measurements": {"height": 180}}', {"accept": "text/html"}),  # 406
    (b'{"measurements": {"height": 180}}', {"content-type": "text/plain"}),  # 415
]
VOLATILE = {"x-request-id", "date"}


@pytest.fixture(scope="module")
def clients(small_model_dir, tmp_path_factory):
    bodies = BodyService(small_model_dir)
    bodies.load()
    made = {}
    for fast in (True, False):
        settings = Settings(model=small_model_dir, data=tmp_path_factory.mktemp(f"fast-{fast}"), quota_rate=0)
        made[fast] = TestClient(create_app(settings, bodies=bodies, fast_path=fast), raise_server_exceptions=False)
    yield made
    for client in made.values():
        client.close()


def _answer(client: TestClient, raw: bytes, headers: dict):
    r = client.post("/bodies", content=raw, headers={**JSON_TYPE, **headers})
    kept = {k: v for k, v in r.headers.items() if k not in VOLATILE}
    body = r.content
    if r.headers.get("content-type", "").startswith("application/problem+json"):
        problem = r.json()
        problem.pop("request_id")
        body = problem
    return r.status_code, kept, body


@pytest.mark.parametrize("raw, headers", REQUESTS)
def test_fast_path_answers_as_the_route(clients, raw, headers):
    assert _answer(clients[True], raw, headers) == _answer(clients[False], raw, headers)


def _scope(query: bytes = b"") -> dict:
    return {"type": "http", "method": "POST", "path": "/bodies", "query_string": query, "request_id": "r1"}


def test_fast_path_takes_only_well_formed_requests(small_model_dir):
    bodies = BodyService(small_model_dir)
    ok = b'{"measurements": {"height": 180, "weight": 80}}'
    json_headers = Headers({"content-type": "application/json", "accept": GLB})
    assert fast_bodies.answer(bodies, _scope(), ok, json_headers) is None  # model not loaded yet: the route's 503
    bodies.load()
    assert fast_bodies.answer(bodies, _scope(), ok, json_headers).status_code == 200
    assert fast_bodies.answer(bodies, _scope(), ok, Headers({"content-type": "application/json"})).status_code == 201
    refused = fast_bodies.answer(bodies, _scope(), b'{"measurements": {"height": 300}}', json_headers)
    assert refused.status_code == 422 and refused.media_type == "application/problem+json"
    for scope, raw, headers in [(_scope(b"x=1"), ok, json_headers),
                                (_scope(), b'{"measurements": {"height": "tall"}}', json_headers),
                                (_scope(), ok, Headers({"content-type": "text/plain"})),
                                (_scope(), ok, Headers({"content-type": "application/json", "accept": "text/html"}))]:
        assert fast_bodies.answer(bodies, scope, raw, headers) is None
