"""RFC 9457 problem details: the one shape of every error the API answers.

`ProblemError` is raised by routes; the handlers installed by `install_handlers` turn it, FastAPI's
request-validation errors and Starlette's HTTP errors (unknown route, wrong method) into
`application/problem+json` with the request id. Problem `type`s are relative URIs under
`/problems/`, each documented at that address by the service itself (`GET /problems/{slug}`).
`PROBLEM_TYPES` is the one registry of them (body, job and animation problems alike), a literal
that nothing mutates.
"""

from __future__ import annotations

import json
import math
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.responses import Response

from service.api.http import PROBLEM_JSON
from service.body.model import SOLVERS
from service.body.prior import AGE_RANGE, SEXES
from service.jobs.store import FORMATS
from service.rig.rig import RIG_NAMES

# slug -> (title, explanation served at /problems/{slug})
PROBLEM_TYPES: dict[str, tuple[str, str]] = {
    "invalid-request": ("Invalid body request",
                        "The request could not be served as sent: each entry of `errors` names a field "
                        "(e.g. `measurements.height`) and the reason, with the valid range and unit for "
                        "out-of-range values and the allowed values for unknown names."),
    "unmet-measurements": ("Measurements not met",
                           "With `strict: true`, the model could not make a plausible body meeting every "
                           "requested measurement within tolerance (0.2 cm, 0.1 kg); `errors` names them "
                           "with the residual (achieved - requested)."),
    "body-not-found": ("Body not found",
                       "The body id is malformed, fails its checksum, or was made by another model version."),
    "bad-request": ("Bad request", "The request could not be parsed."),
    "not-found": ("Not found", "No resource at this address."),
    "method-not-allowed": ("Method not allowed", "The resource does not support this HTTP method."),
    "not-acceptable": ("Not acceptable",
                       "None of the media types in the Accept header can be produced by this route; "
                       "`errors[0].allowed` lists those it can."),
    "payload-too-large": ("Request body too large", "The request body exceeds the stated limit."),
    "unsupported-media-type": ("Unsupported media type", "Request bodies must be `application/json`."),
    "not-ready": ("Service not ready", "The body model is still loading (or failed to load); retry later."),
    "internal-error": ("Internal server error",
                       "An unexpected error; it was logged with the request id given here."),
    "invalid-bvh": ("Invalid BVH file",
                    "The motion file could not be read: `errors[0]` gives the reason and the 1-based `line` "
                    "of the file where it was found (none when it concerns the whole file)."),
    "worker-crashed": ("Animation worker crashed",
                       "The process computing this animation exited unexpectedly (a crash, or killed, e.g. for "
                       "running out of memory). Other jobs were not affected; request the animation again to "
                       "retry."),
    "job-timed-out": ("Animation timed out", "The animation took longer than the server's time limit per job."),
    "animation-refused": ("Animation refused",
                          "The clip cannot drive this body with these options: e.g. its skeleton is not a biped, "
                          "the time range is empty, or the result would have too many frames; `detail` says why."),
    "animation-error": ("Animation failed",
                        "Computing the animation raised an unexpected error; `detail` says which."),
    "input-lost": ("Job input lost",
                   "The stored input of an unfinished job was missing after a restart; request it again."),
    "job-not-found": ("Job not found", "No animation job has this id (or it was made on another data directory)."),
    "job-finished": ("Job already finished",
                     "The job is done or failed, so it can no longer be cancelled; a done animation stays "
                     "available at its result link."),
    "animation-not-found": ("Animation not found",
                            "No animation has this id in this format. Animations are made by "
                            "`POST /bodies/{body_id}/animations`; the `result` link of the job names the file."),
    "animation-not-ready": ("Animation not ready",
                            "The animation's job is still queued or running: poll `/jobs/{id}` (see Retry-After) "
                            "and fetch the result once its status is `done`."),
    "animation-unavailable": ("Animation unavailable",
                              "The animation's job failed or was cancelled, so there is no result; `/jobs/{id}` "
                              "has the reason. Requesting the animation again runs it again."),
    "clip-not-found": ("Clip not found", "No clip in the library has this id; `GET /clips` lists them."),
    "queue-full": ("Animation queue full",
                   "Too many animations are waiting; retry after the number of seconds in Retry-After."),
    "quota-exceeded": ("Animation quota exceeded",
                       "This API key (or client address) has as many unfinished animation jobs as it may; retry "
                       "after the number of seconds in Retry-After (the queue's measured pace)."),
    "rate-limited": ("Too many requests",
                     "This API key (or client address) sent more requests per second than allowed; retry after "
                     "the number of seconds in Retry-After."),
    "unauthorized": ("Unauthorized",
                     "The route needs an API key: send `Authorization: Bearer <key>` with a key the server "
                     "was given (`BODIES_API_KEYS` or the keys file); `/metrics` may need its own key."),
    "animation-expired": ("Animation expired",
                          "The animation's result was removed by the retention policy (`BODIES_RESULT_TTL`, "
                          "`BODIES_DATA_MAX_BYTES`); request the animation again to make it anew."),
    "request-timeout": ("Request timeout",
                        "The client did not send the request's headers (`BODIES_HEADER_TIMEOUT`) or body "
                        "(`BODIES_BODY_TIMEOUT`) within the server's limit; the connection is closed."),
    "rig-refused": ("Mesh cannot be rigged",
                    "The uploaded mesh could not be auto-rigged: unreadable, too large (file size, triangles), "
                    "units unknown, no interior (not closed enough to tell inside from outside) or not a "
                    "humanoid; `detail` says which."),
    "rig-not-found": ("Rig not found", "No rig has this id. Rigs are made by `POST /rigs`."),
    "rig-not-ready": ("Rig not ready", "The rig's job is still queued or running: poll `/jobs/{id}`."),
    "rig-unavailable": ("Rig unavailable", "The rig's job failed or was cancelled; `/jobs/{id}` has the reason."),
    "rig-expired": ("Rig expired", "The rig was removed by the retention policy; upload the mesh again."),
    "overloaded": ("Too many connections",
                   "The server holds as many open connections as it allows (`BODIES_MAX_CONNECTIONS`); retry "
                   "after the seconds in Retry-After."),
}

