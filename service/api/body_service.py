"""The body service of one API process: the model (loaded once, in the background), the LRU caches
of solved bodies and GLBs, and the production of body JSON and GLB from a canonical request.

Bodies have no server-side state: the caches only save recomputing what an id already determines.
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import numpy as np

from service.api.body_ids import DEFAULT_RIG, DEFAULT_SOLVER, canonical_request, decode_id, encode_id
from service.api.logs import log
from service.api.metrics import Metrics
from service.api.problems import ProblemError
from service.assembly.scan_bodies import ScanShapeGlb, ScanTopology, load_scan_topology
from service.assembly.shape_glb import ShapeGlb
from service.body.model import SOLVERS, BodyModel, RequestError
from service.body.refine import Solution
from service.body.prior import SEXES
from service.rig.rig import RIG_NAMES

SOLUTION_CACHE = 128
GLB_CACHE = 32  # ~0.75 MB each
RETRY_AFTER_S = "2"


class LRU:
    """A thread-safe least-recently-used cache of at most `size` items."""

    def __init__(self, size: int):
        self.size, self.items, self.lock = size, OrderedDict(), threading.Lock()

    def get(self, key):
        with self.lock:
            if key in self.items:
                self.items.move_to_end(key)
                return self.items[key]
        return None

    def put(self, key, value) -> None:
        with self.lock:
            self.items[key] = value
            self.items.move_to_end(key)
            while len(self.items) > self.size:
                self.items.popitem(last=False)


def glb_etag(body_id: str, rig: str) -> str:
    """Strong ETag of a body GLB without hashing its 750 KB: the bytes are a deterministic function
    of the id (which names the model version) and the rig, so hashing those identifies them."""
    return f'"{hashlib.sha256(f"{body_id}:{rig}".encode()).hexdigest()[:32]}"'


def _unmet_errors(model: BodyModel, sol, targets: dict[str, float]) -> list[dict]:
    """The field errors of a strict request's unmet measurements, with residual and unit."""
    units = {n: model.measurements[n].unit for n in sol.unmet}
    return [{"field": f"measurements.{n}", "reason": f"not met: {sol.achieved[n]:.2f} {units[n]} achieved "
             f"for {targets[n]:.2f} requested", "residual": round(r, 4), "unit": units[n],
             "achieved": round(sol.achieved[n], 4), "requested": targets[n]}
            for n, r in sol.unmet.items()]


