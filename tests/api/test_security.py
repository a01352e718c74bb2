"""API keys, job ownership, CORS and the request-rate quota, on the app in-process (`TestClient`;
the body service over the small model and a job manager with a quick stand-in work injected).

Keys: two plain ones (`BODIES_API_KEYS`) and one hashed in a keys file; `/metrics` has its own key.
"""

from __future__ import annotations

import hashlib

import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.api.body_service import BodyService
from service.api.deps import get_bodies, get_jobs
from service.api.security import KeyRing, read_keys_file
from service.jobs.manager import JobManager
from service.settings import Settings

PROBLEM = "application/problem+json"
KEY_A, KEY_B, KEY_FILE, METRICS = "alpha-key-0123", "bravo-key-4567", "file-key-89ab", "metrics-key-cdef"
ORIGIN = "https://studio.example"


def quick_work(vertices, rig, bvh, options, progress=None):
    """A stand-in animation: the point here is who may see it, not what it holds."""
    return {"data": b"glTF-stand-in:" + bvh[:16], "media_type": "model/gltf-binary", "frames": 1, "fps": options.fps,
            "duration_s": 0.0, "mapping": {}}


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture(scope="module")
def app_parts(small_model_dir, tmp_path_factory):
    base = tmp_path_factory.mktemp("security")
    keys_file = base / "keys.txt"
    keys_file.write_text(f"# ci key\nci-runner:{hashlib.sha256(KEY_FILE.encode()).hexdigest()}\n")
    settings = Settings(model=small_model_dir, data=base / "data", api_keys=f"{KEY_A},{KEY_B}",
                        api_keys_file=keys_file, metrics_key=METRICS, cors_origins=ORIGIN, quota_rate=0)
    app = create_app(settings)
    bodies = BodyService(small_model_dir, app.state.metrics)
    bodies.load()
    jobs = JobManager(base / "jobs", workers=1, work=quick_work, poll_s=0.05)
    app.dependency_overrides.update({get_bodies: lambda: bodies, get_jobs: lambda: jobs})
    client = TestClient(app, raise_server_exceptions=False)
    yield client, jobs
    client.close()
    jobs.close()


@pytest.fixture(scope="module")
def client(app_parts) -> TestClient:
    return app_parts[0]


@pytest.fixture(scope="module")
def body_id(client) -> str:
    r = client.post("/bodies", json={"measurements": {"height": 175.0}}, headers=auth(KEY_A))
    assert r.status_code == 201, r.text
    return r.json()["id"]


def assert_401(r, reason: str) -> None:
    assert r.status_code == 401 and r.headers["content-type"].startswith(PROBLEM), r.text
    assert r.headers["www-authenticate"].startswith("Bearer")
    p = r.json()
    assert p["type"] == "/problems/unauthorized" and p["errors"] == [{"field": "Authorization", "reason": reason}]


def test_every_route_but_the_public_ones_needs_a_key(client):
    for path in ("/healthz", "/readyz", "/studio", "/openapi.json"):
        assert client.get(path).status_code == 200, path
    assert_401(client.get("/model"), "missing")
    assert_401(client.get("/model", headers=auth("wrong")), "not a valid key")
    assert_401(client.get("/model", headers={"Authorization": f"Basic {KEY_A}"}), "missing")
    assert_401(client.post("/bodies", json={"measurements": {}}), "missing")
    assert_401(client.get(f"/jobs/{'0' * 32}"), "missing")
    assert_401(client.delete(f"/jobs/{'0' * 32}"), "missing")
    for key in (KEY_A, KEY_B, KEY_FILE):
        assert client.get("/model", headers=auth(key)).status_code == 200, key


def test_the_documented_security_is_what_the_guard_does(client):
    """Each operation of the OpenAPI document, called without a key: 401 exactly where it says
    `bearerAuth` is required (path parameters filled with well-formed placeholders)."""
    for method, path, url, op in _placeholder_urls(client.get("/openapi.json").json()["paths"]):
        r = client.request(method.upper(), url)
        assert (r.status_code == 401) == bool(op["security"]), (method, path, r.status_code)


