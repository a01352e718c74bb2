"""API keys and CORS: who may call the API, and from which browser origins.

Keys come from `BODIES_API_KEYS` (plain, comma-separated) and `BODIES_API_KEYS_FILE` (one
`name:sha256-hex` line per key, so the file holds no usable secret). Only SHA-256 digests are kept
in memory; a presented key is hashed and looked up, so neither the comparison nor its timing
depends on the stored secret. A key's *principal* (its name, or `key-<first 12 hex of its hash>`
for plain keys) is what jobs and quotas are recorded under; the key itself is never stored.

`KeyGuard` is a pure ASGI middleware: with keys configured, every request but the public paths
(liveness, readiness, the studio page with its assets and the static API docs) needs
`Authorization: Bearer KEY`, else a 401 problem; `/metrics` takes `BODIES_METRICS_KEY` instead
when that is set. It puts the principal in `scope["principal"]` (None when keys are off).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path

from fastapi import FastAPI
from starlette.datastructures import Headers
from starlette.middleware.cors import CORSMiddleware

from service.api.problems import problem_response, request_id_of
from service.api.routers.studio import ASSETS_URL
from service.settings import Settings

PUBLIC_PATHS = frozenset({"/healthz", "/readyz", "/", "/studio", "/docs", "/docs/oauth2-redirect", "/openapi.json"})
PUBLIC_PREFIXES = (ASSETS_URL + "/", "/problems/")
METRICS_PATH = "/metrics"
HEX_DIGEST = re.compile(r"[0-9a-f]{64}")
NAME = re.compile(r"[A-Za-z0-9._@-]{1,64}")
CORS_METHODS = ["GET", "HEAD", "POST", "DELETE", "OPTIONS"]
CORS_HEADERS = ["Authorization", "Content-Type", "Accept", "If-None-Match", "X-Request-Id"]
CORS_EXPOSED = ["Location", "Retry-After", "ETag", "X-Request-Id", "X-Body-Achieved", "Content-Disposition"]


def digest(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def read_keys_file(path: Path) -> dict[str, str]:
    """digest -> name of each `name:sha256-hex` line; ValueError naming the line otherwise."""
    keys: dict[str, str] = {}
    for number, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, hexdigest = (part.strip() for part in line.rpartition(":"))
        if not sep or not NAME.fullmatch(name) or not HEX_DIGEST.fullmatch(hexdigest.lower()):
            raise ValueError(f"{path}:{number}: expected `name:sha256-hex-of-key`, e.g. `ci:{digest('example')}`")
        keys[hexdigest.lower()] = name
    return keys


@dataclass(frozen=True)
class KeyRing:
    """The accepted keys as digest -> principal, and the `/metrics` key's digest."""

    keys: dict[str, str] = field(default_factory=dict)
    metrics: str | None = None

    @classmethod
    def from_settings(cls, settings: Settings) -> KeyRing:
        keys = {digest(k.strip()): f"key-{digest(k.strip())[:12]}" for k in settings.api_keys.split(",") if k.strip()}
        if settings.api_keys_file is not None:
            keys.update(read_keys_file(settings.api_keys_file))
        return cls(keys, digest(settings.metrics_key) if settings.metrics_key else None)

    @property
    def enabled(self) -> bool:
        return bool(self.keys) or self.metrics is not None

    def principal(self, token: str | None) -> str | None:
        return self.keys.get(digest(token)) if token else None


def bearer(headers: Headers) -> str | None:
    scheme, _, token = headers.get("authorization", "").strip().partition(" ")
    return token.strip() or None if scheme.lower() == "bearer" else None


def is_public(path: str) -> bool:
    return path in PUBLIC_PATHS or path.startswith(PUBLIC_PREFIXES)


class KeyGuard:
    """Pure ASGI middleware: the key check (see the module docstring)."""

    def __init__(self, app, ring: KeyRing):
        self.app, self.ring = app, ring

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        scope["principal"] = None
        path = scope.get("path", "")
        if not self.ring.enabled or is_public(path):
            return await self.app(scope, receive, send)
        token = bearer(Headers(scope=scope))
        if path == METRICS_PATH and self.ring.metrics is not None:
            allowed = token is not None and digest(token) == self.ring.metrics
        else:
            scope["principal"] = self.ring.principal(token)
            allowed = scope["principal"] is not None
        if allowed:
            return await self.app(scope, receive, send)
        reason = "missing" if token is None else "not a valid key"
        response = problem_response(401, "unauthorized", f"this route needs `Authorization: Bearer <key>` ({reason})",
                                    path, request_id_of(scope), [{"field": "Authorization", "reason": reason}],
                                    headers={"WWW-Authenticate": 'Bearer realm="semantic-bodies"'})
        await response(scope, receive, send)


def install_security(app: FastAPI, settings: Settings) -> KeyRing:
    """The key guard, and CORS outside it (preflights carry no key; a 401 still gets its CORS headers)."""
    ring = KeyRing.from_settings(settings)
    app.add_middleware(KeyGuard, ring=ring)
    origins = [o.strip() for o in settings.cors_origins.split(",") if o.strip()]
    if origins:
        app.add_middleware(CORSMiddleware, allow_origins=origins, allow_methods=CORS_METHODS,
                           allow_headers=CORS_HEADERS, expose_headers=CORS_EXPOSED, max_age=600)
    return ring


__all__ = ["KeyRing", "KeyGuard", "install_security", "read_keys_file", "digest", "bearer", "is_public"]