class BodyService:
    """The per-process model and caches."""

    def __init__(self, model_path: str | Path | None, metrics: Metrics | None = None,
                 on_loaded: Callable[[], None] | None = None):
        self.model_path = Path(model_path) if model_path else None
        self.on_loaded = on_loaded  # told once the model is loaded (the server's readiness, `readiness`)
        self.model: BodyModel | None = None
        self.load_error: str | None = None if model_path else "no model configured"
        self.metrics = metrics if metrics is not None else Metrics()  # the app's, shared with the request middleware
        self.solutions = LRU(SOLUTION_CACHE)  # body id -> (body json dict, PCA weights [K])
        self.glbs = LRU(GLB_CACHE)  # (body id, rig) -> (bytes, etag)
        self.compute_lock = threading.Lock()
        self.exporters: dict[str, ShapeGlb | ScanShapeGlb] = {}  # rig -> GLB writer of the loaded model
        self.topology: ScanTopology | None = None  # a scan model's own topology and rigs

    def start_loading(self) -> None:
        """Load the model in a background thread (the app answers /healthz meanwhile; /readyz waits)."""
        if self.model_path is not None and self.model is None:
            threading.Thread(target=self.load, name="model-loader", daemon=True).start()

    def load(self) -> None:
        """Load and warm up the model; a failure is kept in `load_error` (reported by /readyz) and logged."""
        t0 = time.perf_counter()
        try:
            model = BodyModel.load(self.model_path)
            sol = model.solve({}, DEFAULT_SOLVER)  # warm up: template, measurements, rig, writer
            self.topology = load_scan_topology(self.model_path)
            self.exporters[DEFAULT_RIG] = self._new_exporter(model, DEFAULT_RIG)
            self.exporters[DEFAULT_RIG].glb(sol.weights)
        except Exception as exc:  # noqa: BLE001 - reported by /readyz and logged
            self.load_error = f"model at {self.model_path} failed to load: {exc}"
            log.exception("model load failed", extra={"fields": {"event": "model_load_failed"}})
            return
        self.model = model
        if self.on_loaded is not None:
            self.on_loaded()
        log.info("model loaded", extra={"fields": {"event": "model_loaded", "model_version": model.version,
                                                   "path": str(self.model_path),
                                                   "seconds": round(time.perf_counter() - t0, 3)}})

    def require_model(self) -> BodyModel:
        """The loaded model; ProblemError 503 (with Retry-After) until it is loaded."""
        if self.model is None:
            detail = self.load_error or "the body model is loading"
            raise ProblemError(503, "not-ready", detail, headers={"Retry-After": RETRY_AFTER_S})
        return self.model

    @property
    def rigs(self) -> list[str]:
        """The rigs the loaded model's bodies carry: all of MakeHuman's, or a scan model's auto-rigs."""
        return list(RIG_NAMES) if self.topology is None else sorted(self.topology.rigs)

    def check_rig(self, rig: str) -> None:
        """422 for a rig the model's bodies do not carry (a scan model has no `default` rig)."""
        if rig not in self.rigs:
            raise ProblemError(422, "invalid-request", f"rig: this model's bodies carry the rigs {self.rigs}",
                               [{"field": "rig", "reason": "not available for this model", "allowed": self.rigs}])

    def canonical(self, measurements: dict[str, float], rig: str, solver: str, strict: bool,
                  sex: str | None = None, age: float | None = None) -> dict:
        version = self.require_model().version  # 503 first: the rigs are known once the model is
        self.check_rig(rig)
        return canonical_request(measurements, rig, solver, strict, version, sex, age)

    def canon_of(self, body_id: str) -> dict:
        """The canonical request a body id encodes; ProblemError 404 for malformed or foreign ids."""
        try:
            canon = decode_id(body_id)
        except ValueError as exc:
            raise ProblemError(404, "body-not-found", f"malformed body id ({exc})") from None
        model = self.require_model()
        if canon["v"] != model.version:
            raise ProblemError(404, "body-not-found", f"body made by model {canon['v']}; this server runs model "
                               f"{model.version}")
        if canon["r"] not in RIG_NAMES or canon["s"] not in SOLVERS or canon.get("sex", SEXES[0]) not in SEXES:
            raise ProblemError(404, "body-not-found", "body id names an unknown rig, solver or sex")
        return canon

    def body(self, canon: dict) -> tuple[dict, np.ndarray]:
        """(body JSON dict, PCA weights) of a canonical request; ProblemError 422 when refused."""
        body_id = encode_id(canon)
        cached = self.solutions.get(body_id)
        self.metrics.cache_lookup(cached is not None)
        if cached is not None:
            return cached
        body, weights = self._solve(body_id, canon)
        self.solutions.put(body_id, (body, weights))
        self.metrics.body_generated(canon["s"], "json")
        return body, weights

    def bodies(self, canons: list[dict]) -> list[dict | ProblemError]:
        """Body JSON dicts of many canonical requests, in order (a refused one is its ProblemError);
        the uncached ones solved together (`BodyModel.solve_batch`: one pass per group of requests
        that give the same measurements). Solutions are not cached: a batch would flush the cache
        of the single-body routes."""
        model = self.require_model()
        ids = [encode_id(c) for c in canons]
        out: list[dict | ProblemError | None] = [None] * len(canons)
        todo: dict[str, list[int]] = {}
        for i, body_id in enumerate(ids):
            cached = self.solutions.get(body_id)
            if cached is not None:
                out[i] = cached[0]
            else:
                todo.setdefault(canons[i]["s"], []).append(i)
        for solver, members in todo.items():
            with self.compute_lock:
                results = model.solve_batch([(canons[i]["m"], canons[i].get("sex"), canons[i].get("age"))
                                             for i in members], solver)
            made = 0
            for i, result in zip(members, results):
                try:
                    out[i] = self._body_of(ids[i], canons[i], result)[0]
                    made += 1
                except ProblemError as exc:
                    out[i] = exc
            self.metrics.body_generated(solver, "json", made)
        return out

    def _solve(self, body_id: str, canon: dict) -> tuple[dict, np.ndarray]:
        model = self.require_model()
        with self.compute_lock:
            try:
                sol = model.solve(canon["m"], canon["s"], sex=canon.get("sex"), age=canon.get("age"))
            except RequestError as exc:
                sol = exc
        return self._body_of(body_id, canon, sol)

    def _body_of(self, body_id: str, canon: dict, sol: Solution | RequestError) -> tuple[dict, np.ndarray]:
        """(body JSON dict, weights) of a solved canonical request; ProblemError 422 when refused."""
        model = self.require_model()
        targets = canon["m"]
        if isinstance(sol, RequestError):
            raise ProblemError(422, "invalid-request", str(sol), sol.errors)
        if canon["t"] and sol.unmet:
            raise ProblemError(422, "unmet-measurements",
                               f"strict request: {', '.join(sol.unmet)} cannot be met by a plausible body",
                               _unmet_errors(model, sol, targets))
        data = sol.report(targets)
        data["residuals"] = {k: v + 0.0 for k, v in data["residuals"].items()}  # no -0.0
        data["plausibility"]["radius"] = round(float(model.manifest["plausible_radius"]), 4)
        body = {"id": body_id, "model_version": model.version, **data,
                "sex": canon.get("sex"), "age": canon.get("age"),
                "rig": canon["r"], "solver": canon["s"], "strict": canon["t"],
                "links": {"self": f"/bodies/{body_id}", "glb": f"/bodies/{body_id}.glb"}}
        return body, sol.weights.copy()

    def glb(self, canon: dict, rig: str) -> tuple[bytearray, str, dict]:
        """(GLB bytes, ETag, body JSON dict) of a canonical request rigged with `rig`."""
        self.check_rig(rig)
        body, weights = self.body(canon)
        key = (body["id"], rig)
        cached = self.glbs.get(key)
        if cached is None:
            extras = {"semantic_bodies": {"id": body["id"], "model_version": body["model_version"],
                                          "requested": body["requested"], "achieved": body["achieved"],
                                          "rig": rig, "units": {"measurements": "cm, kg", "mesh": "m"}}}
            data = self._exporter(rig).glb(weights, extras)
            cached = (data, glb_etag(body["id"], rig))
            self.glbs.put(key, cached)
            self.metrics.body_generated(canon["s"], "glb")
        return cached[0], cached[1], body

    def _exporter(self, rig: str) -> ShapeGlb | ScanShapeGlb:
        """The rig's GLB writer for the loaded model, built on first use (4.4 MB each)."""
        exporter = self.exporters.get(rig)
        if exporter is None:
            exporter = self.exporters[rig] = self._new_exporter(self.require_model(), rig)
        return exporter

    def _new_exporter(self, model: BodyModel, rig: str) -> ShapeGlb | ScanShapeGlb:
        basis = model.basis.reshape(model.k, -1)
        if self.topology is not None:
            return ScanShapeGlb(model.mean, basis, self.topology, rig)
        return ShapeGlb(model.mean, basis, rig)

    def animation_rig(self, weights: np.ndarray, rig: str) -> bytes | None:
        """A scan model's body with its rig placed, as a rigged-mesh animation input (`rig.npz`);
        None for a MakeHuman model (its animations place the rig themselves)."""
        if self.topology is None:
            return None
        self.check_rig(rig)
        return self.topology.rig_npz(self.require_model().decode(weights), rig)


__all__ = ["BodyService", "LRU", "glb_etag", "SOLUTION_CACHE", "GLB_CACHE"]
