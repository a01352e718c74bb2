"""The HTTP edge on a real `bodies serve` (uvicorn with the edge protocol) on loopback: trickling
clients are cut off while others are served, slow bodies get a 408, unparsable requests and the
connection cap answer problem+json, and API keys guard the live server.

Settings: header timeout 1 s, body timeout 2 s, at most 150 connections, one API key.
"""

from __future__ import annotations

import json
import socket
import threading
import time

import httpx
import pytest
from live_server import LiveServer

KEY = "edge-test-key"
HEADER_S, BODY_S, CAP = 1.0, 2.0, 150
TRICKLERS = 100


@pytest.fixture(scope="module")
def server(small_model_dir, tmp_path_factory):
    base = tmp_path_factory.mktemp("edge")
    env = {"BODIES_DATA": str(base / "data"), "BODIES_HEADER_TIMEOUT": str(HEADER_S),
           "BODIES_BODY_TIMEOUT": str(BODY_S), "BODIES_MAX_CONNECTIONS": str(CAP), "BODIES_API_KEYS": KEY,
           "BODIES_ANIMATION_WORKERS": "1"}
    with LiveServer(small_model_dir, base / "server.log", cli=True, env=env) as srv:
        yield srv


def connect(server) -> socket.socket:
    return socket.create_connection(("127.0.0.1", server.port), timeout=10)


def read_all(sock: socket.socket) -> bytes:
    chunks = []
    while chunk := sock.recv(65536):
        chunks.append(chunk)
    return b"".join(chunks)


def problem_of(raw: bytes) -> tuple[int, dict, bytes]:
    head, _, body = raw.partition(b"\r\n\r\n")
    assert b"content-type: application/problem+json" in head.lower(), raw[:500]
    return int(head.split()[1]), json.loads(body), head


def trickle(server, results: list, index: int) -> None:
    """Send a request line and then one header byte every 0.2 s; record when the server hung up."""
    sock = connect(server)
    start = time.monotonic()
    try:
        sock.sendall(b"GET /model HTTP/1.1\r\nHost: x\r\n")
        for _ in range(60):
            sock.sendall(b"X")
            time.sleep(0.2)
        results[index] = ("held", time.monotonic() - start, b"")
    except OSError:
        results[index] = ("cut", time.monotonic() - start, b"")
    finally:
        sock.close()


def test_trickling_clients_are_cut_off_while_others_are_served(server):
    results: list = [None] * TRICKLERS
    threads = [threading.Thread(target=trickle, args=(server, results, i)) for i in range(TRICKLERS)]
    for t in threads:
        t.start()
    time.sleep(0.3)
    latencies = []
    with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {KEY}"}, timeout=10) as client:
        for _ in range(20):
            t0 = time.monotonic()
            assert client.get("/model").status_code == 200
            latencies.append(time.monotonic() - t0)
    for t in threads:
        t.join(30)
    assert all(r is not None and r[0] == "cut" for r in results), results
    held = sorted(r[1] for r in results)
    assert held[-1] < HEADER_S + 3, f"trickling clients held up to {held[-1]:.1f} s"
    assert max(latencies) < 2.0, f"others were served meanwhile (slowest {max(latencies):.2f} s)"


def test_headers_timeout_answers_408(server):
    sock = connect(server)
    sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # never finished
    t0 = time.monotonic()
    status, problem, _ = problem_of(read_all(sock))
    assert status == 408 and problem["type"] == "/problems/request-timeout"
    assert HEADER_S * 0.8 < time.monotonic() - t0 < HEADER_S + 2


def test_slow_body_answers_408(server):
    sock = connect(server)
    sock.sendall(b"POST /bodies HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer " + KEY.encode() +
                 b"\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{\"measu")
    t0 = time.monotonic()
    status, problem, _ = problem_of(read_all(sock))
    assert status == 408 and problem["errors"][0]["field"] == "body"
    assert BODY_S * 0.8 < time.monotonic() - t0 < BODY_S + 2


def test_unparsable_requests_answer_problem_json(server):
    for raw in (b"GARBAGE\r\n\r\n", b"GET /healthz HTTP/1.1\r\nHost: x\r\nIf-None-Match: \"a\x01b\"\r\n\r\n"):
        sock = connect(server)
        sock.sendall(raw)
        status, problem, _ = problem_of(read_all(sock))
        assert status == 400 and problem["type"] == "/problems/bad-request", problem


def test_connection_cap_answers_503(server):
    socks = [connect(server) for _ in range(CAP)]
    try:
        time.sleep(0.2)
        extra = connect(server)
        status, problem, head = problem_of(read_all(extra))
        assert status == 503 and problem["type"] == "/problems/overloaded" and b"retry-after: 1" in head.lower()
    finally:
        for s in socks:
            s.close()
    time.sleep(HEADER_S + 0.5)
    assert httpx.get(server.url + "/healthz").status_code == 200


def test_keys_guard_the_live_server(server):
    assert httpx.get(server.url + "/readyz").status_code == 200
    r = httpx.get(server.url + "/model")
    assert r.status_code == 401 and r.headers["content-type"].startswith("application/problem+json")
    assert httpx.get(server.url + "/model", headers={"Authorization": f"Bearer {KEY}"}).status_code == 200


def test_writes_of_one_loop_turn_leave_as_one():
    """A response's head and body (written in one event-loop turn) reach the socket in one
    `writelines`; `close` sends what is pending before closing; nothing is written once closing."""
    import asyncio

    from service.api.edge import CoalescingTransport

    class Recorder:
        def __init__(self):
            self.sent, self.closed = [], False

        def writelines(self, pieces):
            self.sent.append(list(pieces))

        def is_closing(self):
            return self.closed

        def close(self):
            self.closed = True

        def get_extra_info(self, name):
            return ("127.0.0.1", 1) if name == "peername" else None

    async def scenario():
        raw = Recorder()
        transport = CoalescingTransport(raw, asyncio.get_running_loop())
        transport.write(b"HTTP/1.1 200 OK\r\n\r\n")
        transport.write(b"{}")
        assert raw.sent == []  # not before the turn ends
        await asyncio.sleep(0)
        assert raw.sent == [[b"HTTP/1.1 200 OK\r\n\r\n", b"{}"]]
        transport.write(b"last")
        transport.close()
        assert raw.sent[-1] == [b"last"] and raw.closed
        transport.write(b"late")
        await asyncio.sleep(0)
        assert raw.sent[-1] == [b"last"]
        assert transport.get_extra_info("peername") == ("127.0.0.1", 1)

    asyncio.run(scenario())
