"""The REST API: `create_app(model_path)` builds the FastAPI app; the model loads once per worker.

Bodies have no server-side state. A body id *is* its canonical request: 12 hex characters of
SHA-256 followed by the base64url (unpadded) of the compact, key-sorted JSON
`{"m": {name: value rounded to 1e-4, ...}, "r": rig, "s": solver, "t": strict, "v": model_version}`.
Any replica, before or after a restart, recomputes the same body (byte-identical GLB) from the id
alone; an in-process LRU cache only saves the recomputation.

The OpenAPI document does not depend on the model (measurement names, ranges and means are data,
served by `GET /model`), so `openapi.yaml` is the same whatever model is loaded.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import logging
import math
import re
import sys
import threading
import time
import traceback
import uuid
from collections import OrderedDict
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import Body, FastAPI, Path as PathParam, Query, Request
from fastapi.responses import RedirectResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.datastructures import Headers, MutableHeaders
from starlette.responses import PlainTextResponse, Response

from service.api import problems
from service.api.animations import mount_animations, request_body_limit
from service.api.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE, Metrics
from service.api.problems import Problem, ProblemError, problem_response, request_id_of
from service.body.model import SOLVERS, RequestError
from service.rig.rig import RIG_NAMES

API_VERSION = "1.0.0"
MAX_BODY_BYTES = 64 * 1024  # request bodies (JSON); larger ones are answered 413
MAX_MEASUREMENTS = 64
ROUND_DIGITS = 4  # requested values are canonicalised to 1e-4 cm / kg
HASH_CHARS = 12
JSON = "application/json"
GLB = "model/gltf-binary"
OUTPUT_FORMATS = (JSON, GLB)
IMMUTABLE = "public, max-age=31536000, immutable"
DEFAULT_RIG = "game_engine"
DEFAULT_SOLVER = "refine"
SOLUTION_CACHE = 128
GLB_CACHE = 32  # ~0.75 MB each

RigName = Literal[RIG_NAMES]  # type: ignore[valid-type]
SolverName = Literal[SOLVERS]  # type: ignore[valid-type]
problems.ALLOWED_BY_FIELD.update({"rig": list(RIG_NAMES), "solver": list(SOLVERS)})

log = logging.getLogger("service.api")

Measurement = Annotated[float, Field(strict=True, allow_inf_nan=False)]

EXAMPLE_REQUEST = {"measurements": {"height": 180.0, "weight": 80.0, "waist_girth": 90.0},
                   "rig": "game_engine", "solver": "refine", "strict": False}
EXAMPLE_ACHIEVED = {"height": 180.0, "chest_girth": 96.8123, "waist_girth": 90.0, "hip_girth": 103.4411,
                    "leg_length": 84.9012, "shoulder_girth": 118.2301, "weight": 80.0001, "arm_length": 59.4402,
                    "shoulder_width": 39.1207, "neck_girth": 37.5513, "thigh_girth": 57.9021,
                    "upper_arm_girth": 31.2206}


# ----------------------------------------------------------------------------- body ids

def canonical_request(measurements: dict[str, float], rig: str, solver: str, strict: bool, version: str) -> dict:
    m = {k: float(round(float(v), ROUND_DIGITS)) for k, v in sorted(measurements.items())}
    return {"m": m, "r": rig, "s": solver, "t": bool(strict), "v": version}


def _canonical_bytes(canon: dict) -> bytes:
    return json.dumps(canon, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def encode_id(canon: dict) -> str:
    payload = _canonical_bytes(canon)
    digest = hashlib.sha256(payload).hexdigest()[:HASH_CHARS]
    return digest + base64.urlsafe_b64encode(payload).decode().rstrip("=")


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number")


def decode_id(body_id: str) -> dict:
    """The canonical request of an id; ValueError when malformed or tampered with."""
    if len(body_id) <= HASH_CHARS or len(body_id) > 4096 or not re.fullmatch(r"[0-9a-f]+", body_id[:HASH_CHARS]):
        raise ValueError("not a body id")
    digest, encoded = body_id[:HASH_CHARS], body_id[HASH_CHARS:]
    if not re.fullmatch(r"[A-Za-z0-9_-]+", encoded):
        raise ValueError("not a body id")
    try:
        payload = base64.urlsafe_b64decode(encoded + "=" * (-len(encoded) % 4))
    except (binascii.Error, ValueError):
        raise ValueError("not a body id") from None
    if hashlib.sha256(payload).hexdigest()[:HASH_CHARS] != digest:
        raise ValueError("checksum mismatch")
    try:
        canon = json.loads(payload, parse_constant=_reject_constant)
    except (ValueError, UnicodeDecodeError):
        raise ValueError("not a body id") from None
    if (not isinstance(canon, dict) or set(canon) != {"m", "r", "s", "t", "v"} or not isinstance(canon["m"], dict)
            or not all(isinstance(v, float) for v in canon["m"].values())
            or not isinstance(canon["t"], bool) or not all(isinstance(canon[k], str) for k in "rsv")):
        raise ValueError("not a body id")
    if _canonical_bytes(canonical_request(canon["m"], canon["r"], canon["s"], canon["t"], canon["v"])) != payload:
        raise ValueError("not canonical")
    return canon


EXAMPLE_ID = encode_id(canonical_request({"height": 180.0}, DEFAULT_RIG, DEFAULT_SOLVER, False, "d84aa883f3df66d8"))


# ----------------------------------------------------------------------------- schemas

class BodyRequest(BaseModel):
    """A body to make from any subset of measurements (lengths and girths in cm, weight in kg)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [EXAMPLE_REQUEST]})
    measurements: dict[str, Measurement] = Field(
        default_factory=dict, max_length=MAX_MEASUREMENTS,
        description="Measurement name -> target value: centimetres (cm) for lengths and girths, kilograms (kg) "
                    "for `weight`. Any subset of the model's measurements (see `GET /model` for names, units, "
                    "valid ranges and the mean body); unspecified ones take the most plausible values. Values "
                    "are finite JSON numbers (NaN and infinity are refused), rounded to 1e-4.",
        examples=[{"height": 180.0, "weight": 80.0}])
    rig: RigName = Field(DEFAULT_RIG, description="Skeleton of the GLB: joint names and hierarchy of a target ecosystem.")
    solver: SolverName = Field(
        DEFAULT_SOLVER, description="`refine`: exact (Gauss-Newton on the measurements, within 2 mm / 0.1 kg); "
                                    "`forest` / `linear`: the regression maps alone (need a full input set).")
    strict: bool = Field(False, strict=True,
                         description="Refuse (422) instead of warning when a measurement cannot be met.")


