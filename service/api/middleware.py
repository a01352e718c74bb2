"""The request-context middleware (pure ASGI, outermost): request id, HEAD as GET, the body limit
(413) and `POST /bodies` content checks (415, undecodable JSON) before routing, a JSON log line and
metrics per request, and problem+json 500s for unexpected errors (logged with the traceback)."""

from __future__ import annotations

import json
import re
import time
import uuid

from starlette.datastructures import Headers, MutableHeaders
from starlette.responses import Response

from service.api.routers.animations import request_body_limit
from service.api.http import BATCH_PATH, JSON, JSON_BODY_PATHS, MAX_BATCH_BYTES, MAX_BODY_BYTES
from service.api.logs import log
from service.api.metrics import Metrics
from service.api.problems import problem_response

REQUEST_ID_RE = re.compile(r"[A-Za-z0-9._:-]{1,128}")
BODY_METHODS = ("POST", "PUT", "PATCH")


class _TooLarge(Exception):
    """The streamed request body went over its limit."""


def _request_id(headers: Headers) -> str:
    """The client's X-Request-Id when well-formed (for tracing across services), else a new one."""
    incoming = headers.get("x-request-id", "")
    return incoming if REQUEST_ID_RE.fullmatch(incoming) else uuid.uuid4().hex


def _too_large(size: str, limit: int, path: str, request_id: str) -> Response:
    return problem_response(413, "payload-too-large", f"request body {size} exceeds the limit of {limit} bytes",
                            path, request_id, [{"field": "body", "reason": "too large", "max": limit,
                                                "unit": "bytes"}], headers={"Connection": "close"})


async def _read_body(receive, limit: int) -> bytes | None:
    """The whole request body, None if the client disconnected; _TooLarge past `limit` bytes."""
    chunks, total, more = [], 0, True
    while more:
        message = await receive()
        if message["type"] != "http.request":
            return None
        chunk = message.get("body", b"")
        total += len(chunk)
        if total > limit:
            raise _TooLarge
        chunks.append(chunk)
        more = message.get("more_body", False)
    return b"".join(chunks)


def _json_body_problem(body: bytes, headers: Headers, path: str, request_id: str) -> Response | None:
    """415 for a body that is not JSON; 422 for what the JSON parser would choke on beyond syntax
    (bad UTF-8, absurd nesting). Syntax errors are left to the route, which reports the position."""
    ctype = headers.get("content-type", "")
    media = ctype.split(";")[0].strip().lower()
    if media != JSON and not (media.startswith("application/") and media.endswith("+json")):
        return problem_response(415, "unsupported-media-type", f"request body must be {JSON}, got "
                                f"{ctype or 'no Content-Type'}", path, request_id,
                                [{"field": "Content-Type", "reason": "unsupported media type", "allowed": [JSON]}],
                                headers={"Accept-Post": JSON})
    try:
        json.loads(body.decode("utf-8"))
    except UnicodeDecodeError as exc:
        return problem_response(422, "invalid-request", f"body: not UTF-8 ({exc.reason})", path, request_id,
                                [{"field": "body", "reason": "invalid JSON: not UTF-8"}])
    except RecursionError:
        return problem_response(422, "invalid-request", "body: JSON nested too deeply", path, request_id,
                                [{"field": "body", "reason": "invalid JSON: nested too deeply"}])
    except ValueError:
        pass
    return None


def _replaying(body: bytes, receive):
    """A `receive` that hands the buffered body to the app once, then defers to the real one."""
    sent = False

    async def replay():
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


async def checked_body(scope, receive, headers: Headers, request_id: str):
    """A `receive` replaying the buffered body, or the 413/415/422 problem response."""
    method, path = scope.get("method", "GET"), scope.get("path", "")
    if method not in BODY_METHODS:
        return receive
    post_body = path in JSON_BODY_PATHS and method == "POST"
    if post_body:
        scope["route_label"] = path  # for the metrics of requests refused before routing
    limit = MAX_BATCH_BYTES if path == BATCH_PATH else request_body_limit(method, path, MAX_BODY_BYTES)
    length = headers.get("content-length")
    if length is not None and length.strip().isdigit() and int(length) > limit:
        return _too_large(f"of {int(length)} bytes", limit, path, request_id)
    try:
        body = await _read_body(receive, limit)
    except _TooLarge:
        return _too_large("(streamed)", limit, path, request_id)
    if body is None:
        return receive  # disconnected: let the app see it
    problem = _json_body_problem(body, headers, path, request_id) if post_body and body else None
    return problem or _replaying(body, receive)


class RequestContext:
    """Pure ASGI middleware around the whole app (see the module docstring)."""

    def __init__(self, app, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = Headers(scope=scope)
        request_id = _request_id(headers)
        scope["request_id"] = request_id
        start = time.perf_counter()
        state = {"status": 500, "started": False}
        self.metrics.in_flight += 1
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

        try:
            await self._answer(scope, receive, send_wrapper, headers, request_id, state)
        finally:
            self.metrics.in_flight -= 1
            self._record(scope, method, state["status"], time.perf_counter() - start, request_id)

    async def _answer(self, scope, receive, send, headers: Headers, request_id: str, state: dict) -> None:
        """Run the app (or the early problem response); an unexpected error becomes a logged 500."""
        path = scope.get("path", "")
        try:
            replay = await checked_body(scope, receive, headers, request_id)
            if isinstance(replay, Response):
                await replay(scope, receive, send)
            else:
                await self.app(scope, replay, send)
        except Exception:  # noqa: BLE001 - the one place unexpected errors are answered
            log.exception("unhandled error", extra={"fields": {"event": "unhandled_error", "request_id": request_id,
                                                               "method": scope.get("method"), "path": path}})
            if not state["started"]:
                response = problem_response(500, "internal-error", f"unexpected error; quote request id {request_id}",
                                            path, request_id)
                await response(scope, receive, send)

    def _record(self, scope, method: str, status: int, seconds: float, request_id: str) -> None:
        """The request's metrics and its JSON log line (labelled by route template, bounded)."""
        route = getattr(scope.get("route"), "path", None) or scope.get("route_label", "unmatched")
        self.metrics.observe(method, route, status, seconds)
        log.info("request", extra={"fields": {
            "event": "request", "method": method, "path": scope.get("path", ""), "route": route,
            "status": status, "latency_ms": round(seconds * 1000, 2), "request_id": request_id}})


__all__ = ["RequestContext", "checked_body", "REQUEST_ID_RE"]
