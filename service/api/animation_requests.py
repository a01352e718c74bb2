"""Reading `POST /bodies/{body_id}/animations`: a JSON body with a library `clip`, or a
multipart form with a BVH `file` and the options as fields. Size limits are checked before a
body is read (Content-Length) and while an upload streams in (the body guard of `middleware`);
errors are problems naming the field.

An uploaded file never sits whole in memory while it arrives: Starlette's form parser keeps at
most 1 MiB of it in memory before spilling to a temporary file, and it is copied from there in
1 MiB chunks (hashed on the way) to `<data>/uploads/`, whence the job's inputs are copied."""

from __future__ import annotations

import hashlib
import json
import uuid
from dataclasses import dataclass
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
CHUNK = 1 << 20


@dataclass(frozen=True)
class Upload:
    """An uploaded clip spooled to disk (the caller removes `path`)."""

    path: Path
    filename: str
    sha256: str
    size: int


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


async def _spool_upload(upload: UploadFile, spool_dir: Path) -> Upload:
    """The upload copied to `spool_dir` in chunks, hashed on the way; 413 past MAX_UPLOAD_BYTES."""
    spool_dir.mkdir(parents=True, exist_ok=True)
    path = spool_dir / f"{uuid.uuid4().hex}.bvh"
    digest, total = hashlib.sha256(), 0
    try:
        with open(path, "wb") as out:
            while chunk := await upload.read(CHUNK):
                total += len(chunk)
                if total > MAX_UPLOAD_BYTES:
                    raise _too_large("file", f"file exceeds the limit of {MAX_UPLOAD_BYTES} bytes")
                digest.update(chunk)
                out.write(chunk)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return Upload(path, Path(upload.filename or "upload.bvh").name[:200], digest.hexdigest(), total)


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


async def _multipart_request(request: Request, spool_dir: Path) -> tuple[AnimationRequest, Upload | None]:
    try:
        form = await request.form(max_files=1, max_fields=16, max_part_size=MAX_FORM_PART_BYTES)
    except ProblemError:  # the body guard's 413 / 408 while the body streamed in
        raise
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
            return options, None
        if isinstance(upload, str):
            raise invalid("file", "must be a file part (filename and content), not a text field")
        return options, await _spool_upload(upload, spool_dir)
    finally:
        await form.close()


async def parse_request(request: Request, spool_dir: Path) -> tuple[AnimationRequest, Upload | None]:
    """(options, the upload spooled under `spool_dir` or None)."""
    ctype = request.headers.get("content-type", "")
    media = ctype.split(";")[0].strip().lower()
    length = request.headers.get("content-length", "")
    if length.strip().isdigit() and int(length) > MAX_UPLOAD_BYTES:
        raise _too_large("body", f"request body of {int(length)} bytes exceeds the limit of {MAX_UPLOAD_BYTES} bytes")
    if media == JSON or (media.startswith("application/") and media.endswith("+json")):
        return await _json_request(request), None
    if media == MULTIPART:
        return await _multipart_request(request, spool_dir)
    raise ProblemError(415, "unsupported-media-type", f"request body must be {JSON} (with a library `clip`) or "
                       f"{MULTIPART} (with a BVH `file`), got {ctype or 'no Content-Type'}",
                       [{"field": "Content-Type", "reason": "unsupported media type", "allowed": [JSON, MULTIPART]}],
                       headers={"Accept-Post": f"{JSON}, {MULTIPART}"})


__all__ = ["parse_request", "invalid", "Upload"]