class Links(BaseModel):
    self: str = Field(description="This body as JSON.")
    glb: str = Field(description="This body as a rigged GLB (`model/gltf-binary`); `?rig=` picks another rig.")


class Plausibility(BaseModel):
    mahalanobis: float = Field(description="Distance of the body from the population mean, in standard deviations.")
    radius: float = Field(description="The plausible radius: bodies farther out are projected back onto it.")


class BodyResponse(BaseModel):
    """A solved body: what was asked, what the mesh measures, and where to fetch it."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": EXAMPLE_ID, "model_version": "d84aa883f3df66d8",
        "requested": {"height": 180.0},
        "achieved": EXAMPLE_ACHIEVED, "residuals": {"height": 0.0},
        "plausibility": {"mahalanobis": 1.2345, "radius": 7.2539}, "warnings": [],
        "rig": "game_engine", "solver": "refine", "strict": False,
        "links": {"self": f"/bodies/{EXAMPLE_ID}", "glb": f"/bodies/{EXAMPLE_ID}.glb"},
    }]})
    id: str = Field(description="Deterministic id of the canonical request (valid on any replica, after restarts).")
    model_version: str
    requested: dict[str, float] = Field(description="The requested measurements as used (rounded to 1e-4; cm, kg).")
    achieved: dict[str, float] = Field(description="Every measurement of the resulting mesh (cm, kg).")
    residuals: dict[str, float] = Field(description="achieved - requested, for the requested measurements (cm, kg).")
    plausibility: Plausibility
    warnings: list[str] = Field(description="Measurements not met within tolerance (only when `strict` is false).")
    rig: RigName
    solver: SolverName
    strict: bool
    links: Links


class MeasurementInfo(BaseModel):
    name: str
    unit: Literal["cm", "kg"]
    description: str
    iso_8559_1: str | None = Field(None, description="The ISO 8559-1 measurement it corresponds to.")
    min: float = Field(description="Lowest accepted value (in `unit`).")
    max: float = Field(description="Highest accepted value (in `unit`).")
    mean: float = Field(description="The value on the mean body (in `unit`).")


class ModelInfo(BaseModel):
    """What the loaded model can make."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "model_version": "d84aa883f3df66d8",
        "measurements": [{"name": "height", "unit": "cm", "description": "top of head to sole, vertical",
                          "iso_8559_1": "stature", "min": 148.96, "max": 190.01, "mean": 170.12},
                         {"name": "weight", "unit": "kg", "description": "enclosed volume of the body surface "
                          "x 1010 kg/m^3", "iso_8559_1": "body mass", "min": 42.0, "max": 119.52, "mean": 71.3}],
        "input_sets": {"reference6": ["height", "chest_girth", "waist_girth", "hip_girth", "leg_length",
                                      "shoulder_girth"]},
        "rigs": list(RIG_NAMES), "default_rig": DEFAULT_RIG, "solvers": list(SOLVERS),
        "default_solver": DEFAULT_SOLVER, "output_formats": list(OUTPUT_FORMATS),
        "units": {"length": "cm", "mass": "kg", "mesh": "m"}, "max_request_bytes": MAX_BODY_BYTES,
    }]})
    model_version: str
    measurements: list[MeasurementInfo]
    input_sets: dict[str, list[str]] = Field(description="Measurement sets the `forest`/`linear` solvers need one of "
                                                         "(and that give `refine` its best start).")
    rigs: list[str]
    default_rig: str
    solvers: list[str]
    default_solver: str
    output_formats: list[str] = Field(description="Media types `POST /bodies` and `GET /bodies/{body_id}` produce "
                                                  "(choose with `Accept`).")
    units: dict[str, str] = Field(description="Units of measurements (cm, kg) and of mesh coordinates (m).")
    max_request_bytes: int


