"""Body ids: a body id *is* its canonical request, so any replica recomputes the body from it.

An id is 12 hex characters of SHA-256 followed by the base64url (unpadded) of the compact,
key-sorted JSON `{"m": {name: value rounded to 1e-4, ...}, "r": rig, "s": solver, "t": strict,
"v": model_version}`, plus `"sex"` and `"age"` (rounded to 1e-4 years) only when the request gives
them, so the ids of requests without them are what they were before those inputs existed. Decoding
checks the checksum and that the payload is canonical, so one body has exactly one id.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import re

ROUND_DIGITS = 4  # requested values are canonicalised to 1e-4 cm / kg
HASH_CHARS = 12
MAX_ID_CHARS = 4096
DEFAULT_RIG = "game_engine"
DEFAULT_SOLVER = "refine"
CANON_KEYS = {"m", "r", "s", "t", "v"}
OPTIONAL_KEYS = {"sex", "age"}


def canonical_request(measurements: dict[str, float], rig: str, solver: str, strict: bool, version: str,
                      sex: str | None = None, age: float | None = None) -> dict:
    """The request as an id encodes it: sorted measurements rounded to 1e-4, plus the model version
    (and sex and age when given)."""
    m = {k: float(round(float(v), ROUND_DIGITS)) for k, v in sorted(measurements.items())}
    canon = {"m": m, "r": rig, "s": solver, "t": bool(strict), "v": version}
    if sex is not None:
        canon["sex"] = sex
    if age is not None:
        canon["age"] = float(round(float(age), ROUND_DIGITS))
    return canon


def _canonical_bytes(canon: dict) -> bytes:
    return json.dumps(canon, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def encode_id(canon: dict) -> str:
    payload = _canonical_bytes(canon)
    digest = hashlib.sha256(payload).hexdigest()[:HASH_CHARS]
    return digest + base64.urlsafe_b64encode(payload).decode().rstrip("=")


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number")


def _payload(body_id: str) -> bytes:
    """The checked JSON bytes of an id; ValueError when malformed or tampered with."""
    if len(body_id) <= HASH_CHARS or len(body_id) > MAX_ID_CHARS or not re.fullmatch(r"[0-9a-f]+", body_id[:HASH_CHARS]):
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
    return payload


def _well_formed(canon) -> bool:
    return (isinstance(canon, dict) and CANON_KEYS <= set(canon) <= CANON_KEYS | OPTIONAL_KEYS
            and isinstance(canon["m"], dict) and all(isinstance(v, float) for v in canon["m"].values())
            and isinstance(canon["t"], bool) and all(isinstance(canon[k], str) for k in "rsv")
            and isinstance(canon.get("sex", ""), str) and isinstance(canon.get("age", 0.0), float))


def decode_id(body_id: str) -> dict:
    """The canonical request of an id; ValueError when malformed or tampered with."""
    payload = _payload(body_id)
    try:
        canon = json.loads(payload, parse_constant=_reject_constant)
    except (ValueError, UnicodeDecodeError):
        raise ValueError("not a body id") from None
    if not _well_formed(canon):
        raise ValueError("not a body id")
    again = canonical_request(canon["m"], canon["r"], canon["s"], canon["t"], canon["v"], canon.get("sex"),
                              canon.get("age"))
    if _canonical_bytes(again) != payload:
        raise ValueError("not canonical")
    return canon


EXAMPLE_ID = encode_id(canonical_request({"height": 180.0}, DEFAULT_RIG, DEFAULT_SOLVER, False, "d84aa883f3df66d8"))

__all__ = ["canonical_request", "encode_id", "decode_id", "EXAMPLE_ID", "DEFAULT_RIG", "DEFAULT_SOLVER",
           "HASH_CHARS", "ROUND_DIGITS"]
