"""The app's pure ASGI middlewares.

`RequestContext` (outermost): request id, HEAD as GET, a JSON log line and metrics per request,
and problem+json 500s for unexpected errors (logged with the traceback).

`BodyGuard` (innermost, after the key check and the quotas, so a refused client sends no body
into memory): the body limit (413) and the body read timeout (408), and the `POST /bodies`
content checks (415, undecodable JSON) before routing; a well-formed `POST /bodies` is answered
there by the app's fast path (`service.api.fast_bodies`) without routing. JSON bodies (64 KiB at most) are buffered;
uploads are not: they stream through to the route, counted and timed chunk by chunk."""

from __future__ import annotations

import asyncio
import json
import re
import time
import uuid
from collections.abc import Callable

from starlette.datastructures import Headers, MutableHeaders
from starlette.responses import Response

from service.api.routers.animations import is_upload, request_body_limit
from service.api.http import (BATCH_PATH, BODIES_PATH, JSON, JSON_BODY_PATHS, MAX_BATCH_BYTES, MAX_BODY_BYTES,
                              is_json_media)
from service.api.logs import log
from service.api.metrics import Metrics
from service.api.problems import ProblemError, problem_response

REQUEST_ID_RE = re.compile(r"[A-Za-z0-9._:-]{1,128}")
FastAnswer = Callable[[dict, bytes, Headers], "Response | None"]  # (scope, body, headers) -> answer or None
BODY_METHODS = ("POST", "PUT", "PATCH")


class _TooLarge(Exception):
    """The streamed request body went over its limit."""


class _TooSlow(Exception):
    """The request body did not arrive within the body timeout."""


CLOSE = {"Connection": "close"}


def _request_id(headers: Headers) -> str:
    """The client's X-Request-Id when well-formed (for tracing across services), else a new one."""
    incoming = headers.get("x-request-id", "")
    return incoming if REQUEST_ID_RE.fullmatch(incoming) else uuid.uuid4().hex


def _too_large(size: str, limit: int, path: str, request_id: str) -> Response:
    return problem_response(413, "payload-too-large", f"request body {size} exceeds the limit of {limit} bytes",
                            path, request_id, [{"field": "body", "reason": "too large", "max": limit,
                                                "unit": "bytes"}], headers={"Connection": "close"})


async def _timed(receive, deadline: float):
    """The next message, _TooSlow once the loop's clock passes `deadline`."""
    try:
        return await asyncio.wait_for(receive(), max(deadline - asyncio.get_running_loop().time(), 0.001))
    except asyncio.TimeoutError:
        raise _TooSlow from None


def _too_slow(path: str, request_id: str, seconds: float) -> Response:
    return problem_response(408, "request-timeout", f"the request body did not arrive within {seconds:g} s", path,
                            request_id, [{"field": "body", "reason": "too slow", "max": seconds, "unit": "s"}],
                            headers=CLOSE)


async def _read_body(receive, limit: int, deadline: float) -> bytes | None:
    """The whole request body, None if the client disconnected; _TooLarge past `limit` bytes,
    _TooSlow past the deadline."""
    chunks, total, more = [], 0, True
    while more:
        message = await _timed(receive, deadline)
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
    if not is_json_media(ctype):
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


def _streaming(receive, limit: int, deadline: float, timeout: float):
    """A `receive` passing an upload through as it arrives: 413 / 408 problems (raised into the
    route reading it) past `limit` bytes or the deadline."""
    total, more = 0, True

    async def guarded():
        nonlocal total, more
        if not more:  # the body is in: later calls wait for a disconnect, untimed
            return await receive()
        try:
            message = await _timed(receive, deadline)
        except _TooSlow:
            raise ProblemError(408, "request-timeout", f"the request body did not arrive within {timeout:g} s",
                               [{"field": "body", "reason": "too slow", "max": timeout, "unit": "s"}], CLOSE) from None
        if message["type"] == "http.request":
            total += len(message.get("body", b""))
            more = message.get("more_body", False)
            if total > limit:
                raise ProblemError(413, "payload-too-large", f"request body (streamed) exceeds the limit of {limit} "
                                   "bytes", [{"field": "body", "reason": "too large", "max": limit, "unit": "bytes"}],
                                   CLOSE)
        return message

    return guarded


async def checked_body(scope, receive, headers: Headers, request_id: str, timeout: float,
                       fast: FastAnswer | None = None):
    """A `receive` replaying the buffered body (streaming an upload), or the 408/413/415/422 problem,
    or `fast`'s answer of a `POST /bodies` (when it gives one: see `service.api.fast_bodies`)."""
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
    deadline = asyncio.get_running_loop().time() + timeout
    if is_upload(method, path):
        return _streaming(receive, limit, deadline, timeout)
    try:
        body = await _read_body(receive, limit, deadline)
    except _TooLarge:
        return _too_large("(streamed)", limit, path, request_id)
    except _TooSlow:
        return _too_slow(path, request_id, timeout)
    if body is None:
        return receive  # disconnected: let the app see it
    if fast is not None and path == BODIES_PATH and body:
        answer = fast(scope, body, headers)
        if answer is not None:
            return answer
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
            await self._answer(scope, receive, send_wrapper, request_id, state)
        finally:
            self.metrics.in_flight -= 1
            self._record(scope, method, state["status"], time.perf_counter() - start, request_id)

    async def _answer(self, scope, receive, send, request_id: str, state: dict) -> None:
        """Run the app; an unexpected error becomes a logged 500."""
        path = scope.get("path", "")
        try:
            await self.app(scope, receive, send)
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


class BodyGuard:
    """Pure ASGI middleware: the request body's limits (see the module docstring)."""

    def __init__(self, app, body_timeout: float, fast: FastAnswer | None = None):
        self.app, self.body_timeout, self.fast = app, body_timeout, fast

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope.get("method") not in BODY_METHODS:
            return await self.app(scope, receive, send)
        replay = await checked_body(scope, receive, Headers(scope=scope), scope.get("request_id", ""),
                                    self.body_timeout, self.fast)
        if isinstance(replay, Response):
            return await replay(scope, receive, send)
        await self.app(scope, replay, send)


__all__ = ["RequestContext", "BodyGuard", "checked_body", "REQUEST_ID_RE"]
