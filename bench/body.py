"""In-process body benchmark (section `in_process`): what the HTTP path computes, without HTTP.

`fresh_glb` / `fresh_json` run, per distinct request, exactly the route's work: parse and validate
the JSON body, canonicalise it into the body id, solve (start, Gauss-Newton, achieved
measurements, report), and for a GLB the mesh, the GLB with its extras, the ETag and the response
headers; for JSON the serialised body and its ETag. `profile` splits a fresh GLB request into
those stages with the same functions; the HTTP figures of `bench/http.py` minus these give what
routing, sending and the client cost. One core (BLAS limited to one thread), as a server worker.
"""

from __future__ import annotations

import importlib
import json
import time

import numpy as np
import orjson

from bench.http import fresh_bodies, stats

GLB_HEADERS = {"Content-Location": "/", "Location": "/"}


def bench_in_process(model_path: str, runs: int = 1000) -> dict:
    from threadpoolctl import threadpool_limits

    service = _service(model_path)  # first: numpy's and scipy's BLAS are both loaded when limited
    with threadpool_limits(1):
        return {"fresh_glb": _route_runs(service, runs, glb=True, seed=1),
                "fresh_json": _route_runs(service, runs, glb=False, seed=2),
                "profile_fresh_glb": _profile(service, runs, seed=3)}


def _service(model_path: str):
    from service.api.body_service import BodyService

    service = BodyService(model_path)
    service.load()
    return service


def _route_runs(service, runs: int, glb: bool, seed: int) -> dict:
    from service.api.routers.bodies import glb_response, json_response
    from service.api.schemas import BodyRequest

    times = []
    for body in fresh_bodies(seed, runs + 20):
        raw = json.dumps(body).encode()
        start = time.perf_counter()
        spec = BodyRequest.model_validate_json(raw)
        canon = service.canonical(spec.measurements, spec.rig, spec.solver, spec.strict, spec.sex, spec.age)
        if glb:
            data, etag, doc = service.glb(canon, spec.rig)
            glb_response(data, etag, doc, 200, GLB_HEADERS)
        else:
            json_response(service.body(canon)[0])
        times.append(time.perf_counter() - start)
    return stats(times[20:])


STAGES = ("parse + validate JSON", "canonical request + id", "ranges", "start (forest / conditional)",
          "Gauss-Newton iterations", "achieved measurements", "report", "decode (positions)", "normals + joints",
          "GLB (patched template + extras)", "ETag + headers")


def profile_request(service, body: dict, package: str = "service") -> list[float]:
    """Seconds of each of STAGES for one fresh GLB request, with the functions the route calls
    (of `package`: `bench.fresh_ab` profiles another revision's too). The Gauss-Newton stage
    includes the achieved measurements (refine computes them): `_profile` subtracts them."""
    encode_id = importlib.import_module(f"{package}.api.body_ids").encode_id
    glb_etag = importlib.import_module(f"{package}.api.body_service").glb_etag
    request = importlib.import_module(f"{package}.api.schemas").BodyRequest
    refine = importlib.import_module(f"{package}.body.refine").refine
    model, exporter = service.model, service._exporter("game_engine")
    t = [time.perf_counter()]
    spec = request.model_validate_json(json.dumps(body))
    t.append(time.perf_counter())
    canon = service.canonical(spec.measurements, spec.rig, spec.solver, spec.strict)
    body_id = encode_id(canon)
    t.append(time.perf_counter())
    model.validate(canon["m"])
    t.append(time.perf_counter())
    start = model.regress("forest", canon["m"])
    start = model.conditional_start(canon["m"]) if start is None else start
    t.append(time.perf_counter())
    sol = refine(model.reduced, canon["m"], start, model.plausible())
    t.append(time.perf_counter())
    model.reduced.values(sol.weights)  # refine computed these too: subtracted from its stage
    t.append(time.perf_counter())
    report = sol.report(canon["m"])
    t.append(time.perf_counter())
    columns = exporter.columns(sol.weights)
    t.append(time.perf_counter())
    normals = exporter.normals(columns)
    heads = exporter.heads(sol.weights)
    t.append(time.perf_counter())
    exporter.render(columns, normals, heads, {"semantic_bodies": {"id": body_id, **report}})
    t.append(time.perf_counter())
    glb_etag(body_id, "game_engine"), orjson.dumps(report["achieved"]).decode()  # as `glb_response`
    t.append(time.perf_counter())
    return [b - a for a, b in zip(t[:-1], t[1:])]


def profile_table(samples: list[list[float]]) -> dict:
    """Median ms per stage of `profile_request` samples, and their sum."""
    medians = np.median(np.asarray(samples), axis=0) * 1e3
    out = {name: float(m) for name, m in zip(STAGES, medians)}
    out["Gauss-Newton iterations"] -= out["achieved measurements"]
    out["sum of medians"] = sum(out.values())
    return out


def _profile(service, runs: int, seed: int) -> dict:
    """Median ms of each stage of a fresh GLB request, and their sum."""
    return profile_table([profile_request(service, body) for body in fresh_bodies(seed, runs)])


__all__ = ["bench_in_process"]
