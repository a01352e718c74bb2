"""Request-rate quotas: each API key (or, without keys, each client address) may send `rate`
requests per second, in bursts of up to `2 * rate`; more are answered 429 with the exact wait in
`Retry-After`. The job quota (unfinished jobs per key) is the job manager's (`QuotaExceeded`),
since only the shared store knows every replica's jobs.

A token bucket per client, in this process: with several worker processes a client's effective
rate is up to `rate` times their number (said in the README). Liveness, readiness and metrics are
never limited (orchestrators probe them), nor are the studio's static files.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict

from service.api.problems import problem_response, request_id_of
from service.api.security import is_public

UNLIMITED = frozenset({"/healthz", "/readyz", "/metrics"})
MAX_CLIENTS = 10_000  # buckets kept; the least recently seen client is forgotten first (it had a full bucket)


class TokenBuckets:
    """`take(client)`: 0 when the request may go, else the seconds until it could."""

    def __init__(self, rate: float, burst: float, clock=time.monotonic):
        self.rate, self.burst, self.clock = rate, burst, clock
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()  # client -> (tokens, at)

    def take(self, client: str) -> float:
        now = self.clock()
        tokens, at = self._buckets.pop(client, (self.burst, now))
        tokens = min(self.burst, tokens + (now - at) * self.rate)
        wait = 0.0
        if tokens >= 1.0:
            tokens -= 1.0
        else:
            wait = (1.0 - tokens) / self.rate
        self._buckets[client] = (tokens, now)
        if len(self._buckets) > MAX_CLIENTS:
            self._buckets.popitem(last=False)
        return wait


def client_of(scope) -> str:
    """The key's principal, else the client address (behind a proxy: uvicorn's proxy headers)."""
    principal = scope.get("principal")
    if principal is not None:
        return principal
    client = scope.get("client")
    return f"addr:{client[0]}" if client else "addr:unknown"


class RateGuard:
    """Pure ASGI middleware (inside the key guard, which names the principal)."""

    def __init__(self, app, rate: float):
        self.app = app
        self.buckets = TokenBuckets(rate, 2 * rate) if rate > 0 else None

    async def __call__(self, scope, receive, send):
        path = scope.get("path", "")
        if scope["type"] != "http" or self.buckets is None or path in UNLIMITED or is_public(path):
            return await self.app(scope, receive, send)
        wait = self.buckets.take(client_of(scope))
        if wait <= 0:
            return await self.app(scope, receive, send)
        retry = max(1, math.ceil(wait))
        response = problem_response(429, "rate-limited", f"more than {self.buckets.rate:g} requests per second; "
                                    f"retry in {retry} s", path, request_id_of(scope),
                                    [{"field": "Authorization", "reason": "rate", "max": self.buckets.rate,
                                      "unit": "requests/s"}], headers={"Retry-After": str(retry)})
        await response(scope, receive, send)


__all__ = ["TokenBuckets", "RateGuard", "client_of"]
