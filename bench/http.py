"""HTTP benchmark (section `http`): real uvicorn servers on loopback, as a client sees them.

Every latency run asks for bodies no earlier request asked for (`fresh_bodies`: a seeded stream
of distinct height/weight pairs, a new seed per run), so no run is helped by the server's caches;
the one cache-hit run repeats a single body and says so in its name. Two clients: a hand-rolled
keep-alive socket (`_Connection`: the least client cost, so the figure is the server's) and httpx
with keep-alive (what a Python client pays). Each figure: median, p90, p99 and n.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

GLB_ACCEPT = "model/gltf-binary"
BATCH = 1000  # bodies per batch request


def stats(seconds: list[float]) -> dict:
    ms = np.asarray(seconds) * 1e3
    return {"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
            "p99_ms": float(np.percentile(ms, 99)), "n": len(ms)}


def fresh_bodies(seed: int, count: int) -> list[dict]:
    """`count` distinct requests (height 150-195 cm, weight 50-110 kg, to 1e-3): a fresh body each."""
    rng = np.random.default_rng(seed)
    pairs = np.round(np.c_[rng.uniform(150, 195, count), rng.uniform(50, 110, count)], 3)
    assert len(np.unique(pairs, axis=0)) == count
    return [{"measurements": {"height": float(h), "weight": float(w)}} for h, w in pairs]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(model_path: str, workers: int, env: dict[str, str] | None = None,
                 root: str | None = None) -> tuple[subprocess.Popen, int]:
    """`bodies serve` on a free port, once ready; the rate quota off unless `env` sets it; the
    `service` package of the checkout at `root` (default: this one)."""
    port = _free_port()
    env = {**os.environ, "BODIES_QUOTA_RATE": "0", **(env or {})}  # the service's speed, not the per-client rate limit
    if root is not None:
        env["PYTHONPATH"] = root
    proc = subprocess.Popen([sys.executable, "-m", "service", "serve", "--port", str(port), "--workers", str(workers),
                             "--model", os.path.abspath(model_path)], cwd=root, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=env)
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2) as c:
                c.sendall(b"GET /readyz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
                if b" 200 " in c.recv(100):
                    return proc, port
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("server did not become ready")


class _Connection:
    """One HTTP/1.1 keep-alive connection on a blocking socket. Hand-rolled because the client shares
    the 2 cores with the server: reading each 750 KB GLB with recv_into a preallocated buffer costs
    a fraction of what asyncio streams or httpx spend, so the figures measure the server."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = bytearray(4 << 20)
        self.pending = b""

    def request(self, raw: bytes) -> tuple[int, dict[str, str], bytes]:
        self.sock.sendall(raw)
        head = self.pending
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("server closed the connection")
            head += chunk
        head, rest = head.split(b"\r\n\r\n", 1)
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split(" ", 2)[1])
        headers = {k.strip().lower(): v.strip() for k, v in (line.split(":", 1) for line in lines[1:])}
        length = int(headers.get("content-length", 0))
        view = memoryview(self.buf)
        got = min(len(rest), length)
        view[:got] = rest[:got]
        self.pending = rest[length:]
        while got < length:
            n = self.sock.recv_into(view[got:length])
            if not n:
                raise ConnectionError("server closed the connection")
            got += n
        return status, headers, bytes(view[:length]) if length < 65536 else b""

    def close(self) -> None:
        self.sock.close()


def raw_post(body: dict, accept: str = GLB_ACCEPT) -> bytes:
    data = json.dumps(body).encode()
    return (b"POST /bodies HTTP/1.1\r\nHost: bench\r\nContent-Type: application/json\r\nAccept: " + accept.encode()
            + b"\r\nContent-Length: " + str(len(data)).encode() + b"\r\n\r\n" + data)


