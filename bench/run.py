"""`make bench`: speed and memory figures, written to bench/results.json and printed as a table.

Sections: population + PCA (subprocess, peak RSS), in-process body (refine + decode + GLB), HTTP
against real uvicorn servers on loopback (1 and 2 workers, concurrency 1 and 8, cached GETs), and
animation retargeting when the motion modules are present.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results.json"
MOCAP = ROOT.parent / "shared" / "data" / "mocap"


def _stats(seconds: list[float]) -> dict:
    ms = np.array(seconds) * 1e3
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)), "n": len(ms)}


def bench_population(count: int = 1000) -> dict:
    """Population of `count` bodies plus PCA, in a fresh process so the peak RSS is its own."""
    code = f"""
import json, resource, time
from service.body.assets import load_assets
from service.body.definitions import define_measurements
from service.body.template import load_template
from service.training.pca import fit_pca
from service.training.population import sample_population
t0 = time.perf_counter()
a = load_assets(); t = load_template(); base = a.standing_base_vertices()
pop = sample_population(a, define_measurements(t, base), {count}, 0)
t1 = time.perf_counter()
space = fit_pca(pop.vertices.astype('float32'))
t2 = time.perf_counter()
print(json.dumps({{"bodies": {count}, "population_s": t1 - t0, "pca_s": t2 - t1, "total_s": t2 - t0,
                  "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
                  "explained_variance_25": float(space.explained_variance_ratio[:25].sum())}}))
"""
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_in_process(model_path: str, runs: int = 1000) -> dict:
    """One body (refine + decode + GLB bytes) on one core, as a server worker makes it."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        return _in_process(model_path, runs)


def _in_process(model_path: str, runs: int) -> dict:
    from service.assembly.body_glb import body_glb
    from service.body.model import BodyModel

    model = BodyModel.load(model_path)
    rng = np.random.default_rng(0)
    lo, hi = model.ranges["height"]
    times = []
    for _ in range(runs):
        req = {"height": float(rng.uniform(lo + 5, hi - 5))}
        s = time.perf_counter()
        sol = model.solve(req)
        body_glb(model.decode_f32(sol.weights))
        times.append(time.perf_counter() - s)
    return {"body_refine_decode_glb": _stats(times[10:])}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(model_path: str, workers: int) -> tuple[subprocess.Popen, int]:
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "service", "serve", "--port", str(port), "--workers", str(workers),
                             "--model", model_path], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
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


def _load(port: int, make_raw, concurrency: int, total: int) -> dict:
    """`total` requests over `concurrency` keep-alive connections (one thread each)."""
    latencies, errors, lock = [], [0], threading.Lock()
    counter = iter(range(total))

    def worker():
        conn = _Connection(port)
        try:
            while True:
                with lock:
                    i = next(counter, None)
                if i is None:
                    return
                s = time.perf_counter()
                status, _, _ = conn.request(make_raw(i))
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
    return {**_stats(latencies), "per_s": total / wall, "errors": errors[0]}


def _post_raw(i: int) -> bytes:
    body = json.dumps({"measurements": {"height": 160.0 + (i % 400) * 0.05, "waist_girth": 80.0}}).encode()
    return (b"POST /bodies HTTP/1.1\r\nHost: bench\r\nContent-Type: application/json\r\n"
            b"Accept: model/gltf-binary\r\nContent-Length: " + str(len(body)).encode() + b"\r\n\r\n" + body)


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


