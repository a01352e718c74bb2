"""HTTP helpers and constants shared by every router: media types, cache headers, content
negotiation (Accept) and conditional requests (If-None-Match)."""

from __future__ import annotations

import math

JSON = "application/json"
GLB = "model/gltf-binary"
MULTIPART = "multipart/form-data"
PROBLEM_JSON = "application/problem+json"
IMMUTABLE = "public, max-age=31536000, immutable"
OUTPUT_FORMATS = (JSON, GLB)  # what the body routes produce
NDJSON = "application/x-ndjson"
MAX_BODY_BYTES = 64 * 1024  # request bodies (JSON); larger ones are answered 413
BATCH_PATH = "/bodies:batch"
MAX_BATCH_BYTES = 1024 * 1024  # 1,000 body requests of ~1 KB at most
BODIES_PATH = "/bodies"
JSON_BODY_PATHS = (BODIES_PATH, BATCH_PATH)  # POST bodies checked for JSON before routing


def is_json_media(content_type: str) -> bool:
    """Whether a Content-Type names JSON (`application/json` or any `application/*+json`)."""
    media = content_type.split(";")[0].strip().lower()
    return media == JSON or (media.startswith("application/") and media.endswith("+json"))


def _quality(params: list[str]) -> float:
    """The `q` weight of one Accept range, clamped to [0, 1]; a malformed weight counts as 1."""
    q = 1.0
    for param in params:
        key, _, value = param.partition("=")
        if key.strip().lower() == "q":
            try:
                q = float(value)
            except ValueError:
                q = 1.0
            if math.isnan(q):
                q = 1.0
            q = min(max(q, 0.0), 1.0)
    return q


def _ranges(accept: str) -> list[tuple[str, float]]:
    """(media range, quality) of each well-formed entry of an Accept header."""
    ranges = []
    for part in accept.split(","):
        fields = [f.strip() for f in part.split(";")]
        media = fields[0].lower()
        if "/" in media:
            ranges.append((media, _quality(fields[1:])))
    return ranges


def negotiate(accept: str | None, offered: tuple[str, ...] | list[str]) -> str | None:
    """The offered media type the Accept header prefers (RFC 9110: the most specific matching range
    sets the quality; ties go to the first offered); None when none is acceptable."""
    if not accept or not accept.strip():
        return offered[0]
    ranges = _ranges(accept)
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


def etag_matches(if_none_match: str | None, etag: str) -> bool:
    """Whether If-None-Match names `etag` (weak comparison, RFC 9110 13.1.2) or is `*`."""
    if not if_none_match:
        return False
    if if_none_match.strip() == "*":
        return True
    tags = [t.strip() for t in if_none_match.split(",")]
    return any((t[2:] if t.startswith("W/") else t) == etag for t in tags)


__all__ = ["JSON", "GLB", "MULTIPART", "PROBLEM_JSON", "NDJSON", "IMMUTABLE", "OUTPUT_FORMATS", "MAX_BODY_BYTES",
           "BATCH_PATH", "MAX_BATCH_BYTES", "JSON_BODY_PATHS", "BODIES_PATH", "is_json_media",
           "negotiate", "etag_matches"]
