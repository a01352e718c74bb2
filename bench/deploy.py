"""Load with API keys on and off: 8 clients for `seconds` each way, mixed requests (a third
`POST /bodies` JSON, a third body GLB, a third conditional GLB answered 304), against `bodies serve
--workers 2` on loopback. With keys, each client has its own key; the rate quota is on in both
runs (1,000 requests/s per client, so it is exercised but never refuses).

Section `deploy` of `bench/run.py`; alone: `python -m bench.deploy [--model DIR] [--seconds S]`.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import threading
import time

import numpy as np

from bench.http import _Connection, _warm, start_server

CLIENTS = 8
KEYS = [f"bench-key-{i}" for i in range(CLIENTS)]


def _request(kind: int, i: int, auth: bytes, glb: str, etag: str) -> bytes:
    if kind == 0:
        body = json.dumps({"measurements": {"height": 160.0 + (i % 400) * 0.05, "weight": 70.0}}).encode()
        return (b"POST /bodies HTTP/1.1\r\nHost: bench\r\nContent-Type: application/json\r\n" + auth +
                b"Content-Length: " + str(len(body)).encode() + b"\r\n\r\n" + body)
    if kind == 1:
        return f"GET {glb} HTTP/1.1\r\nHost: bench\r\n".encode() + auth + b"\r\n"
    return f"GET {glb} HTTP/1.1\r\nHost: bench\r\nIf-None-Match: {etag}\r\n".encode() + auth + b"\r\n"


def _one_run(model_path: str, keys: bool, seconds: float) -> dict:
    data = tempfile.mkdtemp(prefix="bench-deploy-")  # its own job store and rate store
    env = {"BODIES_QUOTA_RATE": "1000", "BODIES_API_KEYS": ",".join(KEYS) if keys else "", "BODIES_DATA": data}
    proc, port = start_server(model_path, 2, env)
    try:
        _warm(port)
        auth = f"Authorization: Bearer {KEYS[0]}\r\n".encode() if keys else b""
        conn = _Connection(port)
        _, _, doc = conn.request(_request(0, 999_999, auth, "", ""))
        glb = json.loads(doc)["links"]["glb"]
        _, headers, _ = conn.request(_request(1, 0, auth, glb, ""))
        conn.close()
        latencies, errors, lock = [], [0], threading.Lock()
        deadline = time.perf_counter() + seconds

        def client(c: int) -> None:
            own = f"Authorization: Bearer {KEYS[c]}\r\n".encode() if keys else b""
            conn, i = _Connection(port), 0
            try:
                while time.perf_counter() < deadline:
                    raw = _request(i % 3, c * 100_000 + i, own, glb, headers["etag"])
                    t0 = time.perf_counter()
                    status, _, _ = conn.request(raw)
                    with lock:
                        latencies.append(time.perf_counter() - t0)
                        errors[0] += status >= 400
                    i += 1
            finally:
                conn.close()

        threads = [threading.Thread(target=client, args=(c,)) for c in range(CLIENTS)]
        start = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        ms = np.array(latencies) * 1e3
        return {"requests": len(ms), "per_s": round(len(ms) / (time.perf_counter() - start), 1),
                "median_ms": round(float(np.median(ms)), 2), "p99_ms": round(float(np.percentile(ms, 99)), 2),
                "errors": errors[0]}
    finally:
        proc.terminate()
        proc.wait(10)
        shutil.rmtree(data, ignore_errors=True)


def run(model_path: str, seconds: float = 60.0) -> dict:
    off = _one_run(model_path, False, seconds)
    on = _one_run(model_path, True, seconds)
    return {"keys_off": off, "keys_on": on, "seconds": seconds, "clients": CLIENTS, "workers": 2,
            "throughput_ratio_on_off": round(on["per_s"] / off["per_s"], 3)}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--model", default="model_store/default")
    p.add_argument("--seconds", type=float, default=60.0)
    args = p.parse_args()
    print(json.dumps(run(args.model, args.seconds), indent=2))


if __name__ == "__main__":
    main()