def bench_http(model_path: str, total: int = 600) -> dict:
    out = {}
    for workers in (1, 2):
        proc, port = _start_server(model_path, workers)
        try:
            _warm(port)
            _load(port, lambda i: _post_raw(i + 100_000), 2, 40)  # warm-up (other bodies than measured)
            for concurrency in (1, 8):
                out[f"post_glb_w{workers}_c{concurrency}"] = _load(
                    port, lambda i, c=concurrency: _post_raw(i + 1000 * c), concurrency, total)
            conn = _Connection(port)
            body = b'{"measurements": {"height": 175}}'
            _, _, doc = conn.request(b"POST /bodies HTTP/1.1\r\nHost: bench\r\nContent-Type: application/json\r\n"
                                     b"Content-Length: " + str(len(body)).encode() + b"\r\n\r\n" + body)
            glb = json.loads(doc)["links"]["glb"]
            _, headers, _ = conn.request(f"GET {glb} HTTP/1.1\r\nHost: bench\r\n\r\n".encode())
            conn.close()
            raw = f"GET {glb} HTTP/1.1\r\nHost: bench\r\nIf-None-Match: {headers['etag']}\r\n\r\n".encode()
            out[f"get_glb_304_w{workers}_c8"] = _load(port, lambda i: raw, 8, total)
            out[f"worker_rss_mib_w{workers}"] = _worker_rss_mib(proc.pid)
        finally:
            proc.terminate()
            proc.wait(10)
    return out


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


def bench_motion(model_path: str) -> dict:
    from bench.motion import run as motion_run

    if not MOCAP.is_dir():
        return {"skipped": f"no mocap clips at {MOCAP} (the benchmark needs ../shared/data/mocap)"}
    return {**motion_run(model_path, MOCAP), "http_job": bench_animation_job(model_path)}


def bench_animation_job(model_path: str, runs: int = 3) -> dict:
    """A whole job over HTTP: upload cmu_01_01.bvh for a body (30 fps GLB), poll, fetch the result.
    Each run uses another body so no finished result is reused; the first run includes the worker's
    warm-up (its caches), so the median is reported with it."""
    import tempfile

    import httpx

    clip = (MOCAP / "cmu_01_01.bvh").read_bytes()
    with tempfile.TemporaryDirectory() as data_dir:
        os.environ["BODIES_DATA"] = data_dir
        proc, port = _start_server(model_path, 1)
        try:
            _warm(port, 5)
            walls = []
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as api:
                for i in range(runs):
                    body = api.post("/bodies", json={"measurements": {"height": 170.0 + i}}).json()
                    start = time.perf_counter()
                    job = api.post(f"/bodies/{body['id']}/animations", files={"file": ("clip.bvh", clip)},
                                   data={"fps": "30", "format": "glb"}).json()
                    while (state := api.get(job["links"]["self"]).json())["status"] not in ("done", "failed"):
                        time.sleep(0.02)
                    glb = api.get(job["links"]["result"])
                    walls.append(time.perf_counter() - start)
                    if state["status"] != "done" or glb.status_code != 200:
                        return {"error": state}
            return {"clip": "cmu_01_01.bvh", "fps": 30, "runs_s": [round(w, 3) for w in walls],
                    "median_s": float(np.median(walls)), "glb_bytes": len(glb.content)}
        finally:
            proc.terminate()
            proc.wait(10)
            os.environ.pop("BODIES_DATA", None)


def _table(results: dict) -> str:
    lines = [f"{'figure':48s} value"]

    def walk(prefix, node):
        for k, v in node.items():
            if isinstance(v, dict):
                walk(f"{prefix}{k}.", v)
            else:
                lines.append(f"{prefix + k:48s} {v:.4g}" if isinstance(v, float) else f"{prefix + k:48s} {v}")

    walk("", results)
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--model", default="model_store/default")
    p.add_argument("--only", nargs="*", default=["population", "in_process", "http", "motion"])
    args = p.parse_args()
    os.chdir(ROOT)
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    sections = {"population": lambda: bench_population(), "in_process": lambda: bench_in_process(args.model),
                "http": lambda: bench_http(args.model), "motion": lambda: bench_motion(args.model),
                "autorig": lambda: __import__("bench.autorig", fromlist=["run"]).run()}
    for name in args.only:
        print(f"running {name} ...", flush=True)
        results[name] = sections[name]()
    results["machine"] = {"cpus": os.cpu_count(), "python": sys.version.split()[0],
                          "bench_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2))
    print(_table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
