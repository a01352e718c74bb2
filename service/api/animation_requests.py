"""Reading `POST /bodies/{body_id}/animations`: a JSON body with a library `clip`, or a
multipart form with a BVH `file` and the options as fields. Size limits are checked before a
body is read (Content-Length) and while an upload streams in; errors are problems naming the field."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from starlette.datastructures import UploadFile

from service.api.animation_schemas import MAX_UPLOAD_BYTES, AnimationRequest
from service.api.http import JSON, MULTIPART
from service.api.problems import ProblemError

MAX_FORM_PART_BYTES = 64 * 1024  # each non-file form field


def invalid(field: str, reason: str, slug: str = "invalid-request", **extra: Any) -> ProblemError:
    """A 422 naming the offending field."""
    return ProblemError(422, slug, f"{field}: {reason}", [{"field": field, "reason": reason, **extra}])


def _too_large(field: str, detail: str) -> ProblemError:
    return ProblemError(413, "payload-too-large", detail,
                        [{"field": field, "reason": "too large", "max": MAX_UPLOAD_BYTES, "unit": "bytes"}])


def _validated(raw: dict, loc: str) -> AnimationRequest:
    """The options, or FastAPI's own validation error (the same problem as for any route's body)."""
    try:
        return AnimationRequest.model_validate(raw)
    except ValidationError as exc:
        errors = [{**e, "loc": (loc, *e["loc"])} for e in exc.errors(include_url=False)]
        raise RequestValidationError(errors) from None


def _form_value(value: str) -> Any:
    value = value.strip()
    return None if value == "" or value.lower() == "null" else value


async def _read_upload(upload: UploadFile) -> bytes:
    chunks, total = [], 0
    while chunk := await upload.read(1 << 20):
        total += len(chunk)
        if total > MAX_UPLOAD_BYTES:
            raise _too_large("file", f"file exceeds the limit of {MAX_UPLOAD_BYTES} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


async def _json_request(request: Request) -> AnimationRequest:
    body = await request.body()
    try:
        raw = json.loads(body.decode("utf-8")) if body.strip() else {}
    except UnicodeDecodeError:
        raise invalid("body", "invalid JSON: not UTF-8") from None
    except RecursionError:
        raise invalid("body", "invalid JSON: nested too deeply") from None
    except ValueError as exc:
        raise invalid("body", f"invalid JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise invalid("body", "must be a JSON object")
    return _validated(raw, "body")


async def _multipart_request(request: Request) -> tuple[AnimationRequest, bytes | None, str | None]:
    try:
        form = await request.form(max_files=1, max_fields=16, max_part_size=MAX_FORM_PART_BYTES)
    except Exception as exc:  # noqa: BLE001 - malformed multipart bodies
        raise invalid("body", f"invalid multipart/form-data: {exc}") from None
    try:
        upload = form.get("file")
        raw = {k: _form_value(v) for k, v in form.multi_items() if k != "file" and isinstance(v, str)}
        files = [k for k, v in form.multi_items() if not isinstance(v, str) and k != "file"]
        if files:
            raise invalid(files[0], "unexpected file field (the BVH goes in `file`)")
        options = _validated({k: v for k, v in raw.items() if v is not None}, "body")
        if upload is None:
            return options, None, None
        if isinstance(upload, str):
            raise invalid("file", "must be a file part (filename and content), not a text field")
        data = await _read_upload(upload)
        return options, data, Path(upload.filename or "upload.bvh").name[:200]
    finally:
        await form.close()


async def parse_request(request: Request) -> tuple[AnimationRequest, bytes | None, str | None]:
    """(options, uploaded bytes or None, upload file name)."""
    ctype = request.headers.get("content-type", "")
    media = ctype.split(";")[0].strip().lower()
    length = request.headers.get("content-length", "")
    if length.strip().isdigit() and int(length) > MAX_UPLOAD_BYTES:
        raise _too_large("body", f"request body of {int(length)} bytes exceeds the limit of {MAX_UPLOAD_BYTES} bytes")
    if media == JSON or (media.startswith("application/") and media.endswith("+json")):
        return await _json_request(request), None, None
    if media == MULTIPART:
        return await _multipart_request(request)
    raise ProblemError(415, "unsupported-media-type", f"request body must be {JSON} (with a library `clip`) or "
                       f"{MULTIPART} (with a BVH `file`), got {ctype or 'no Content-Type'}",
                       [{"field": "Content-Type", "reason": "unsupported media type", "allowed": [JSON, MULTIPART]}],
                       headers={"Accept-Post": f"{JSON}, {MULTIPART}"})


__all__ = ["parse_request", "invalid"]