class Status(BaseModel):
    status: str
    model_version: str | None = None


# ----------------------------------------------------------------------------- content negotiation

def negotiate(accept: str | None, offered: tuple[str, ...] | list[str]) -> str | None:
    """The offered media type the Accept header prefers (RFC 9110: the most specific matching range
    sets the quality; ties go to the first offered); None when none is acceptable."""
    if not accept or not accept.strip():
        return offered[0]
    ranges = []
    for part in accept.split(","):
        fields = [f.strip() for f in part.split(";")]
        media = fields[0].lower()
        if "/" not in media:
            continue
        q = 1.0
        for param in fields[1:]:
            key, _, value = param.partition("=")
            if key.strip().lower() == "q":
                try:
                    q = float(value)
                except ValueError:
                    q = 1.0  # a malformed weight is ignored
                if math.isnan(q):
                    q = 1.0
                q = min(max(q, 0.0), 1.0)
        ranges.append((media, q))
    best, best_q = None, 0.0
    for media in offered:
        main = media.split("/")[0]
        match = None  # (specificity, q)
        for rng, q in ranges:
            spec = 2 if rng == media else 1 if rng == f"{main}/*" else 0 if rng == "*/*" else -1
            if spec >= 0 and (match is None or spec > match[0]):
                match = (spec, q)
        if match and match[1] > best_q:
            best, best_q = media, match[1]
    return best


def _etag_matches(if_none_match: str | None, etag: str) -> bool:
    if not if_none_match:
        return False
    if if_none_match.strip() == "*":
        return True
    tags = [t.strip() for t in if_none_match.split(",")]
    return any((t[2:] if t.startswith("W/") else t) == etag for t in tags)  # weak comparison (RFC 9110 13.1.2)


# ----------------------------------------------------------------------------- logging

class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        entry = {"ts": round(record.created, 3), "level": record.levelname.lower(), "logger": record.name,
                 "message": record.getMessage()}
        entry.update(getattr(record, "fields", {}))
        if record.exc_info:
            entry["traceback"] = "".join(traceback.format_exception(*record.exc_info))
        return json.dumps(entry, default=str)