def _placeholder_urls(paths: dict):
    """(method, path, url, operation) of every documented operation, path parameters well-formed."""
    for path, item in paths.items():
        url = path.replace("{body_id}", "0" * 32).replace("{job_id}", "0" * 32).replace("{anim_id}", "0" * 32)
        url = url.replace("{rig_id}", "0" * 32).replace("{clip_id}", "walk")
        for method, op in item.items():
            yield method, path, url, op


def test_the_documented_rate_limit_is_what_the_guard_does(small_model_dir, tmp_path):
    """With the rate spent, each documented operation answers the rate quota's 429 exactly where its
    document lists a 429, with `Retry-After` documented there too; probes and metrics never."""
    app = create_app(Settings(model=small_model_dir, data=tmp_path, api_keys=KEY_A, quota_rate=0.01))
    c = TestClient(app, raise_server_exceptions=False)
    document = c.get("/openapi.json", headers=auth(KEY_A)).json()
    shared = document["components"]["responses"]
    c.get("/clips", headers=auth(KEY_A))  # spends the burst (at most one request at this rate)
    for method, path, url, op in _placeholder_urls(document["paths"]):
        r = c.request(method.upper(), url, headers=auth(KEY_A))
        documented = op["responses"].get("429")
        limited = r.status_code == 429 and r.json()["type"] == "/problems/rate-limited"
        assert limited == (documented is not None), (method, path, r.status_code)
        if documented is not None:
            documented = shared[documented["$ref"].rsplit("/", 1)[1]] if "$ref" in documented else documented
            assert "Retry-After" in documented["headers"] and "rate-limited" in documented["description"], path


def test_metrics_takes_its_own_key(client):
    assert_401(client.get("/metrics"), "missing")
    assert_401(client.get("/metrics", headers=auth(KEY_A)), "not a valid key")
    r = client.get("/metrics", headers=auth(METRICS))
    assert r.status_code == 200 and "bodies_http_requests_total" in r.text
    assert_401(client.get("/model", headers=auth(METRICS)), "not a valid key")


def test_jobs_belong_to_their_key(client, app_parts, body_id):
    jobs = app_parts[1]
    url = f"/bodies/{body_id}/animations"
    r = client.post(url, json={"clip": "walk"}, headers=auth(KEY_A))
    assert r.status_code == 202, r.text
    mine = r.json()["job_id"]
    assert jobs.wait(mine).state == "done"
    for method, path in (("GET", f"/jobs/{mine}"), ("DELETE", f"/jobs/{mine}"), ("GET", f"/animations/{mine}.glb")):
        r = client.request(method, path, headers=auth(KEY_B))
        assert r.status_code == 404 and r.headers["content-type"].startswith(PROBLEM), (method, path, r.text)
        assert client.request(method, path, headers=auth(KEY_A)).status_code in (200, 409), (method, path)
    # The same request by another key: a job of its own (another id), done at once from the shared result.
    theirs = client.post(url, json={"clip": "walk"}, headers=auth(KEY_B))
    assert theirs.status_code == 200 and theirs.json()["status"] == "done"
    other = theirs.json()["job_id"]
    assert other != mine and jobs.get(other).client != jobs.get(mine).client
    a = client.get(f"/animations/{mine}.glb", headers=auth(KEY_A))
    b = client.get(f"/animations/{other}.glb", headers=auth(KEY_B))
    assert a.status_code == b.status_code == 200 and a.content == b.content
    assert client.post(url, json={"clip": "walk"}, headers=auth(KEY_A)).json()["job_id"] == mine, "a key's own job"


