"""`make bench`: speed and memory figures, written to bench/results.json and printed as a table.

Sections: population + PCA (subprocess, peak RSS), in-process body (refine + decode + GLB), HTTP
against real uvicorn servers on loopback (1 and 2 workers, concurrency 1 and 8, cached GETs), and
animation retargeting when the motion modules are present.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import socket
import subprocess
import sys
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
a = load_assets(); t = load_template(); base = t.base_vertices.copy(); base[:, 1] -= base[:13380, 1].min()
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


def bench_in_process(model_path: str, runs: int = 300) -> dict:
    """One body (refine + decode + GLB bytes) on one core, as a server worker makes it."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        return _in_process(model_path, runs)


def _in_process(model_path: str, runs: int) -> dict:
    from service.body.export import body_glb
    from service.body.model import BodyModel

    model = BodyModel.load(model_path)
    rng = np.random.default_rng(0)
    lo, hi = model.ranges["height"]
    times = []
    for _ in range(runs):
        req = {"height": float(rng.uniform(lo + 5, hi - 5))}
        s = time.perf_counter()
        sol = model.solve(req)
        body_glb(model.decode(sol.weights))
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


async def _request(reader, writer, raw: bytes) -> tuple[int, bytes]:
    """One HTTP/1.1 keep-alive request; a hand-rolled client because httpx's per-request overhead
    would compete with the server for the same 2 cores and hide its throughput."""
    writer.write(raw)
    await writer.drain()
    head = await reader.readuntil(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    length = 0
    for line in head.split(b"\r\n"):
        if line.lower().startswith(b"content-length:"):
            length = int(line.split(b":")[1])
    body = await reader.readexactly(length) if length else b""
    return status, body


async def _load(port: int, make_raw, concurrency: int, total: int) -> dict:
    latencies, errors = [], 0
    counter = iter(range(total))

    async def worker():
        nonlocal errors
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        for i in counter:
            s = time.perf_counter()
            status, _ = await _request(reader, writer, make_raw(i))
            latencies.append(time.perf_counter() - s)
            errors += status >= 400
        writer.close()

    start = time.perf_counter()
    await asyncio.gather(*(worker() for _ in range(concurrency)))
    wall = time.perf_counter() - start
    return {**_stats(latencies), "per_s": total / wall, "errors": errors}


def _post_raw(i: int) -> bytes:
    body = json.dumps({"measurements": {"height": 160.0 + (i % 400) * 0.05, "waist_girth": 80.0}}).encode()
    return (b"POST /bodies HTTP/1.1\r\nHost: bench\r\nContent-Type: application/json\r\n"
            b"Accept: model/gltf-binary\r\nContent-Length: " + str(len(body)).encode() + b"\r\n\r\n" + body)


def bench_http(model_path: str, total: int = 600) -> dict:
    out = {}
    for workers in (1, 2):
        proc, port = _start_server(model_path, workers)
        try:
            asyncio.run(_load(port, _post_raw, 2, 40))  # warm-up
            for concurrency in (1, 8):
                out[f"post_glb_w{workers}_c{concurrency}"] = asyncio.run(_load(port, _post_raw, concurrency, total))
            status, body = asyncio.run(_one(port, _post_json()))
            doc = json.loads(body)
            etag = asyncio.run(_etag(port, doc["links"]["glb"]))
            raw = (f"GET {doc['links']['glb']} HTTP/1.1\r\nHost: bench\r\nIf-None-Match: {etag}\r\n\r\n").encode()
            out[f"get_glb_304_w{workers}_c8"] = asyncio.run(_load(port, lambda i: raw, 8, total))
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


def _post_json() -> bytes:
    body = b'{"measurements": {"height": 175}}'
    return (b"POST /bodies HTTP/1.1\r\nHost: bench\r\nContent-Type: application/json\r\nContent-Length: "
            + str(len(body)).encode() + b"\r\n\r\n" + body)


async def _one(port: int, raw: bytes) -> tuple[int, bytes]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        return await _request(reader, writer, raw)
    finally:
        writer.close()


async def _etag(port: int, path: str) -> str:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"GET {path} HTTP/1.1\r\nHost: bench\r\n\r\n".encode())
    head = await reader.readuntil(b"\r\n\r\n")
    writer.close()
    for line in head.split(b"\r\n"):
        if line.lower().startswith(b"etag:"):
            return line.split(b":", 1)[1].strip().decode()
    raise RuntimeError("no ETag")


def bench_motion(model_path: str) -> dict:
    try:
        from bench.motion import run as motion_run
    except ImportError:
        return {"skipped": "motion benchmark not available"}
    if not MOCAP.is_dir():
        return {"skipped": f"no mocap clips at {MOCAP}"}
    return motion_run(model_path, MOCAP)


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
                "http": lambda: bench_http(args.model), "motion": lambda: bench_motion(args.model)}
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