def _configure_logging() -> None:
    if not any(getattr(h, "_bodies_json", False) for h in log.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(JsonFormatter())
        handler._bodies_json = True  # type: ignore[attr-defined]
        log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False


# ----------------------------------------------------------------------------- state

class _LRU:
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


class Service:
    """The per-process model and caches."""

    def __init__(self, model_path: str | Path | None):
        self.model_path = Path(model_path) if model_path else None
        self.model = None
        self.load_error: str | None = None if model_path else "no model configured"
        self.metrics = Metrics()
        self.solutions = _LRU(SOLUTION_CACHE)  # body id -> (body json dict, PCA weights [K])
        self.glbs = _LRU(GLB_CACHE)  # (body id, rig) -> (bytes, etag)
        self.compute_lock = threading.Lock()

    def load(self) -> None:
        from service.assembly.body_glb import body_glb
        from service.body.model import BodyModel

        t0 = time.perf_counter()
        try:
            model = BodyModel.load(self.model_path)
            sol = model.solve({}, DEFAULT_SOLVER)  # warm up: template, measurements, rig, writer
            body_glb(model.decode(sol.weights), DEFAULT_RIG)
        except Exception as exc:  # noqa: BLE001 - reported by /readyz and logged
            self.load_error = f"model at {self.model_path} failed to load: {exc}"
            log.exception("model load failed", extra={"fields": {"event": "model_load_failed"}})
            return
        self.model = model
        log.info("model loaded", extra={"fields": {"event": "model_loaded", "model_version": model.version,
                                                   "path": str(self.model_path),
                                                   "seconds": round(time.perf_counter() - t0, 3)}})

    def require_model(self):
        if self.model is None:
            detail = self.load_error or "the body model is loading"
            raise ProblemError(503, "not-ready", detail, headers={"Retry-After": "2"})
        return self.model

    # -- bodies

    def canonical(self, measurements: dict[str, float], rig: str, solver: str, strict: bool) -> dict:
        return canonical_request(measurements, rig, solver, strict, self.require_model().version)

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
        if canon["r"] not in RIG_NAMES or canon["s"] not in SOLVERS:
            raise ProblemError(404, "body-not-found", "body id names an unknown rig or solver")
        return canon

    def body(self, canon: dict):
        """(body JSON dict, PCA weights) of a canonical request; ProblemError 422 when refused."""
        body_id = encode_id(canon)
        cached = self.solutions.get(body_id)
        self.metrics.cache_lookup(cached is not None)
        if cached is not None:
            return cached
        model = self.require_model()
        targets = canon["m"]
        with self.compute_lock:
            try:
                sol = model.solve(targets, canon["s"])
            except RequestError as exc:
                raise ProblemError(422, "invalid-request", str(exc), exc.errors) from None
        if canon["t"] and sol.unmet:
            units = {n: model.measurements[n].unit for n in sol.unmet}
            errors = [{"field": f"measurements.{n}", "reason": f"not met: {sol.achieved[n]:.2f} {units[n]} achieved "
                       f"for {targets[n]:.2f} requested", "residual": round(r, 4), "unit": units[n],
                       "achieved": round(sol.achieved[n], 4), "requested": targets[n]}
                      for n, r in sol.unmet.items()]
            raise ProblemError(422, "unmet-measurements",
                               f"strict request: {', '.join(sol.unmet)} cannot be met by a plausible body", errors)
        data = sol.report(targets)
        data["residuals"] = {k: v + 0.0 for k, v in data["residuals"].items()}  # no -0.0
        data["plausibility"]["radius"] = round(float(model.manifest["plausible_radius"]), 4)
        body = {"id": body_id, "model_version": model.version, **data,
                "rig": canon["r"], "solver": canon["s"], "strict": canon["t"],
                "links": {"self": f"/bodies/{body_id}", "glb": f"/bodies/{body_id}.glb"}}
        weights = sol.weights.copy()
        self.solutions.put(body_id, (body, weights))
        self.metrics.body_generated(canon["s"], "json")
        return body, weights

    def glb(self, canon: dict, rig: str) -> tuple[bytes, str, dict]:
        body, weights = self.body(canon)
        key = (body["id"], rig)
        cached = self.glbs.get(key)
        if cached is None:
            from service.assembly.body_glb import body_glb

            extras = {"semantic_bodies": {"id": body["id"], "model_version": body["model_version"],
                                          "requested": body["requested"], "achieved": body["achieved"],
                                          "rig": rig, "units": {"measurements": "cm, kg", "mesh": "m"}}}
            data = body_glb(self.require_model().decode_f32(weights), rig, extras=extras)
            cached = (data, glb_etag(body["id"], rig))
            self.glbs.put(key, cached)
            self.metrics.body_generated(canon["s"], "glb")
        return cached[0], cached[1], body


def glb_etag(body_id: str, rig: str) -> str:
    """Strong ETag of a body GLB without hashing its 750 KB: the bytes are a deterministic function
    of the id (which names the model version) and the rig, so hashing those identifies them."""
    return f'"{hashlib.sha256(f"{body_id}:{rig}".encode()).hexdigest()[:32]}"'


def _json_bytes(data: Any) -> bytes:
    return json.dumps(data, separators=(",", ":"), allow_nan=False).encode()


def _json_etag(content: bytes) -> str:
    return f'"{hashlib.sha256(content).hexdigest()[:32]}"'


# ----------------------------------------------------------------------------- middleware

REQUEST_ID_RE = re.compile(r"[A-Za-z0-9._:-]{1,128}")


class RequestContext:
    """Pure ASGI middleware: request id, body limit (413) and content type (415) before routing,
    a JSON log line and metrics per request, and problem+json 500s for unexpected errors."""

    def __init__(self, app, service: Service):
        self.app, self.service = app, service

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = Headers(scope=scope)
        incoming = headers.get("x-request-id", "")
        request_id = incoming if REQUEST_ID_RE.fullmatch(incoming) else uuid.uuid4().hex
        scope["request_id"] = request_id
        start = time.perf_counter()
        state = {"status": 500, "started": False}
        metrics = self.service.metrics
        metrics.in_flight += 1

        method = scope.get("method", "")
        head = method == "HEAD"
        if head:  # served as GET (same headers, ETag and 304s), body dropped below: caches probe with HEAD
            scope = {**scope, "method": "GET"}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                state["status"], state["started"] = message["status"], True
                MutableHeaders(scope=message)["X-Request-Id"] = request_id
            elif head and message["type"] == "http.response.body":
                message = {**message, "body": b""}
            await send(message)

        path = scope.get("path", "")
        try:
            replay = await self._checked_body(scope, receive, headers, request_id)
            if isinstance(replay, Response):
                await replay(scope, receive, send_wrapper)
            else:
                await self.app(scope, replay, send_wrapper)
        except Exception:  # noqa: BLE001 - the one place unexpected errors are answered
            log.exception("unhandled error", extra={"fields": {"event": "unhandled_error", "request_id": request_id,
                                                               "method": scope.get("method"), "path": path}})
            if not state["started"]:
                response = problem_response(500, "internal-error", f"unexpected error; quote request id {request_id}",
                                            path, request_id)
                await response(scope, receive, send_wrapper)
        finally:
            metrics.in_flight -= 1
            seconds = time.perf_counter() - start
            route = getattr(scope.get("route"), "path", None) or scope.get("route_label", "unmatched")
            metrics.observe(method, route, state["status"], seconds)
            log.info("request", extra={"fields": {
                "event": "request", "method": method, "path": path, "route": route,
                "status": state["status"], "latency_ms": round(seconds * 1000, 2), "request_id": request_id}})

    async def _checked_body(self, scope, receive, headers: Headers, request_id: str):
        """A `receive` replaying the buffered body, or the 413/415 problem response."""
        method, path = scope.get("method", "GET"), scope.get("path", "")
        if method not in ("POST", "PUT", "PATCH"):
            return receive
        if path == "/bodies" and method == "POST":
            scope["route_label"] = "/bodies"  # for the metrics of requests refused before routing
        limit = request_body_limit(method, path, MAX_BODY_BYTES)

        def too_large(size: str) -> Response:
            return problem_response(413, "payload-too-large", f"request body {size} exceeds the limit of "
                                    f"{limit} bytes", path, request_id,
                                    [{"field": "body", "reason": "too large", "max": limit, "unit": "bytes"}],
                                    headers={"Connection": "close"})

        length = headers.get("content-length")
        if length is not None and length.strip().isdigit() and int(length) > limit:
            return too_large(f"of {int(length)} bytes")
        chunks, total, more = [], 0, True
        while more:
            message = await receive()
            if message["type"] != "http.request":
                return receive  # disconnected: let the app see it
            chunk = message.get("body", b"")
            total += len(chunk)
            if total > limit:
                return too_large("(streamed)")
            chunks.append(chunk)
            more = message.get("more_body", False)
        body = b"".join(chunks)
        if path == "/bodies" and method == "POST" and body:
            ctype = headers.get("content-type", "")
            media = ctype.split(";")[0].strip().lower()
            if media != JSON and not (media.startswith("application/") and media.endswith("+json")):
                return problem_response(415, "unsupported-media-type",
                                        f"request body must be {JSON}, got {ctype or 'no Content-Type'}", path,
                                        request_id, [{"field": "Content-Type", "reason": "unsupported media type",
                                                      "allowed": [JSON]}], headers={"Accept-Post": JSON})
            try:  # what the JSON parser would choke on beyond syntax: bad UTF-8, absurd nesting
                json.loads(body.decode("utf-8"))
            except UnicodeDecodeError as exc:
                return problem_response(422, "invalid-request", f"body: not UTF-8 ({exc.reason})", path, request_id,
                                        [{"field": "body", "reason": "invalid JSON: not UTF-8"}])
            except RecursionError:
                return problem_response(422, "invalid-request", "body: JSON nested too deeply", path, request_id,
                                        [{"field": "body", "reason": "invalid JSON: nested too deeply"}])
            except ValueError:
                pass  # syntax errors are reported by the route, with the position
        sent = False

        async def replay():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return replay


# ----------------------------------------------------------------------------- app

def _problem_responses(*codes: int) -> dict:
    descriptions = {400: "Malformed request.", 404: "Unknown or malformed body id.",
                    406: "The Accept header allows no media type this route produces.",
                    413: f"Request body over {MAX_BODY_BYTES} bytes.", 415: "Request body is not application/json.",
                    422: "Invalid request: out-of-range or unknown measurement, wrong type, NaN/infinity, unknown "
                         "rig or solver, or (strict) unmet measurements.",
                    503: "The model is not loaded yet."}
    return {c: {"model": Problem, "description": descriptions[c]} for c in codes}


ID_PARAM = PathParam(description="A body id as returned by `POST /bodies`.", examples=[EXAMPLE_ID])


def create_app(model_path: str | Path | None = None) -> FastAPI:
    """The API app; the model at `model_path` loads in the background at startup (`/readyz`)."""
    _configure_logging()
    service = Service(model_path)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if service.model_path is not None:
            threading.Thread(target=service.load, name="model-loader", daemon=True).start()
        animations.start()
        yield
        animations.close()

    app = FastAPI(
        title="Semantic Bodies",
        version=API_VERSION,
        summary="Rigged glTF human bodies from semantic body measurements (cm, kg).",
        description="Make a plausible human body from any subset of measurements (lengths and girths in "
                    "centimetres, weight in kilograms), as JSON or as a rigged GLB. Every error is an RFC 9457 "
                    "`application/problem+json` document. Body ids are deterministic: the same request gives the "
                    "same id and byte-identical GLB on any replica.",
        lifespan=lifespan,
        openapi_tags=[{"name": "bodies", "description": "Make and fetch bodies."},
                      {"name": "model", "description": "What the loaded model offers."},
                      {"name": "animations", "description": "Animate bodies with motion capture (jobs)."},
                      {"name": "operations", "description": "Health, readiness and metrics."}],
    )
    app.state.service = service
    app.add_middleware(RequestContext, service=service)
    problems.install_handlers(app)
    animations = mount_animations(app, service)

    def _ready_model():
        return service.require_model()

    # -- operations

    @app.get("/", include_in_schema=False)
    def root():
        return RedirectResponse("/docs", status_code=307)

    @app.get("/problems/{slug}", include_in_schema=False)
    def problem_doc(slug: str):
        if slug not in problems.PROBLEM_TYPES:
            raise ProblemError(404, "not-found", f"no problem type {slug!r}")
        title, text = problems.PROBLEM_TYPES[slug]
        return PlainTextResponse(f"{title}\n\n{text}\n")

    @app.get("/healthz", tags=["operations"], response_model=Status, response_model_exclude_none=True, summary="Liveness",
             responses={200: {"content": {JSON: {"example": {"status": "ok"}}}}})
    def healthz():
        """The process is up (says nothing about the model: see `/readyz`)."""
        return {"status": "ok"}

    @app.get("/readyz", tags=["operations"], response_model=Status, summary="Readiness",
             responses={200: {"content": {JSON: {"example": {"status": "ready", "model_version": "d84aa883f3df66d8"}}}},
                        **_problem_responses(503)})
    def readyz():
        """200 once this worker has loaded the model; 503 problem until then (or if loading failed)."""
        return {"status": "ready", "model_version": _ready_model().version}

    @app.get("/metrics", tags=["operations"], summary="Prometheus metrics", response_class=PlainTextResponse,
             responses={200: {"content": {METRICS_CONTENT_TYPE: {"example":
                        "# HELP bodies_http_requests_total HTTP requests answered, by method, route and status.\n"
                        "# TYPE bodies_http_requests_total counter\n"
                        'bodies_http_requests_total{method="POST",route="/bodies",status="201"} 3\n'}}}})
    def metrics():
        """Requests by route and status, a latency histogram and bodies generated (this worker)."""
        return PlainTextResponse(service.metrics.render(service.model is not None), media_type=METRICS_CONTENT_TYPE)

    # -- model

    @app.get("/model", tags=["model"], response_model=ModelInfo, summary="The loaded model",
             responses=_problem_responses(503))
    def model_info():
        """Model version; every measurement with unit, description, valid range and mean-body value;
        input sets; rigs, solvers and output formats offered."""
        model = _ready_model()
        means = model.mean_values()
        ranges = model.ranges
        specs = {m["name"]: m for m in model.manifest["measurements"]}
        measurements = [{"name": n, "unit": model.measurements[n].unit,
                         "description": specs.get(n, {}).get("description", model.measurements[n].description),
                         "iso_8559_1": specs.get(n, {}).get("iso_8559_1"),
                         "min": ranges[n][0], "max": ranges[n][1], "mean": round(means[n], 4)} for n in model.names]
        return {"model_version": model.version, "measurements": measurements, "input_sets": model.input_sets,
                "rigs": list(RIG_NAMES), "default_rig": DEFAULT_RIG, "solvers": list(SOLVERS),
                "default_solver": DEFAULT_SOLVER, "output_formats": list(OUTPUT_FORMATS),
                "units": model.manifest.get("units", {"length": "cm", "mass": "kg", "mesh": "m"}),
                "max_request_bytes": MAX_BODY_BYTES}

    # -- bodies

    def _glb_response(data: bytes, etag: str, body: dict, status: int = 200, extra: dict | None = None) -> Response:
        headers = {"ETag": etag, "X-Body-Id": body["id"],
                   "X-Body-Achieved": json.dumps(body["achieved"], separators=(",", ":")),
                   "Content-Disposition": f'inline; filename="body-{body["id"][:HASH_CHARS]}.glb"'}
        headers.update(extra or {})
        return Response(data, status_code=status, media_type=GLB, headers=headers)

    def _not_acceptable(request: Request, offered: tuple[str, ...]):
        raise ProblemError(406, "not-acceptable", f"this route produces {', '.join(offered)}; Accept was "
                           f"{request.headers.get('accept')!r}",
                           [{"field": "Accept", "reason": "no acceptable media type", "allowed": list(offered)}])

    glb_content = {GLB: {"schema": {"type": "string", "format": "binary"}}}

    @app.post(
        "/bodies", tags=["bodies"], status_code=201, response_model=BodyResponse, summary="Make a body",
        responses={
            201: {"description": "The body as JSON (`Accept: application/json`, the default).",
                  "headers": {"Location": {"description": "`/bodies/{id}`", "schema": {"type": "string"}}}},
            200: {"description": "The body as a rigged GLB (`Accept: model/gltf-binary`).", "content": glb_content,
                  "headers": {"X-Body-Id": {"description": "The body id.", "schema": {"type": "string"}},
                              "X-Body-Achieved": {"description": "Compact JSON of the achieved measurements "
                                                  "(cm, kg).", "schema": {"type": "string"}},
                              "ETag": {"description": "Strong validator of the GLB (hash of body id and rig).",
                                       "schema": {"type": "string"}}}},
            **_problem_responses(406, 413, 415, 422, 503)})
    def create_body(
        request: Request,
        spec: Annotated[BodyRequest, Body(openapi_examples={
            "height_weight": {"summary": "Height and weight", "value": {"measurements": {"height": 180, "weight": 80}}},
            "reference6": {"summary": "Six reference measurements, Mixamo rig", "value": {
                "measurements": {"height": 172.0, "chest_girth": 95.0, "waist_girth": 82.0, "hip_girth": 100.0,
                                 "leg_length": 80.0, "shoulder_girth": 115.0}, "rig": "mixamo", "solver": "forest"}},
            "strict": {"summary": "Refuse unmet measurements", "value": {
                "measurements": {"height": 160.0, "weight": 110.0}, "strict": True}},
            "mean": {"summary": "The mean body", "value": {}},
        })],
    ):
        """Make a body from any subset of measurements (cm, kg). Answers `201` with the body JSON and a
        `Location`, or with `Accept: model/gltf-binary`, `200` with the GLB itself."""
        media = negotiate(request.headers.get("accept"), OUTPUT_FORMATS)
        if media is None:
            _not_acceptable(request, OUTPUT_FORMATS)
        canon = service.canonical(spec.measurements, spec.rig, spec.solver, spec.strict)
        if media == GLB:
            data, etag, body = service.glb(canon, spec.rig)
            return _glb_response(data, etag, body, 200, {"Content-Location": body["links"]["glb"],
                                                         "Location": body["links"]["self"]})
        body, _ = service.body(canon)
        content = _json_bytes(body)
        return Response(content, status_code=201, media_type=JSON,
                        headers={"Location": body["links"]["self"], "ETag": _json_etag(content)})

    def _cached(request: Request, etag: str, vary: bool) -> Response | None:
        if _etag_matches(request.headers.get("if-none-match"), etag):
            headers = {"ETag": etag, "Cache-Control": IMMUTABLE}
            if vary:
                headers["Vary"] = "Accept"
            return Response(status_code=304, headers=headers)
        return None

    def _send_glb(request: Request, canon: dict, rig: str, vary: bool) -> Response:
        not_modified = _cached(request, glb_etag(encode_id(canon), rig), vary)
        if not_modified is not None:
            return not_modified  # answered without solving or encoding the body
        data, etag, body = service.glb(canon, rig)
        extra = {"Cache-Control": IMMUTABLE, **({"Vary": "Accept"} if vary else {})}
        return _glb_response(data, etag, body, 200, extra)

    glb_responses = {200: {"description": "The rigged GLB.", "content": glb_content,
                           "headers": {"ETag": {"description": "Strong validator (hash of body id and rig).",
                                                "schema": {"type": "string"}},
                                       "X-Body-Achieved": {"description": "Compact JSON of the achieved "
                                                           "measurements (cm, kg).", "schema": {"type": "string"}}}},
                     304: {"description": "Not modified (`If-None-Match` matched the ETag)."},
                     **_problem_responses(404, 406, 422, 503)}

    @app.get("/bodies/{body_id}.glb", tags=["bodies"], summary="A body as GLB", response_class=Response,
             responses=glb_responses)
    def get_body_glb(
        request: Request,
        body_id: Annotated[str, ID_PARAM],
        rig: Annotated[RigName | None, Query(description="Another rig than the one requested.",
                                              examples=["mixamo"])] = None,
    ):
        """The body's rigged GLB, recomputed from the id if not cached (immutable; `If-None-Match` -> 304)."""
        if negotiate(request.headers.get("accept"), (GLB,)) is None:
            _not_acceptable(request, (GLB,))
        canon = service.canon_of(body_id)
        return _send_glb(request, canon, rig or canon["r"], vary=False)

    @app.get("/bodies/{body_id}", tags=["bodies"], summary="A body", response_model=BodyResponse,
             responses={200: {"description": "The body as JSON, or as GLB with `Accept: model/gltf-binary`.",
                              "content": glb_content},
                        304: {"description": "Not modified (`If-None-Match` matched the ETag)."},
                        **_problem_responses(404, 406, 422, 503)})
    def get_body(request: Request, body_id: Annotated[str, ID_PARAM]):
        """The body of an id, recomputed from the id alone when not cached: the same on every replica and
        after restarts (immutable; `If-None-Match` -> 304)."""
        media = negotiate(request.headers.get("accept"), OUTPUT_FORMATS)
        if media is None:
            _not_acceptable(request, OUTPUT_FORMATS)
        canon = service.canon_of(body_id)
        if media == GLB:
            return _send_glb(request, canon, canon["r"], vary=True)
        body, _ = service.body(canon)
        content = _json_bytes(body)
        etag = _json_etag(content)
        return _cached(request, etag, True) or Response(
            content, media_type=JSON, headers={"ETag": etag, "Cache-Control": IMMUTABLE, "Vary": "Accept"})

    _install_openapi(app)
    return app


def _install_openapi(app: FastAPI) -> None:
    """Error responses documented as `application/problem+json`; generated once, model-independent."""
    base = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = base()
            for item in schema.get("paths", {}).values():
                for operation in item.values():
                    for code, response in operation.get("responses", {}).items():
                        content = response.get("content", {})
                        if code.isdigit() and int(code) >= 400 and JSON in content:
                            entry = content.pop(JSON)
                            entry["example"] = _problem_example(int(code))
                            content[problems.PROBLEM_JSON] = entry
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _problem_example(status: int) -> dict:
    examples = {
        404: ("body-not-found", "malformed body id (checksum mismatch)", "/bodies/0123", []),
        406: ("not-acceptable", "this route produces application/json, model/gltf-binary; Accept was 'text/html'",
              "/bodies", [{"field": "Accept", "reason": "no acceptable media type", "allowed": list(OUTPUT_FORMATS)}]),
        413: ("payload-too-large", f"request body of 70000 bytes exceeds the limit of {MAX_BODY_BYTES} bytes",
              "/bodies", [{"field": "body", "reason": "too large", "max": MAX_BODY_BYTES, "unit": "bytes"}]),
        415: ("unsupported-media-type", "request body must be application/json, got text/plain", "/bodies",
              [{"field": "Content-Type", "reason": "unsupported media type", "allowed": [JSON]}]),
        422: ("invalid-request", "measurements.height: 250.0 cm is outside the valid range", "/bodies",
              [{"field": "measurements.height", "reason": "250.0 cm is outside the valid range", "min": 148.96,
                "max": 190.01, "unit": "cm"}]),
        503: ("not-ready", "the body model is loading", "/model", []),
    }
    slug, detail, instance, errors = examples[status]
    return {"type": problems.problem_type(slug), "title": problems.PROBLEM_TYPES[slug][0], "status": status,
            "detail": detail, "instance": instance, "errors": errors, "request_id": "5f0c3b1e9a7d4c2e8b6a1d3f0e9c8b7a"}