# request fields with a closed set of values: their validation errors list the allowed ones
ALLOWED_BY_FIELD: dict[str, list[str]] = {"rig": list(RIG_NAMES), "solver": list(SOLVERS), "format": list(FORMATS),
                                          "sex": list(SEXES)}
# request fields with a numeric range: their range errors give it (min, max, unit)
RANGE_BY_FIELD: dict[str, tuple[float, float, str]] = {"age": (*AGE_RANGE, "years")}


def problem_type(slug: str) -> str:
    """The problem's `type` URI (relative: served by this service at that address)."""
    return f"/problems/{slug}"


class FieldError(BaseModel):
    """One reason a request was refused."""

    model_config = ConfigDict(extra="allow")
    field: str = Field(description="Dotted path of the offending field, e.g. `measurements.height`, `rig`, `body`.")
    reason: str = Field(description="Why the value was refused.")
    min: float | None = Field(None, description="Lower bound of the valid range (in `unit`).")
    max: float | None = Field(None, description="Upper bound of the valid range (in `unit`).")
    unit: str | None = Field(None, description="Unit of the value and its range: `cm`, `kg` or `years`.")
    allowed: list[str] | None = Field(None, description="The values accepted for this field.")


class Problem(BaseModel):
    """RFC 9457 problem details (`application/problem+json`)."""

    model_config = ConfigDict(
        extra="allow",
        json_schema_extra={"examples": [{
            "type": "/problems/invalid-request", "title": "Invalid body request", "status": 422,
            "detail": "1 invalid field: measurements.height",
            "instance": "/bodies",
            "errors": [{"field": "measurements.height", "reason": "250.0 cm is outside the valid range",
                        "min": 148.96, "max": 190.01, "unit": "cm"}],
            "request_id": "5f0c3b1e9a7d4c2e8b6a1d3f0e9c8b7a",
        }]},
    )
    type: str = Field(description="URI reference identifying the problem type (documented at that address).")
    title: str = Field(description="Short summary of the problem type.")
    status: int = Field(description="The HTTP status code.")
    detail: str = Field(description="Explanation specific to this occurrence.")
    instance: str = Field(description="The request path this occurrence is about.")
    errors: list[FieldError] = Field(default_factory=list, description="Per-field reasons (may be empty).")
    request_id: str = Field(description="Also sent as the `X-Request-Id` header; quote it when reporting.")


