"""The compose stack's shape on loopback: two `bodies serve` replicas sharing one PostgreSQL job
store and one data folder, with API keys. A job made through one replica is seen, owned and
served through the other (each replica's workers claim from the one queue)."""

from __future__ import annotations

import json
import time

import pytest
from live_server import LiveServer
from postgres_server import postgres

KEY, OTHER = "replica-key-a", "replica-key-b"


@pytest.mark.slow
def test_two_replicas_share_jobs_and_results(small_model_dir, tmp_path):
    with postgres() as url:
        env = {"BODIES_JOB_STORE": url, "BODIES_DATA": str(tmp_path / "shared"), "BODIES_API_KEYS": f"{KEY},{OTHER}",
               "BODIES_ANIMATION_WORKERS": "1"}
        with LiveServer(small_model_dir, tmp_path / "a.log", cli=True, env=env) as a, \
                LiveServer(small_model_dir, tmp_path / "b.log", cli=True, env=env) as b:
            mine, theirs = {"Authorization": f"Bearer {KEY}"}, {"Authorization": f"Bearer {OTHER}"}
            body = a.client.post("/bodies", json={"measurements": {"height": 172}}, headers=mine).json()["id"]
            jobs = [a.client.post(f"/bodies/{body}/animations", json={"clip": clip}, headers=mine).json()["job_id"]
                    for clip in ("walk", "idle")]
            deadline = time.monotonic() + 120
            states = {}
            while time.monotonic() < deadline:
                states = {j: b.client.get(f"/jobs/{j}", headers=mine).json()["status"] for j in jobs}
                if all(s in ("done", "failed") for s in states.values()):
                    break
                time.sleep(0.2)
            assert set(states.values()) == {"done"}, states
            for replica in (a, b):
                r = replica.client.get(f"/animations/{jobs[0]}.glb", headers=mine)
                assert r.status_code == 200 and r.content[:4] == b"glTF"
                assert replica.client.get(f"/jobs/{jobs[0]}", headers=theirs).status_code == 404
            lines = ((tmp_path / "a.log").read_text() + (tmp_path / "b.log").read_text()).splitlines()
            events = [json.loads(line).get("event") for line in lines if line.startswith("{")]
            assert events.count("job_done") == 2


def test_two_processes_enforce_one_request_rate(small_model_dir, tmp_path):
    """Two API processes on one data folder (as `--workers 2` or two replicas of one host): a
    client alternating between them gets one `BODIES_QUOTA_RATE`, not one per process."""
    rate = 10
    env = {"BODIES_DATA": str(tmp_path / "shared"), "BODIES_API_KEYS": f"{KEY},{OTHER}", "BODIES_QUOTA_RATE": str(rate),
           "BODIES_ANIMATION_WORKERS": "1"}
    mine = {"Authorization": f"Bearer {KEY}"}
    with LiveServer(small_model_dir, tmp_path / "a.log", env=env) as a, \
            LiveServer(small_model_dir, tmp_path / "b.log", env=env) as b:
        for server in (a, b):  # the connection, the route, the rate store: warm (under another key's quota)
            assert server.client.get("/clips", headers={"Authorization": f"Bearer {OTHER}"}).status_code == 200
        codes: dict[str, list[int]] = {"a": [], "b": []}
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            for name, server in (("a", a), ("b", b)):
                codes[name].append(server.client.get("/clips", headers=mine).status_code)
        elapsed = time.monotonic() - t0
    allowed = sum(c.count(200) for c in codes.values())
    expected = 2 * rate + rate * elapsed  # the burst, then the rate
    assert all(200 in c and 429 in c for c in codes.values()), "both processes answered and refused"
    assert set(codes["a"] + codes["b"]) == {200, 429}
    assert expected - 3 <= allowed <= expected + 2, f"{allowed} allowed in {elapsed:.2f} s; one rate allows {expected:.0f}"