def _load(port: int, requests: list[bytes], concurrency: int) -> dict:
    """Every request once, over `concurrency` keep-alive connections (one thread each)."""
    latencies, errors, lock = [], [0], threading.Lock()
    counter = iter(requests)

    def worker():
        conn = _Connection(port)
        try:
            while True:
                with lock:
                    raw = next(counter, None)
                if raw is None:
                    return
                s = time.perf_counter()
                status, _, _ = conn.request(raw)
                elapsed = time.perf_counter() - s
                with lock:
                    latencies.append(elapsed)
                    errors[0] += status >= 400
        finally:
            conn.close()

    start = time.perf_counter()
    threads = [threading.Thread(target=worker) for _ in range(concurrency)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    return {**stats(latencies), "per_s": len(requests) / wall, "errors": errors[0]}


def _warm(port: int, requests: int = 60) -> None:
    """Until every worker answers ready: fresh connections land on any of them."""
    ok = 0
    deadline = time.time() + 60
    while ok < requests and time.time() < deadline:
        conn = _Connection(port)
        status, _, _ = conn.request(b"GET /readyz HTTP/1.1\r\nHost: bench\r\n\r\n")
        conn.close()
        ok = ok + 1 if status == 200 else 0
        time.sleep(0.01 if status == 200 else 0.2)


def _httpx_runs(port: int, total: int, seed: int) -> dict:
    """c=1 with httpx (keep-alive), fresh bodies: GLB and JSON answers."""
    import httpx

    out = {}
    with httpx.Client(base_url=f"http://127.0.0.1:{port}") as client:
        for name, accept, offset in (("glb", GLB_ACCEPT, 0), ("json", "application/json", 1)):
            latencies, errors = [], 0
            for body in fresh_bodies(seed + offset, total):
                s = time.perf_counter()
                r = client.post("/bodies", json=body, headers={"Accept": accept})
                latencies.append(time.perf_counter() - s)
                errors += r.status_code >= 400
            out[f"httpx_post_{name}_w1_c1"] = {**stats(latencies), "errors": errors}
    return out


def _batch_run(port: int, clients: int, batches: int, seed: int) -> dict:
    """`clients` httpx clients at once, each posting `batches` batches of BATCH fresh bodies.

    A keep-alive connection stays with the worker that accepted it, and the kernel often hands two
    connections to the same one of two workers (measured: 1,600-3,200 bodies/s from run to run
    with 2 clients on 2 workers, at the same server CPU per body), so the figure uses twice as many
    clients as workers."""
    import httpx

    counts, errors, lock = [], [0], threading.Lock()

    def client(index: int):
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120) as c:
            for b in range(batches):
                items = fresh_bodies(seed + 100 * index + b, BATCH)
                r = c.post("/bodies:batch", json={"bodies": items})
                lines = [json.loads(line) for line in r.text.splitlines()]
                with lock:
                    counts.append(sum("body" in line for line in lines))
                    errors[0] += r.status_code != 200 or len(lines) != BATCH

    start = time.perf_counter()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    return {"bodies": sum(counts), "seconds": wall, "bodies_per_s": sum(counts) / wall, "clients": clients,
            "batch": BATCH, "errors": errors[0]}


def bench_http(model_path: str, total: int = 600) -> dict:
    out = {}
    for workers in (1, 2):
        proc, port = start_server(model_path, workers)
        seed = 1000 * workers
        try:
            _warm(port)
            _load(port, [raw_post(b) for b in fresh_bodies(seed, 40)], 2)  # warm-up, other bodies
            for concurrency in (1, 8):
                requests = [raw_post(b) for b in fresh_bodies(seed + concurrency, total)]
                out[f"post_glb_w{workers}_c{concurrency}"] = _load(port, requests, concurrency)
            if workers == 1:
                json_requests = [raw_post(b, "application/json") for b in fresh_bodies(seed + 20, total)]
                out["post_json_w1_c1"] = _load(port, json_requests, 1)
                out["post_glb_cache_hit_w1_c1"] = _load(port, [raw_post(fresh_bodies(seed + 30, 1)[0])] * total, 1)
                out.update(_httpx_runs(port, total, seed + 40))
            else:
                out["batch_w2"] = _batch_run(port, 4, 2, seed + 50)
            out[f"get_glb_304_w{workers}_c8"] = _cached_get(port, total)
            out[f"worker_rss_mib_w{workers}"] = _worker_rss_mib(proc.pid)
        finally:
            proc.terminate()
            proc.wait(10)
    return out


def _cached_get(port: int, total: int) -> dict:
    """`GET /bodies/{id}.glb` with the ETag: the 304 path (nothing solved or encoded)."""
    conn = _Connection(port)
    body = b'{"measurements": {"height": 175}}'
    _, _, doc = conn.request(b"POST /bodies HTTP/1.1\r\nHost: bench\r\nContent-Type: application/json\r\n"
                             b"Content-Length: " + str(len(body)).encode() + b"\r\n\r\n" + body)
    glb = json.loads(doc)["links"]["glb"]
    _, headers, _ = conn.request(f"GET {glb} HTTP/1.1\r\nHost: bench\r\n\r\n".encode())
    conn.close()
    raw = f"GET {glb} HTTP/1.1\r\nHost: bench\r\nIf-None-Match: {headers['etag']}\r\n\r\n".encode()
    return _load(port, [raw] * total, 8)


def _worker_rss_mib(pid: int) -> list[float]:
    """Resident memory of each serving process (the uvicorn workers, or the single process)."""
    children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    pids = [int(c) for c in children] or [pid]
    rss = []
    for p in pids:
        for line in Path(f"/proc/{p}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss.append(round(int(line.split()[1]) / 1024, 1))
    return rss


__all__ = ["bench_http", "start_server", "fresh_bodies", "stats", "_warm"]