def test_job_ids_are_not_derived_from_the_request(client, app_parts, body_id):
    url = f"/bodies/{body_id}/animations"
    first = client.post(url, json={"clip": "idle", "fps": 12}, headers=auth(KEY_FILE)).json()["job_id"]
    app_parts[1].wait(first)
    assert client.delete(f"/jobs/{first}", headers=auth(KEY_FILE)).status_code == 409  # done: not cancellable
    again = client.post(url, json={"clip": "idle", "fps": 24}, headers=auth(KEY_FILE)).json()["job_id"]
    assert len({first, again}) == 2 and all(len(j) == 32 for j in (first, again))


def test_cors_preflight_and_headers(client):
    pre = client.options("/bodies", headers={"Origin": ORIGIN, "Access-Control-Request-Method": "POST",
                                             "Access-Control-Request-Headers": "authorization,content-type"})
    assert pre.status_code == 200, pre.text
    assert pre.headers["access-control-allow-origin"] == ORIGIN
    assert "POST" in pre.headers["access-control-allow-methods"]
    assert "authorization" in pre.headers["access-control-allow-headers"].lower()
    r = client.get("/model", headers={"Origin": ORIGIN, **auth(KEY_A)})
    assert r.headers["access-control-allow-origin"] == ORIGIN
    assert "X-Request-Id" in r.headers["access-control-expose-headers"]
    denied = client.get("/model", headers={"Origin": ORIGIN})  # a 401 the browser app can read
    assert denied.status_code == 401 and denied.headers["access-control-allow-origin"] == ORIGIN
    other = client.get("/model", headers={"Origin": "https://evil.example", **auth(KEY_A)})
    assert "access-control-allow-origin" not in other.headers


def test_no_keys_no_cors_by_default(small_model_dir, tmp_path):
    c = TestClient(create_app(Settings(model=small_model_dir, data=tmp_path)), raise_server_exceptions=False)
    assert c.get("/metrics").status_code == 200
    r = c.options("/bodies", headers={"Origin": ORIGIN, "Access-Control-Request-Method": "POST"})
    assert "access-control-allow-origin" not in r.headers


def test_keys_file_errors_name_the_line(tmp_path):
    bad = tmp_path / "keys"
    bad.write_text(f"good:{'a' * 64}\nno-digest-here\n")
    with pytest.raises(ValueError, match=r"keys:2"):
        read_keys_file(bad)
    ring = KeyRing.from_settings(Settings(api_keys="k1"))
    assert ring.principal("k1") == f"key-{hashlib.sha256(b'k1').hexdigest()[:12]}" and ring.principal("k2") is None
    assert not KeyRing.from_settings(Settings()).enabled


def test_rate_quota_answers_429_with_retry_after(small_model_dir, tmp_path):
    app = create_app(Settings(model=small_model_dir, data=tmp_path, api_keys=f"{KEY_A},{KEY_B}", quota_rate=2))
    c = TestClient(app, raise_server_exceptions=False)
    codes = [c.get("/clips", headers=auth(KEY_A)).status_code for _ in range(6)]
    assert codes[:4] == [200] * 4 and 429 in codes[4:], codes
    r = c.get("/clips", headers=auth(KEY_A))
    assert r.status_code == 429 and r.json()["type"] == "/problems/rate-limited" and int(r.headers["retry-after"]) >= 1
    assert c.get("/clips", headers=auth(KEY_B)).status_code == 200, "another key is not limited"
    assert all(c.get("/healthz").status_code == 200 for _ in range(10)), "probes are never limited"


def test_rate_quota_lets_requests_through_when_its_database_fails(small_model_dir, tmp_path, caplog):
    (tmp_path / "rates.sqlite3").mkdir()  # not a database: every count fails
    app = create_app(Settings(model=small_model_dir, data=tmp_path, api_keys=KEY_A, quota_rate=1))
    c = TestClient(app, raise_server_exceptions=False)
    assert [c.get("/clips", headers=auth(KEY_A)).status_code for _ in range(4)] == [200] * 4
    assert "rate_store_error" in caplog.text or any("rate store error" in r.message for r in caplog.records)