class ProblemError(Exception):
    """Raise from a route to answer a problem."""

    def __init__(self, status: int, slug: str, detail: str, errors: list[dict] | None = None,
                 headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.status, self.slug, self.detail = status, slug, detail
        self.errors = errors or []
        self.headers = headers or {}


def _finite(value: Any) -> Any:
    """JSON-safe copy: NaN/inf (which strict JSON cannot carry) become strings."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def request_id_of(scope_or_request) -> str:
    scope = getattr(scope_or_request, "scope", scope_or_request)
    return scope.get("request_id", "")


def problem_body(status: int, slug: str, detail: str, instance: str, request_id: str,
                 errors: list[dict] | None = None) -> bytes:
    title = PROBLEM_TYPES.get(slug, (HTTPStatus(status).phrase, ""))[0]
    body = {"type": problem_type(slug), "title": title, "status": status, "detail": detail,
            "instance": instance, "errors": _finite(errors or []), "request_id": request_id}
    return json.dumps(body, allow_nan=False, separators=(",", ":")).encode()


def problem_response(status: int, slug: str, detail: str, instance: str, request_id: str,
                     errors: list[dict] | None = None, headers: dict[str, str] | None = None) -> Response:
    return Response(problem_body(status, slug, detail, instance, request_id, errors), status_code=status,
                    media_type=PROBLEM_JSON, headers=headers)


def _field(loc: tuple) -> str:
    parts = [str(p) for p in loc]
    if parts and parts[0] in ("body", "query", "path", "header"):
        parts = parts[1:]
    return ".".join(parts) or "body"


def validation_errors(exc: RequestValidationError) -> list[dict]:
    out = []
    for err in exc.errors():
        field = _field(tuple(err.get("loc", ())))
        kind = err.get("type", "")
        reason = err.get("msg", "invalid")
        if kind == "json_invalid":
            field = "body"
            reason = f"invalid JSON: {err.get('ctx', {}).get('error', 'decode error')}"
        elif kind == "finite_number":
            reason = "must be a finite number (NaN and infinity are not measurements)"
        entry = {"field": field, "reason": reason}
        if kind in ("literal_error", "enum") and field in ALLOWED_BY_FIELD:
            entry["allowed"] = ALLOWED_BY_FIELD[field]
        if kind in ("greater_than_equal", "less_than_equal") and field in RANGE_BY_FIELD:
            entry.update(zip(("min", "max", "unit"), RANGE_BY_FIELD[field]))
        out.append(entry)
    return out


METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


def _allowed_methods(request: Request) -> list[str]:
    """Every method some route fully serves at this path (Starlette's 405 names only the first
    route's). Probed through `matches`, which also sees into included routers."""
    routes = request.app.router.routes
    allowed = {m for m in METHODS if any(r.matches({**request.scope, "method": m})[0] == Match.FULL for r in routes)}
    if "GET" in allowed:
        allowed.add("HEAD")  # the request middleware serves HEAD as GET without the body
    return [m for m in METHODS if m in allowed]


def install_handlers(app: FastAPI) -> None:
    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError):
        return problem_response(exc.status, exc.slug, exc.detail, request.url.path, request_id_of(request),
                                exc.errors, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        errors = validation_errors(exc)
        detail = "; ".join(f"{e['field']}: {e['reason']}" for e in errors[:5]) + ("; ..." if len(errors) > 5 else "")
        return problem_response(422, "invalid-request", detail, request.url.path, request_id_of(request), errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        slug = {404: "not-found", 405: "method-not-allowed", 413: "payload-too-large",
                415: "unsupported-media-type"}.get(exc.status_code, "bad-request")
        detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no resource at {request.url.path}"
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            detail = f"{request.method} is not allowed on {request.url.path}"
            headers["Allow"] = ", ".join(_allowed_methods(request))
        return problem_response(exc.status_code, slug, detail, request.url.path, request_id_of(request),
                                headers=headers)
