"""A/B of `POST /bodies` over HTTP between a git revision and the working tree: two servers (one
worker each) on loopback, the same fresh bodies sent to both, alternated request by request, with
the socket client of `bench.http` and with httpx. Figures taken minutes apart on the shared
machine do not compare (its speed drifts by tens of percent); alternated ones do.

    python -m bench.http_ab --model model_store/default --rev main --requests 600
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.http import GLB_ACCEPT, _Connection, _warm, fresh_bodies, raw_post, start_server

ROOT = Path(__file__).resolve().parents[1]
KINDS = {"json": "application/json", "glb": GLB_ACCEPT}


def _stats(seconds: list[float]) -> dict:
    ms = np.asarray(seconds) * 1e3
    return {"median_ms": round(float(np.median(ms)), 3), "p90_ms": round(float(np.percentile(ms, 90)), 3), "n": len(ms)}


def _alternate(send: dict, bodies: list[dict], accept: str) -> dict:
    """Each body to both sides, which side first alternating; latencies per side."""
    times: dict[str, list[float]] = {side: [] for side in send}
    for i, body in enumerate(bodies):
        for side in (("old", "new") if i % 2 else ("new", "old")):
            start = time.perf_counter()
            send[side](body, accept)
            times[side].append(time.perf_counter() - start)
    return {side: _stats(t) for side, t in times.items()}


def run(model: str, rev: str, requests: int, seed: int = 5) -> dict:
    import httpx

    with tempfile.TemporaryDirectory(prefix="http-ab-") as tmp:
        old_root = str(Path(tmp) / "old")
        subprocess.run(["git", "worktree", "add", "--detach", "-q", old_root, rev], cwd=ROOT, check=True)
        servers = {}
        try:
            servers = {"old": start_server(model, 1, root=old_root), "new": start_server(model, 1)}
            for _, port in servers.values():
                _warm(port)
            conns = {side: _Connection(port) for side, (_, port) in servers.items()}
            clients = {side: httpx.Client(base_url=f"http://127.0.0.1:{port}") for side, (_, port) in servers.items()}

            def socket_send(side):
                return lambda body, accept: conns[side].request(raw_post(body, accept))

            def httpx_send(side):
                return lambda body, accept: clients[side].post("/bodies", json=body, headers={"Accept": accept}).content

            out = {"rev": rev}
            for k, (name, accept) in enumerate(KINDS.items()):
                out[f"socket_{name}"] = _alternate({s: socket_send(s) for s in servers},
                                                   fresh_bodies(seed + 2 * k, requests), accept)
                out[f"httpx_{name}"] = _alternate({s: httpx_send(s) for s in servers},
                                                  fresh_bodies(seed + 2 * k + 1, requests), accept)
            return out
        finally:
            for proc, _ in servers.values():
                proc.terminate()
                proc.wait(10)
            subprocess.run(["git", "worktree", "remove", "--force", old_root], cwd=ROOT, check=False)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="model_store/default")
    p.add_argument("--rev", required=True, help="the revision to compare the working tree with")
    p.add_argument("--requests", type=int, default=600)
    args = p.parse_args()
    print(json.dumps(run(args.model, args.rev, args.requests), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
