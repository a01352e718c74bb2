"""The OpenAPI document's error responses and security: routes declare their errors with
`problem_responses(*codes)`, and `install_openapi` documents every 4xx/5xx as
`application/problem+json` with an example, and the API keys as HTTP bearer schemes: every
operation but the public ones (`security.PUBLIC_PATHS`: liveness, readiness) requires
`bearerAuth` and documents its 401; `/metrics` takes `metricsKey` or `bearerAuth`. Every operation
the rate quota limits (`quotas.UNLIMITED` and the public ones are not) documents its 429. One document
whether or not this server has keys or a quota (a server without keys ignores the header). The
document is generated once and does not depend on the model."""

from __future__ import annotations

import copy

from fastapi import FastAPI

from service.api.http import JSON, MAX_BODY_BYTES, NDJSON, OUTPUT_FORMATS, PROBLEM_JSON
from service.api.problems import PROBLEM_TYPES, Problem, problem_type
from service.api.quotas import UNLIMITED
from service.api.security import METRICS_PATH, is_public

EXAMPLE_REQUEST_ID = "5f0c3b1e9a7d4c2e8b6a1d3f0e9c8b7a"

DESCRIPTIONS = {
    400: "Malformed request.", 404: "Unknown or malformed body id.",
    406: "The Accept header allows no media type this route produces.",
    413: f"Request body over {MAX_BODY_BYTES} bytes.", 415: "Request body is not application/json.",
    422: "Invalid request: out-of-range or unknown measurement, wrong type, NaN/infinity, unknown "
         "rig or solver, or (strict) unmet measurements.",
    503: "The model is not loaded yet.",
    401: "No API key, or not one the server was given (only when the server has keys).",
    429: "More requests per second than this client's rate (`rate-limited`; per key, or per address "
         "without keys; `BODIES_QUOTA_RATE`, 0: off): retry after `Retry-After` seconds.",
}
BEARER, METRICS_BEARER, UNAUTHORIZED, RATE_LIMITED = "bearerAuth", "metricsKey", "Unauthorized", "RateLimited"
SECURITY_SCHEMES = {
    BEARER: {"type": "http", "scheme": "bearer",
             "description": "An API key, sent as `Authorization: Bearer <key>`. Required by every operation but "
                            "`/healthz` and `/readyz` when the server is given keys (`BODIES_API_KEYS`, "
                            "`BODIES_API_KEYS_FILE`); a server without keys ignores it. Jobs belong to the key that "
                            "made them; quotas count per key."},
    METRICS_BEARER: {"type": "http", "scheme": "bearer",
                     "description": "The `/metrics` key (`BODIES_METRICS_KEY`), as `Authorization: Bearer <key>`; "
                                    "without one, `/metrics` takes an API key like any other route."},
}
RETRY_AFTER = {"Retry-After": {"description": "Seconds to wait before retrying.",
                               "schema": {"type": "integer", "minimum": 1}}}
WWW_AUTHENTICATE = {"WWW-Authenticate": {"description": "`Bearer realm=\"semantic-bodies\"`",
                                         "schema": {"type": "string"}}}

# status -> (slug, detail, instance, errors) of the example problem documented for it
EXAMPLES = {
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
    401: ("unauthorized", "this route needs `Authorization: Bearer <key>` (missing)", "/bodies",
          [{"field": "Authorization", "reason": "missing"}]),
    429: ("rate-limited", "more than 50 requests per second; retry in 1 s", "/bodies",
          [{"field": "Authorization", "reason": "rate", "max": 50, "unit": "requests/s"}]),
}


def problem_responses(*codes: int) -> dict:
    """The `responses` entries of a route's error statuses (documented as problem+json)."""
    return {c: {"model": Problem, "description": DESCRIPTIONS[c]} for c in codes}


def problem_example(status: int) -> dict:
    """A fresh example document (shared objects would become YAML anchors in `openapi.yaml`)."""
    slug, detail, instance, errors = EXAMPLES[status]
    return {"type": problem_type(slug), "title": PROBLEM_TYPES[slug][0], "status": status,
            "detail": detail, "instance": instance, "errors": copy.deepcopy(errors),
            "request_id": EXAMPLE_REQUEST_ID}


def _as_problems(schema: dict) -> dict:
    """FastAPI documents every response in the route's media type (JSON, or NDJSON for the batch):
    error responses become problem+json, with an example; a streamed line schema keeps only its
    `$ref` (FastAPI adds `type: string` beside it)."""
    for item in schema.get("paths", {}).values():
        for operation in item.values():
            for code, response in operation.get("responses", {}).items():
                content = response.get("content", {})
                if code.isdigit() and int(code) >= 400 and len(content) == 1 and PROBLEM_JSON not in content:
                    entry = content.pop(next(iter(content)))
                    entry["example"] = problem_example(int(code))
                    content[PROBLEM_JSON] = entry
                elif NDJSON in content and "$ref" in content[NDJSON].get("schema", {}):
                    content[NDJSON]["schema"].pop("type", None)
    return schema


def _inserted(responses: dict, code: str, response: dict) -> dict:
    """`responses` with `code` before the first higher status (the others keep their order)."""
    items = list(responses.items())
    at = next((i for i, (c, _) in enumerate(items) if c.isdigit() and int(c) > int(code)), len(items))
    return dict([*items[:at], (code, response), *items[at:]])


def _problem_component(status: int, headers: dict) -> dict:
    """A shared error response (referenced by the operations, so the document states it once)."""
    return {"description": DESCRIPTIONS[status], "headers": copy.deepcopy(headers),
            "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"},
                                       "example": problem_example(status)}}}


def _rate_limited(operation: dict) -> None:
    """The rate quota's 429 on a limited operation: the shared response, or, where the route already
    documents a 429 (the job quota, a full queue), that one with the rate's case and `Retry-After`."""
    responses = operation.get("responses", {})
    if "429" not in responses:
        operation["responses"] = _inserted(responses, "429", {"$ref": f"#/components/responses/{RATE_LIMITED}"})
        return
    own = responses["429"]
    own["description"] = f"{own['description'].rstrip('.')}; or {DESCRIPTIONS[429][0].lower()}{DESCRIPTIONS[429][1:]}"
    own["headers"] = copy.deepcopy(RETRY_AFTER)


def _secured(schema: dict) -> dict:
    """The bearer schemes, each operation's `security` (empty for the public ones) and its 401, and
    the rate quota's 429 on every operation it limits (shared responses, referenced)."""
    components = schema.setdefault("components", {})
    components["securitySchemes"] = copy.deepcopy(SECURITY_SCHEMES)
    components["responses"] = {UNAUTHORIZED: _problem_component(401, WWW_AUTHENTICATE),
                               RATE_LIMITED: _problem_component(429, RETRY_AFTER)}
    for path, item in schema.get("paths", {}).items():
        for operation in item.values():
            if is_public(path):
                operation["security"] = []
                continue
            operation["security"] = [{METRICS_BEARER: []}, {BEARER: []}] if path == METRICS_PATH else [{BEARER: []}]
            operation["responses"] = _inserted(operation.get("responses", {}), "401",
                                               {"$ref": f"#/components/responses/{UNAUTHORIZED}"})
            if path not in UNLIMITED:
                _rate_limited(operation)
    return schema


def install_openapi(app: FastAPI) -> None:
    """`app.openapi()` with the error responses as problem+json and the key schemes; generated once."""
    base = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            app.openapi_schema = _secured(_as_problems(base()))
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


__all__ = ["install_openapi", "problem_responses", "problem_example"]
