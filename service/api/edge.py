"""The HTTP edge: uvicorn's httptools protocol with a header read timeout, a connection cap and
problem+json for the errors uvicorn answers itself.

uvicorn times out idle keep-alive connections but not a request whose headers trickle in, so
1,000 clients sending a byte now and then held 1,000 connections open. `EdgeProtocol` arms a
timer when a connection opens and when a request's first byte arrives, and disarms it once the
headers are complete: past `BODIES_HEADER_TIMEOUT` the client gets a 408 and the connection is
closed. Past `BODIES_MAX_CONNECTIONS` open connections, a new one gets a 503 with Retry-After at
once (uvicorn's `limit_concurrency` answers plain text, and only once the headers are in).
uvicorn's own 400 for an unparsable request is sent as problem+json. The body read timeout is
the ASGI body guard's (`middleware.BodyGuard`); `serve` passes the protocol to uvicorn by name.

uvicorn writes a response's status line and headers, then its body, as two sends: the client wakes
twice, and on a machine whose cores the client shares each wake-up can preempt the server.
`CoalescingTransport` joins the writes of one event-loop turn into one send.
"""

from __future__ import annotations

import asyncio
import uuid
from functools import lru_cache
from http import HTTPStatus

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from service.api.http import PROBLEM_JSON
from service.api.problems import problem_body
from service.settings import Settings

PROTOCOL = "service.api.edge:EdgeProtocol"


@lru_cache(maxsize=1)
def limits() -> tuple[float, int]:
    """(header timeout in seconds, connection cap) of this process, read once."""
    settings = Settings()
    return settings.header_timeout, settings.max_connections


def raw_problem(status: int, slug: str, detail: str, extra: dict[str, str] | None = None) -> bytes:
    """A whole HTTP/1.1 problem response that closes the connection, for the protocol to write."""
    body = problem_body(status, slug, detail, "", uuid.uuid4().hex)
    head = [f"HTTP/1.1 {status} {HTTPStatus(status).phrase}", f"content-type: {PROBLEM_JSON}",
            f"content-length: {len(body)}", "connection: close", *(f"{k}: {v}" for k, v in (extra or {}).items())]
    return ("\r\n".join(head) + "\r\n\r\n").encode("ascii") + body


class CoalescingTransport:
    """A connection's transport whose writes within one event-loop turn reach the socket as one
    `writelines` at the end of the turn (a response's head and body are written in one turn: the
    ASGI sends between them do not wait); `close` sends what is pending first. Everything else is
    the wrapped transport's."""

    def __init__(self, transport: asyncio.Transport, loop: asyncio.AbstractEventLoop):
        self._transport, self._loop, self._pending = transport, loop, []

    def write(self, data: bytes) -> None:
        if not self._pending:
            self._loop.call_soon(self._flush)
        self._pending.append(data)

    def _flush(self) -> None:
        pending, self._pending = self._pending, []
        if pending and not self._transport.is_closing():
            self._transport.writelines(pending)

    def close(self) -> None:
        self._flush()
        self._transport.close()

    def __getattr__(self, name: str):
        return getattr(self._transport, name)


class EdgeProtocol(HttpToolsProtocol):
    """See the module docstring."""

    _header_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self.transport = CoalescingTransport(transport, self.loop)  # type: ignore[assignment]
        timeout, cap = limits()
        if len(self.connections) > cap:
            self._refuse(503, "overloaded", f"more than {cap} open connections; retry shortly", {"retry-after": "1"})
            return
        self._arm(timeout)

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._arm(limits()[0])

    def on_headers_complete(self) -> None:
        self._disarm()
        super().on_headers_complete()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def send_400_response(self, msg: str) -> None:
        self._disarm()
        self._refuse(400, "bad-request", f"the request could not be parsed as HTTP/1.1 ({msg.rstrip('.')})")

    def _arm(self, timeout: float) -> None:
        self._disarm()
        self._header_timer = self.loop.call_later(timeout, self._headers_too_slow, timeout)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _headers_too_slow(self, timeout: float) -> None:
        self._header_timer = None
        if self.cycle is None or self.cycle.response_complete:  # no request of ours is being answered
            self._refuse(408, "request-timeout", f"the request headers did not arrive within {timeout:g} s")

    def _refuse(self, status: int, slug: str, detail: str, extra: dict[str, str] | None = None) -> None:
        if not self.transport.is_closing():
            self.transport.write(raw_problem(status, slug, detail, extra))
            self.transport.close()


__all__ = ["EdgeProtocol", "CoalescingTransport", "PROTOCOL", "limits", "raw_problem"]
