"""`make bench`: speed and memory figures, written to bench/results.json and printed as a table.

Sections: population + PCA (subprocess, peak RSS), in-process body (`bench/body.py`: what the
HTTP path computes for a fresh body, and its profile), HTTP against real uvicorn servers on
loopback (`bench/http.py`: distinct fresh bodies, raw socket and httpx clients, 1 and 2 workers,
concurrency 1 and 8, a labelled cache-hit run, cached GETs, the batch route), and animation
retargeting (`bench/motion.py`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.body import bench_in_process
from bench.http import _warm, bench_http, start_server
from service.datasets.memory import peak_rss_mb

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results.json"
MOCAP = ROOT.parent / "shared" / "data" / "mocap"


def bench_population(count: int = 1000) -> dict:
    """Population of `count` bodies plus PCA, in a fresh process so the peak RSS is its own."""
    code = f"""
import json, time
from service.datasets.memory import peak_rss_mb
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
                  "peak_rss_gib": peak_rss_mb() / 1024,
                  "explained_variance_25": float(space.explained_variance_ratio[:25].sum())}}))
"""
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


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
        proc, port = start_server(model_path, 1)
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


def _add_http_overhead(results: dict) -> None:
    """The profile's last row: what a fresh GLB costs over HTTP (httpx) beyond the in-process work."""
    profile = results.get("in_process", {}).get("profile_fresh_glb")
    client = results.get("http", {}).get("httpx_post_glb_w1_c1")
    if profile and client:
        profile["HTTP: routing, send, httpx client"] = client["median_ms"] - results["in_process"]["fresh_glb"]["median_ms"]


def _cpu_ticks() -> list[int] | None:
    """The machine's CPU time counters (/proc/stat: user ... steal), None where there is none."""
    try:
        return [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None


def _steal_share(before: list[int] | None, after: list[int] | None) -> float | None:
    """The share of CPU time a virtual machine's host took for other guests during a section: on a
    shared host every figure is slower by about that much, so the figures say when it was high."""
    if not before or not after or len(before) < 8:
        return None
    spent = [b - a for a, b in zip(before, after)]
    return round(spent[7] / max(sum(spent), 1), 3)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--model", default="model_store/default")
    p.add_argument("--only", nargs="*", default=["population", "in_process", "http", "motion", "retarget", "dataset"])
    args = p.parse_args()
    os.chdir(ROOT)
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    sections = {"population": lambda: bench_population(), "in_process": lambda: bench_in_process(args.model),
                "http": lambda: bench_http(args.model), "motion": lambda: bench_motion(args.model),
                "retarget": lambda: __import__("bench.retarget").retarget.run(args.model, MOCAP),
                "dataset": lambda: __import__("bench.dataset", fromlist=["run"]).run(args.model),
                "autorig": lambda: __import__("bench.autorig", fromlist=["run"]).run()}
    sections["uploads"] = lambda: __import__("bench.uploads", fromlist=["run"]).run(args.model, MOCAP)
    sections["deploy"] = lambda: __import__("bench.deploy", fromlist=["run"]).run(args.model)
    sections["scan_topology"] = lambda: __import__("bench.scan_topology", fromlist=["run"]).run()
    steal = dict(results.get("machine", {}).get("steal_share", {}))
    for name in args.only:
        print(f"running {name} ...", flush=True)
        before = _cpu_ticks()
        results[name] = sections[name]()
        steal[name] = _steal_share(before, _cpu_ticks())
    _add_http_overhead(results)
    results["machine"] = {"cpus": os.cpu_count(), "python": sys.version.split()[0],
                          "bench_rss_gib": peak_rss_mb() / 1024,
                          "steal_share": steal}
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2))
    print(_table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
