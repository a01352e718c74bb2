"""Request-rate quotas: each API key (or, without keys, each client address) may send `rate`
requests per second, in bursts of up to `2 * rate` (at least one); more are answered 429 with the exact wait in
`Retry-After`. The job quota (unfinished jobs per key) is the job manager's (`QuotaExceeded`),
since only the shared store knows every replica's jobs.

The count is shared by every worker process and replica (`service.jobs.rates`: one atomic
statement per request in `<data>/rates.sqlite3`, or in the job store's PostgreSQL), so N workers
still allow a client `rate`, not N times it. If that database cannot answer, the request goes
through (a logged `rate_store_error`): the limit protects the service and must not take it down.
Liveness, readiness and metrics are never limited (orchestrators probe them), nor are the
studio's static files.
"""

from __future__ import annotations

import math

from starlette.concurrency import run_in_threadpool

from service.api.logs import log
from service.api.problems import problem_response, request_id_of
from service.api.security import is_public
from service.jobs.rates import SharedRate

UNLIMITED = frozenset({"/healthz", "/readyz", "/metrics"})


def client_of(scope) -> str:
    """The key's principal, else the client address (behind a proxy: uvicorn's proxy headers)."""
    principal = scope.get("principal")
    if principal is not None:
        return principal
    client = scope.get("client")
    return f"addr:{client[0]}" if client else "addr:unknown"


class RateGuard:
    """Pure ASGI middleware (inside the key guard, which names the principal)."""

    def __init__(self, app, limit: SharedRate | None):
        self.app, self.limit = app, limit

    @staticmethod
    async def _wait(limit: SharedRate, client: str) -> float:
        """The limit's answer, in a thread: a wait for another process's lock (SQLite) or the network
        (PostgreSQL) must not stall the event loop (inline, the load run lost throughput to it)."""
        try:
            return await run_in_threadpool(limit.take, client)
        except Exception as exc:  # noqa: BLE001 - any database error: let the request through, say so
            log.warning("rate store error", extra={"fields": {"event": "rate_store_error", "error": repr(exc)}})
            return 0.0

    async def __call__(self, scope, receive, send):
        path, limit = scope.get("path", ""), self.limit
        if scope["type"] != "http" or limit is None or path in UNLIMITED or is_public(path):
            return await self.app(scope, receive, send)
        wait = await self._wait(limit, client_of(scope))
        if wait <= 0:
            return await self.app(scope, receive, send)
        retry = max(1, math.ceil(wait))
        response = problem_response(429, "rate-limited", f"more than {limit.rate:g} requests per second; "
                                    f"retry in {retry} s", path, request_id_of(scope),
                                    [{"field": "Authorization", "reason": "rate", "max": limit.rate,
                                      "unit": "requests/s"}], headers={"Retry-After": str(retry)})
        await response(scope, receive, send)


__all__ = ["RateGuard", "client_of"]
