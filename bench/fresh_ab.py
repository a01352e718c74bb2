"""A/B of the in-process fresh-body route (`bench.body`'s `fresh_glb` / `fresh_json` work) between a
git revision and the working tree, in one process, alternated request by request.

The shared machine's speed drifts by tens of percent within minutes, so figures taken minutes
apart do not compare; alternating old and new on the same stream of distinct requests does. The
revision's `service` package is exported (`git archive`) under another name with its imports
rewritten, so both load side by side. Each side gets its own model and caches; every request is
fresh for both. Reports median and p90 of wall time and of the thread's CPU time (which leaves out
time the host took the core away), and checks the outputs agree: GLB bytes, achieved measurements.
Then `bench.body`'s stage profile of a fresh GLB request, both sides alternated the same way.

    python -m bench.fresh_ab --model /work/main/model_store/default --rev main --runs 500 [--out bench/fresh_ab.json]
"""

from __future__ import annotations

import argparse
import importlib
import io
import json
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.body import GLB_HEADERS, profile_request, profile_table
from bench.http import fresh_bodies

ROOT = Path(__file__).resolve().parents[1]
OLD = "service_ab_old"
PACKAGES = {"old": OLD, "new": "service"}


def export_revision(rev: str, into: Path) -> None:
    """`service/` of `rev` as package OLD under `into`, its absolute imports renamed to match."""
    tar = subprocess.run(["git", "archive", rev, "service"], cwd=ROOT, check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(tar)) as archive:
        archive.extractall(into, filter="data")
    (into / "service").rename(into / OLD)
    for path in (into / OLD).rglob("*.py"):
        path.write_text(re.sub(r"(?<![\w.])service\.", f"{OLD}.", path.read_text()))


def _service(package: str, model: str):
    service = importlib.import_module(f"{package}.api.body_service").BodyService(model)
    service.load()
    return service


def _route(package: str, service) -> tuple:
    """(glb(raw) -> bytes, json(raw) -> (response, achieved)) of one package's route work."""
    routes = importlib.import_module(f"{package}.api.routers.bodies")
    schema = importlib.import_module(f"{package}.api.schemas").BodyRequest

    def canon(raw: bytes):
        spec = schema.model_validate_json(raw)
        return spec, service.canonical(spec.measurements, spec.rig, spec.solver, spec.strict, spec.sex, spec.age)

    def glb(raw: bytes):
        spec, c = canon(raw)
        data, etag, doc = service.glb(c, spec.rig)
        routes.glb_response(data, etag, doc, 200, GLB_HEADERS)
        return bytes(data)

    def body(raw: bytes):
        _, c = canon(raw)
        doc = service.body(c)[0]
        return routes.json_response(doc), doc["achieved"]

    return glb, body


def _stats(seconds: list[float]) -> dict:
    ms = np.asarray(seconds) * 1e3
    return {"median_ms": round(float(np.median(ms)), 4), "p90_ms": round(float(np.percentile(ms, 90)), 4)}


def run(model: str, rev: str, runs: int, warm: int = 40) -> dict:
    from threadpoolctl import threadpool_limits

    with tempfile.TemporaryDirectory() as tmp:
        export_revision(rev, Path(tmp))
        sys.path.insert(0, tmp)
        services = {side: _service(package, model) for side, package in PACKAGES.items()}
        sides = {side: _route(PACKAGES[side], service) for side, service in services.items()}
        out: dict = {"rev": rev}
        with threadpool_limits(1):
            for kind, index, seed in (("fresh_glb", 0, 41), ("fresh_json", 1, 42)):
                wall: dict[str, list[float]] = {"old": [], "new": []}
                cpu: dict[str, list[float]] = {"old": [], "new": []}
                same, worst = 0, 0.0
                for i, request in enumerate(fresh_bodies(seed, runs + warm)):
                    raw = json.dumps(request).encode()
                    results = {}
                    for side in ("old", "new") if i % 2 else ("new", "old"):
                        w0, c0 = time.perf_counter(), time.thread_time()
                        results[side] = sides[side][index](raw)
                        if i >= warm:
                            wall[side].append(time.perf_counter() - w0)
                            cpu[side].append(time.thread_time() - c0)
                    if index == 0:
                        same += results["old"] == results["new"]
                    else:
                        (_, a), (_, b) = results["old"], results["new"]
                        worst = max(worst, max(abs(a[k] - b[k]) for k in a))
                out[kind] = {side: {"wall": _stats(wall[side]), "cpu": _stats(cpu[side])} for side in wall}
                out[kind]["agree"] = ({"glb_byte_identical": f"{same}/{runs + warm}"} if index == 0
                                      else {"achieved_max_abs_diff": worst})
            out["profile_fresh_glb"] = _profiles(services, runs + warm, warm)
        sys.path.remove(tmp)
    return out


def _profiles(services: dict, count: int, warm: int) -> dict:
    """`bench.body`'s stage profile of a fresh GLB request on both sides, alternated request by
    request: median ms per stage of each side."""
    samples: dict[str, list[list[float]]] = {"old": [], "new": []}
    for i, request in enumerate(fresh_bodies(43, count)):
        for side in ("old", "new") if i % 2 else ("new", "old"):
            stages = profile_request(services[side], request, PACKAGES[side])
            if i >= warm:
                samples[side].append(stages)
    return {side: profile_table(rows) for side, rows in samples.items()}


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--model", default="model_store/default")
    p.add_argument("--rev", default="main", help="the revision to compare the working tree against")
    p.add_argument("--runs", type=int, default=500)
    p.add_argument("--out", type=Path, help="also write the figures to this JSON file (e.g. bench/fresh_ab.json)")
    args = p.parse_args()
    text = json.dumps(run(args.model, args.rev, args.runs), indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
