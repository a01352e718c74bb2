"""Animation routes: animate a body with a library clip or an uploaded BVH, as an asynchronous job.

    POST   /bodies/{body_id}/animations   JSON {"clip": id, ...options} or multipart (`file` + options)
                                          -> 202 job (200 when an identical animation is already done)
    GET    /jobs/{job_id}                 status, progress, error (problem+json), links
    DELETE /jobs/{job_id}                 cancel: 204 (also when already cancelled); 409 when done/failed
    GET    /animations/{id}.glb | .npz    the result: immutable, ETag, If-None-Match -> 304;
                                          404 unknown (or made in the other format);
                                          409 `animation-not-ready` (+ Retry-After) while queued/running,
                                          409 `animation-unavailable` when the job failed or was cancelled
    GET    /clips                         the clip library (built-in and imported clips)
    GET    /clips/{clip_id}.bvh           a library clip's BVH

The job id is also the animation id: a hash of (body id, clip SHA-256, options, rig), so the same
request gives the same id on any replica sharing the data dir and after restarts.

Uploads are checked synchronously before anything is queued: size (over `MAX_UPLOAD_BYTES`: 413),
then `parse_bvh` (422 `invalid-bvh`, naming the line and the reason), then the time range against
the clip's duration. The work itself runs in the `JobManager`'s worker processes, never in the
request handler.

`animation_router(service, manager, library)` builds the router; `mount_animations(app, service)`
also makes the manager and library from the environment (`BODIES_DATA`, `BODIES_CLIPS`,
`BODIES_ANIMATION_WORKERS`, `BODIES_ANIMATION_QUEUE`, `BODIES_ANIMATION_TIMEOUT`,
`BODIES_ANIMATION_WORK`) and includes the router.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

from fastapi import APIRouter, FastAPI, Path as PathParam, Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.responses import FileResponse, Response

from service.api import problems
from service.api.problems import ProblemError
from service.motion.bvh import MIB, BvhError, BvhLimits, parse_bvh
from service.motion.clips import CLIP_ID, ClipLibrary, default_library_dir
from service.motion.jobs import (CANCELLED, DONE, FAILED, FORMATS, JOB_PROBLEMS, QUEUED, RUNNING, STATES, Job,
                                 JobFinished, JobManager, JobNotFound, ManagerClosed, QueueFull, canonical_options)
from service.rig.rig import RIG_NAMES

MAX_UPLOAD_BYTES = 16 * MIB  # uploaded BVH files (the whole multipart request)
UPLOAD_PATH = re.compile(r"/bodies/[^/]+/animations")
UPLOAD_LIMITS = BvhLimits(max_bytes=MAX_UPLOAD_BYTES)
WORK_ENV = "BODIES_ANIMATION_WORK"
JSON = "application/json"
MULTIPART = "multipart/form-data"
PROBLEM_JSON = problems.PROBLEM_JSON
IMMUTABLE = "public, max-age=31536000, immutable"
MAX_FPS = 240.0
POLL_AFTER_S = "1"
EXAMPLE_JOB = "3f9c1e0b7a5d4c2e8b6a1d3f0e9c8b7a"
EXAMPLE_POST = "/bodies/0123456789abeyJtIjp7fX0/animations"

problems.PROBLEM_TYPES.update(JOB_PROBLEMS)
problems.PROBLEM_TYPES.update({
    "job-not-found": ("Job not found", "No animation job has this id (or it was made on another data directory)."),
    "job-finished": ("Job already finished",
                     "The job is done or failed, so it can no longer be cancelled; a done animation stays "
                     "available at its result link."),
    "animation-not-found": ("Animation not found",
                            "No animation has this id in this format. Animations are made by "
                            "`POST /bodies/{body_id}/animations`; the `result` link of the job names the file."),
    "animation-not-ready": ("Animation not ready",
                            "The animation's job is still queued or running: poll `/jobs/{id}` (see Retry-After) "
                            "and fetch the result once its status is `done`."),
    "animation-unavailable": ("Animation unavailable",
                              "The animation's job failed or was cancelled, so there is no result; `/jobs/{id}` "
                              "has the reason. Requesting the animation again runs it again."),
    "clip-not-found": ("Clip not found", "No clip in the library has this id; `GET /clips` lists them."),
    "queue-full": ("Animation queue full",
                   "Too many animations are waiting; retry after the number of seconds in Retry-After."),
})
problems.ALLOWED_BY_FIELD.update({"format": list(FORMATS), "rig": list(RIG_NAMES)})


def is_upload(method: str, path: str) -> bool:
    """Requests whose body may be up to MAX_UPLOAD_BYTES (instead of the API's JSON limit)."""
    return method == "POST" and UPLOAD_PATH.fullmatch(path) is not None


def request_body_limit(method: str, path: str, default: int) -> int:
    return MAX_UPLOAD_BYTES if is_upload(method, path) else default


# ----------------------------------------------------------------------------- schemas

class AnimationRequest(BaseModel):
    """How to animate a body. Send it as JSON with a library `clip`, or as the fields of a
    `multipart/form-data` request whose `file` part is a BVH file."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"clip": "walk", "fps": 30, "start": None, "end": None, "in_place": False, "format": "glb",
         "rig": "game_engine"}]})
    clip: str | None = Field(None, description="Id of a library clip (`GET /clips`); not with a `file` upload.",
                             examples=["walk"])
    fps: float = Field(30.0, gt=0, le=MAX_FPS, allow_inf_nan=False,
                       description="Frame rate the clip is resampled to (frames per second).")
    start: float | None = Field(None, ge=0, allow_inf_nan=False,
                                description="First second of the clip to use (default: its start).")
    end: float | None = Field(None, gt=0, allow_inf_nan=False,
                              description="Last second of the clip to use (default: its end).")
    in_place: bool = Field(False, description="Remove the horizontal root motion (walk on the spot).")
    format: Literal["glb", "npz"] = Field(
        "glb", description="`glb`: the rigged body with the animation (`model/gltf-binary`); `npz`: numpy arrays "
                           "of the joint tracks.")
    rig: Literal[RIG_NAMES] | None = Field(  # type: ignore[valid-type]
        None, description="Skeleton to animate (default: the body's own rig).")


def _form_fields() -> dict:
    """The multipart form fields: AnimationRequest's options with the same constraints (one source)."""
    props = AnimationRequest.model_json_schema()["properties"]
    fields = {}
    for name in ("fps", "start", "end", "in_place", "format", "rig"):
        spec = dict(props[name])
        spec.pop("title", None)
        choices = [s for s in spec.pop("anyOf", []) if s.get("type") != "null"]
        if choices:  # optional fields: a form omits them rather than sending null
            spec.update(choices[0])
        if spec.get("default", 0) is None:
            del spec["default"]
        fields[name] = spec
    return fields


class JobLinks(BaseModel):
    self: str = Field(description="This job: `/jobs/{job_id}`.")
    result: str = Field(description="The animation once `status` is `done`: `/animations/{job_id}.{format}`.")
    body: str = Field(description="The animated body.")


class JobResult(BaseModel):
    media_type: str
    bytes: int
    frames: int | None = None
    fps: float | None = None
    duration_s: float | None = None
    etag: str


class JobResponse(BaseModel):
    """An animation job. `job_id` is also the animation's id."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "job_id": "3f9c1e0b7a5d4c2e8b6a1d3f0e9c8b7a", "status": "running", "progress": 0.42,
        "created": "2025-01-01T12:00:00.000Z", "updated": "2025-01-01T12:00:01.250Z",
        "body_id": "0123456789abeyJtIjp7fX0", "rig": "game_engine",
        "clip": {"source": "library", "id": "walk", "sha256": "5e1f...", "bytes": 41234},
        "options": {"fps": 30.0, "start": None, "end": None, "in_place": False, "format": "glb"},
        "error": None, "result": None,
        "links": {"self": "/jobs/3f9c1e0b7a5d4c2e8b6a1d3f0e9c8b7a",
                  "result": "/animations/3f9c1e0b7a5d4c2e8b6a1d3f0e9c8b7a.glb",
                  "body": "/bodies/0123456789abeyJtIjp7fX0"}}]})
    job_id: str
    status: Literal[STATES]  # type: ignore[valid-type]
    progress: float = Field(description="0 to 1.")
    created: str = Field(description="ISO 8601, UTC.")
    updated: str = Field(description="ISO 8601, UTC.")
    body_id: str
    rig: str
    clip: dict[str, Any] = Field(description="Where the motion came from: `source` (`library` or `upload`), "
                                             "library `id` or upload `filename`, `sha256`, `bytes`.")
    options: dict[str, Any]
    error: dict[str, Any] | None = Field(None, description="Why the job failed: an RFC 9457 problem document.")
    result: JobResult | None = Field(None, description="The finished animation (when `status` is `done`).")
    links: JobLinks


class ClipInfo(BaseModel):
    id: str
    name: str
    description: str
    duration_s: float
    fps: float
    joints: int
    frames: int
    loop: bool
    builtin: bool
    links: dict[str, str]


class ClipList(BaseModel):
    clips: list[ClipInfo]

    model_config = ConfigDict(json_schema_extra={"examples": [{"clips": [{
        "id": "walk", "name": "walk", "description": "A steady walk cycle.", "duration_s": 3.0, "fps": 30.0,
        "joints": 22, "frames": 90, "loop": True, "builtin": True,
        "links": {"bvh": "/clips/walk.bvh"}}]}]})


# ----------------------------------------------------------------------------- helpers

def _iso(t: float | None) -> str | None:
    if t is None:
        return None
    return datetime.fromtimestamp(t, timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def result_link(job: Job) -> str:
    return f"/animations/{job.id}.{job.format}"


def job_json(job: Job) -> dict:
    result = None
    if job.state == DONE:
        meta = job.meta or {}
        result = {"media_type": job.media_type, "bytes": meta.get("bytes"), "frames": meta.get("frames"),
                  "fps": meta.get("fps"), "duration_s": meta.get("duration_s"), "etag": _etag(job)}
    return {"job_id": job.id, "status": job.state, "progress": round(float(job.progress), 4),
            "created": _iso(job.created), "updated": _iso(job.updated), "body_id": job.body_id, "rig": job.rig,
            "clip": job.clip, "options": job.options, "error": job.error, "result": result,
            "links": {"self": f"/jobs/{job.id}", "result": result_link(job), "body": f"/bodies/{job.body_id}"}}


def _etag(job: Job) -> str:
    return f'"{(job.meta or {}).get("sha256", job.id)[:32]}"'


def _problem_doc(status: int, slug: str, description: str, detail: str, instance: str = "/jobs/" + EXAMPLE_JOB,
                 errors: list[dict] | None = None) -> dict:
    title = problems.PROBLEM_TYPES.get(slug, ("", ""))[0]
    example = {"type": problems.problem_type(slug), "title": title, "status": status, "detail": detail,
               "instance": instance, "errors": errors or [],
               "request_id": "5f0c3b1e9a7d4c2e8b6a1d3f0e9c8b7a"}
    return {"description": description,
            "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}, "example": example}}}


ANIM = f"/animations/{EXAMPLE_JOB}.glb"
DOCS = {
    "body404": _problem_doc(404, "body-not-found", "Unknown or malformed body id.",
                            "malformed body id (checksum mismatch)", EXAMPLE_POST),
    "job404": _problem_doc(404, "job-not-found", "No job has this id.", f"no job {EXAMPLE_JOB}"),
    "anim404": _problem_doc(404, "animation-not-found", "No animation has this id in this format.",
                            f"no animation {EXAMPLE_JOB}", ANIM),
    "anim409": _problem_doc(409, "animation-not-ready", "Not finished yet (`animation-not-ready`, with "
                            "Retry-After), or failed or cancelled (`animation-unavailable`).",
                            f"the animation is still running (42 %); poll /jobs/{EXAMPLE_JOB}", ANIM,
                            [{"field": "status", "reason": "running"}]),
    "job409": _problem_doc(409, "job-finished", "The job is done or failed: it cannot be cancelled.",
                           f"job {EXAMPLE_JOB} has already finished (done)"),
    "clip404": _problem_doc(404, "clip-not-found", "No library clip has this id.", "no clip 'moonwalk'",
                            "/clips/moonwalk.bvh"),
    "413": _problem_doc(413, "payload-too-large", f"Upload over {MAX_UPLOAD_BYTES} bytes.",
                        f"file exceeds the limit of {MAX_UPLOAD_BYTES} bytes", EXAMPLE_POST,
                        [{"field": "file", "reason": "too large", "max": MAX_UPLOAD_BYTES, "unit": "bytes"}]),
    "415": _problem_doc(415, "unsupported-media-type", "Neither JSON nor multipart/form-data.",
                        "request body must be application/json (with a library `clip`) or multipart/form-data "
                        "(with a BVH `file`), got text/plain", EXAMPLE_POST,
                        [{"field": "Content-Type", "reason": "unsupported media type",
                          "allowed": [JSON, MULTIPART]}]),
    "422": _problem_doc(422, "invalid-bvh", "Invalid options or unknown clip (`invalid-request`, naming the "
                        "field), or a BVH file that cannot be read (`invalid-bvh`: `errors[0].line` is the "
                        "1-based line).", "BVH line 12: expected a number for OFFSET of 'LeftLeg', found 'zero'",
                        EXAMPLE_POST, [{"field": "file", "reason": "BVH line 12: expected a number for OFFSET of "
                                        "'LeftLeg', found 'zero'", "line": 12}]),
    "422path": _problem_doc(422, "invalid-request", "Invalid path parameter.", "job_id: invalid"),
    "429": _problem_doc(429, "queue-full", "The queue is full: retry after `Retry-After` seconds.",
                        "the animation queue is full (64 jobs waiting); retry in 12 s", EXAMPLE_POST),
    "503": _problem_doc(503, "not-ready", "The model is not loaded yet.", "the body model is loading",
                        EXAMPLE_POST),
}

def _id_param():  # a fresh one per route: FastAPI binds a parameter object to its first name
    return PathParam(description="A job id (32 hex characters), as returned by `POST /bodies/{body_id}/animations`; "
                                 "also the animation id.", examples=["3f9c1e0b7a5d4c2e8b6a1d3f0e9c8b7a"])


def _npz_frame_limit() -> int | None:
    try:
        from service.assembly.animate import MAX_NPZ_FRAMES
    except ImportError:
        return None
    return int(MAX_NPZ_FRAMES)


def _form_value(value: str) -> Any:
    value = value.strip()
    return None if value == "" or value.lower() == "null" else value


# ----------------------------------------------------------------------------- the router

def animation_router(service, manager: JobManager, library: ClipLibrary) -> APIRouter:
    """The animation routes, bound to the API's `Service` (body lookup), a `JobManager` and a `ClipLibrary`."""
    from service.api.app import _etag_matches

    router = APIRouter(tags=["animations"])
    durations: dict[str, float] = {}

    def ensure_started() -> None:
        """The app's lifespan normally starts the manager; this is the fallback (first request)."""
        try:
            manager.start()
        except ManagerClosed:
            raise ProblemError(503, "not-ready", "the server is shutting down", headers={"Retry-After": "2"}) from None

    def vertices_of(canon: dict):
        _body, weights = service.body(canon)  # 422 problems (strict bodies) propagate
        return service.require_model().decode(weights)

    def invalid(field: str, reason: str, slug: str = "invalid-request", **extra) -> ProblemError:
        return ProblemError(422, slug, f"{field}: {reason}", [{"field": field, "reason": reason, **extra}])

    def validated(raw: dict, loc: str) -> AnimationRequest:
        try:
            return AnimationRequest.model_validate(raw)
        except ValidationError as exc:
            errors = [{**e, "loc": (loc, *e["loc"])} for e in exc.errors(include_url=False)]
            raise RequestValidationError(errors) from None

    async def read_upload(upload: UploadFile) -> bytes:
        chunks, total = [], 0
        while chunk := await upload.read(1 << 20):
            total += len(chunk)
            if total > MAX_UPLOAD_BYTES:
                raise ProblemError(413, "payload-too-large", f"file exceeds the limit of {MAX_UPLOAD_BYTES} bytes",
                                   [{"field": "file", "reason": "too large", "max": MAX_UPLOAD_BYTES,
                                     "unit": "bytes"}])
            chunks.append(chunk)
        return b"".join(chunks)

    async def parse_request(request: Request) -> tuple[AnimationRequest, bytes | None, str | None]:
        """(options, uploaded bytes or None, upload file name)."""
        ctype = request.headers.get("content-type", "")
        media = ctype.split(";")[0].strip().lower()
        length = request.headers.get("content-length", "")
        if length.strip().isdigit() and int(length) > MAX_UPLOAD_BYTES:
            raise ProblemError(413, "payload-too-large", f"request body of {int(length)} bytes exceeds the limit of "
                               f"{MAX_UPLOAD_BYTES} bytes", [{"field": "body", "reason": "too large",
                                                              "max": MAX_UPLOAD_BYTES, "unit": "bytes"}])
        if media == JSON or (media.startswith("application/") and media.endswith("+json")):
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
            return validated(raw, "body"), None, None
        if media == MULTIPART:
            try:
                form = await request.form(max_files=1, max_fields=16, max_part_size=64 * 1024)
            except Exception as exc:  # noqa: BLE001 - malformed multipart bodies
                raise invalid("body", f"invalid multipart/form-data: {exc}") from None
            try:
                upload = form.get("file")
                raw = {k: _form_value(v) for k, v in form.multi_items() if k != "file" and isinstance(v, str)}
                files = [k for k, v in form.multi_items() if not isinstance(v, str) and k != "file"]
                if files:
                    raise invalid(files[0], "unexpected file field (the BVH goes in `file`)")
                raw = {k: v for k, v in raw.items() if v is not None}
                options = validated(raw, "body")
                if upload is None:
                    return options, None, None
                if isinstance(upload, str):
                    raise invalid("file", "must be a file part (filename and content), not a text field")
                data = await read_upload(upload)
                name = Path(upload.filename or "upload.bvh").name[:200]
                return options, data, name
            finally:
                await form.close()
        raise ProblemError(415, "unsupported-media-type", f"request body must be {JSON} (with a library `clip`) or "
                           f"{MULTIPART} (with a BVH `file`), got {ctype or 'no Content-Type'}",
                           [{"field": "Content-Type", "reason": "unsupported media type",
                             "allowed": [JSON, MULTIPART]}], headers={"Accept-Post": f"{JSON}, {MULTIPART}"})

    def clip_duration(data: bytes, clip_id: str | None) -> float:
        # Keyed by content, not id: `bodies clips import` may replace a clip under the same id.
        key = hashlib.sha256(data).hexdigest() if clip_id is not None else None
        if key is not None and key in durations:
            return durations[key]
        try:
            motion = parse_bvh(data, limits=UPLOAD_LIMITS)
        except BvhError as exc:
            entry = {"field": "file" if clip_id is None else "clip", "reason": str(exc)}
            if exc.line is not None:
                entry["line"] = exc.line
            raise ProblemError(422, "invalid-bvh", str(exc), [entry]) from None
        duration = motion.num_frames * motion.frame_time
        if key is not None:
            durations[key] = duration
        return duration

    def check_range(options: AnimationRequest, duration: float) -> None:
        """Checks on the options as the job will see them (rounded to 1e-4, like the job id)."""
        rounded = canonical_options(options.fps, options.start, options.end, options.in_place, options.format)
        if rounded["fps"] <= 0:
            raise invalid("fps", f"{options.fps:g} fps rounds to 0 (the job takes fps to 1e-4)", min=0.0001)
        start, end = rounded["start"], rounded["end"]
        if start is not None and start >= duration:
            raise invalid("start", f"{start:g} s is not before the end of the clip ({duration:.3f} s)",
                          min=0.0, max=round(duration, 4), unit="s")
        if end is not None and end > duration + 1e-6:
            raise invalid("end", f"{end:g} s is beyond the end of the clip ({duration:.3f} s)",
                          min=0.0, max=round(duration, 4), unit="s")
        if start is not None and end is not None and end <= start:
            raise invalid("end", f"must be after start ({start:g} s)")
        max_frames = _npz_frame_limit()
        if options.format == "npz" and max_frames is not None:
            frames = ((end if end is not None else duration) - (start or 0.0)) * options.fps + 1
            if frames > max_frames + 1:
                raise invalid("fps", f"about {frames:.0f} frames exceed the NPZ limit of {max_frames}: "
                                     "shorten the range or lower fps")

    def prepare(body_id: str, options: AnimationRequest, upload: bytes | None, filename: str | None):
        """Everything synchronous (in a worker thread): body, clip, validation, submission."""
        canon = service.canon_of(body_id)
        if upload is not None:
            if options.clip is not None:
                raise invalid("clip", "give either a library `clip` or an uploaded `file`, not both")
            clip, info = upload, {"source": "upload", "filename": filename}
            clip_duration_s = clip_duration(clip, None)
        else:
            if options.clip is None:
                raise invalid("clip", "required: a library clip id (`GET /clips`), or upload a BVH `file` as "
                                      "multipart/form-data", allowed=library.ids())
            if not CLIP_ID.fullmatch(options.clip):
                raise invalid("clip", f"unknown clip {options.clip[:80]!r}", allowed=library.ids())
            try:
                clip = library.get(options.clip)
            except KeyError:
                raise invalid("clip", f"unknown clip {options.clip!r}", allowed=library.ids()) from None
            info = {"source": "library", "id": options.clip}
            clip_duration_s = clip_duration(clip, options.clip)
        check_range(options, clip_duration_s)
        rig = options.rig or canon["r"]
        opts = {"fps": options.fps, "start": options.start, "end": options.end, "in_place": options.in_place,
                "format": options.format}
        ensure_started()
        try:
            return manager.submit(body_id, rig, clip, opts, lambda: vertices_of(canon), info)
        except ManagerClosed:
            raise ProblemError(503, "not-ready", "the server is shutting down", headers={"Retry-After": "2"}) from None
        except QueueFull as exc:
            raise ProblemError(429, "queue-full", str(exc), headers={"Retry-After": str(exc.retry_after)}) from None

    @router.post(
        "/bodies/{body_id}/animations", summary="Animate a body", status_code=202, response_model=JobResponse,
        openapi_extra={"requestBody": {"required": True, "content": {
            JSON: {"schema": AnimationRequest.model_json_schema(),
                   "examples": {"walk": {"summary": "A library clip", "value": {"clip": "walk"}},
                                "options": {"summary": "All options", "value": {
                                    "clip": "run", "fps": 24, "start": 0.5, "end": 2.5, "in_place": True,
                                    "format": "npz", "rig": "mixamo"}}}},
            MULTIPART: {"schema": {"type": "object", "required": ["file"], "additionalProperties": False,
                                   "properties": {
                "file": {"type": "string", "format": "binary", "description": f"A BVH file (at most "
                                                                                f"{MAX_UPLOAD_BYTES} bytes)."},
                **_form_fields()}}}}}},
        responses={
            202: {"description": "Queued (or joined the identical job in flight).",
                  "headers": {"Location": {"description": "`/jobs/{job_id}`", "schema": {"type": "string"}}}},
            200: {"description": "An identical animation is already done: its job, with the result link.",
                  "model": JobResponse},
            404: DOCS["body404"], 413: DOCS["413"], 415: DOCS["415"], 422: DOCS["422"], 429: DOCS["429"],
            503: DOCS["503"]})
    async def create_animation(request: Request, body_id: str = PathParam(description="A body id, as returned by "
                                                                                      "`POST /bodies`.")):
        """Animate the body with a library clip (JSON) or an uploaded BVH file (multipart `file`, the
        options as form fields). Answers `202` with the job and a `Location` to poll; the BVH is
        validated first (422 with the line). Identical requests share one job and result."""
        options, upload, filename = await parse_request(request)
        job, _created = await run_in_threadpool(prepare, body_id, options, upload, filename)
        status = 200 if job.state == DONE else 202
        content = json.dumps(job_json(job), separators=(",", ":")).encode()
        return Response(content, status_code=status, media_type=JSON,
                        headers={"Location": f"/jobs/{job.id}", "Cache-Control": "no-store"})

    def job_or_404(job_id: str) -> Job:
        ensure_started()
        job = manager.get(job_id)
        if job is None:
            raise ProblemError(404, "job-not-found", f"no job {job_id[:64]}")
        return job

    @router.get("/jobs/{job_id}", summary="An animation job", response_model=JobResponse,
                responses={404: DOCS["job404"], 422: DOCS["422path"]})
    def get_job(job_id: str = _id_param()):
        """Status (`queued`, `running`, `done`, `failed`, `cancelled`), progress, the error of a failed
        job as a problem document, and the result link. While unfinished, `Retry-After` suggests when
        to poll again."""
        job = job_or_404(job_id)
        headers = {"Cache-Control": "no-store"}
        if job.state in (QUEUED, RUNNING):
            headers["Retry-After"] = POLL_AFTER_S
        return Response(json.dumps(job_json(job), separators=(",", ":")).encode(), media_type=JSON,
                        headers=headers)

    @router.delete("/jobs/{job_id}", summary="Cancel a job", status_code=204, response_class=Response,
                   responses={204: {"description": "Cancelled (or already cancelled)."}, 404: DOCS["job404"],
                              409: DOCS["job409"], 422: DOCS["422path"]})
    def cancel_job(job_id: str = _id_param()):
        """Cancel a queued job, or stop a running one (its result is discarded). Already cancelled:
        204 again; done or failed: 409."""
        ensure_started()
        try:
            manager.cancel(job_id)
        except JobNotFound:
            raise ProblemError(404, "job-not-found", f"no job {job_id[:64]}") from None
        except JobFinished as exc:
            raise ProblemError(409, "job-finished", str(exc)) from None
        return Response(status_code=204)

    def send_result(request: Request, anim_id: str, fmt: str):
        ensure_started()
        job = manager.get(anim_id)
        if job is None:
            raise ProblemError(404, "animation-not-found", f"no animation {anim_id[:64]}")
        if job.format != fmt:
            raise ProblemError(404, "animation-not-found", f"animation {anim_id} is made as {job.format}: "
                               f"{result_link(job)}")
        if job.state in (QUEUED, RUNNING):
            raise ProblemError(409, "animation-not-ready", f"the animation is still {job.state} "
                               f"({100 * job.progress:.0f} %); poll /jobs/{job.id}",
                               [{"field": "status", "reason": job.state}], headers={"Retry-After": POLL_AFTER_S})
        if job.state in (FAILED, CANCELLED):
            why = f": {job.error.get('detail')}" if job.state == FAILED and job.error else ""
            raise ProblemError(409, "animation-unavailable", f"the animation's job {job.state}{why}; see "
                               f"/jobs/{job.id}", [{"field": "status", "reason": job.state}])
        path = manager.result_path(job)
        if path is None or not path.is_file():
            raise ProblemError(404, "animation-not-found", f"the result of animation {anim_id} is no longer stored; "
                               "request it again")
        etag = _etag(job)
        headers = {"ETag": etag, "Cache-Control": IMMUTABLE}
        if _etag_matches(request.headers.get("if-none-match"), etag):
            return Response(status_code=304, headers=headers)
        headers["Content-Disposition"] = f'inline; filename="animation-{job.id[:12]}.{fmt}"'
        return FileResponse(path, media_type=job.media_type or FORMATS[fmt], headers=headers)

    result_docs = {304: {"description": "Not modified (`If-None-Match` matched the ETag)."},
                   404: DOCS["anim404"], 409: DOCS["anim409"], 422: DOCS["422path"]}

    @router.get("/animations/{anim_id}.glb", summary="An animation as GLB", response_class=Response,
                responses={200: {"description": "The rigged, animated body.",
                                 "content": {FORMATS["glb"]: {"schema": {"type": "string", "format": "binary"}}},
                                 "headers": {"ETag": {"description": "Strong validator (hash of the bytes).",
                                                      "schema": {"type": "string"}}}}, **result_docs})
    def get_animation_glb(request: Request, anim_id: str = _id_param()):
        """The finished animation (immutable; `If-None-Match` -> 304). 409 while its job is unfinished."""
        return send_result(request, anim_id, "glb")

    @router.get("/animations/{anim_id}.npz", summary="An animation as NPZ", response_class=Response,
                responses={200: {"description": "The joint tracks as numpy arrays.",
                                 "content": {FORMATS["npz"]: {"schema": {"type": "string", "format": "binary"}}},
                                 "headers": {"ETag": {"description": "Strong validator (hash of the bytes).",
                                                      "schema": {"type": "string"}}}}, **result_docs})
    def get_animation_npz(request: Request, anim_id: str = _id_param()):
        """The finished animation as NPZ (immutable; `If-None-Match` -> 304). 409 while unfinished."""
        return send_result(request, anim_id, "npz")

    @router.get("/clips", summary="The clip library", response_model=ClipList)
    def list_clips():
        """Motion clips to animate bodies with: the built-in ones (walk, run, jump, wave, idle; generated
        by the service) and any imported with `bodies clips import`."""
        clips = [{**e, "links": {"bvh": f"/clips/{e['id']}.bvh"}} for e in library.list()]
        return Response(json.dumps({"clips": clips}, separators=(",", ":")).encode(), media_type=JSON,
                        headers={"Cache-Control": "no-cache"})

    @router.get("/clips/{clip_id}.bvh", summary="A library clip as BVH", response_class=Response,
                responses={200: {"description": "The BVH file.",
                                 "content": {"text/plain": {"schema": {"type": "string"}, "example":
                                             "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0.95 0\n  ..."}}},
                           304: {"description": "Not modified."}, 404: DOCS["clip404"], 422: DOCS["422path"]})
    def get_clip(request: Request, clip_id: str = PathParam(examples=["walk"])):
        """The BVH of a library clip (metres, Y up, facing +Z for the built-in ones)."""
        try:
            data = library.get(clip_id)
        except KeyError:
            raise ProblemError(404, "clip-not-found", f"no clip {clip_id[:64]!r}") from None
        etag = f'"{hashlib.sha256(data).hexdigest()[:32]}"'
        headers = {"ETag": etag, "Cache-Control": "no-cache"}
        if _etag_matches(request.headers.get("if-none-match"), etag):
            return Response(status_code=304, headers=headers)
        headers["Content-Disposition"] = f'inline; filename="{clip_id}.bvh"'
        return Response(data, media_type="text/plain; charset=utf-8", headers=headers)

    return router


# ----------------------------------------------------------------------------- mounting

class Animations:
    """The animation feature of one API process: job manager, clip library and router."""

    def __init__(self, service, data_dir: str | Path | None = None, library_dir: str | Path | None = None,
                 manager: JobManager | None = None, library: ClipLibrary | None = None):
        work = os.environ.get(WORK_ENV) or None
        self.manager = manager or (JobManager(data_dir, work=work) if work else JobManager(data_dir))
        self.library = library or ClipLibrary(library_dir or default_library_dir(self.manager.data_dir))
        self.router = animation_router(service, self.manager, self.library)

    def start(self) -> None:
        """Resubmit unfinished jobs and start dispatching (call at app startup)."""
        self.manager.start()

    def close(self) -> None:
        """Stop the workers (call at shutdown); their jobs re-run at the next start."""
        self.manager.close()


def mount_animations(app: FastAPI, service, data_dir: str | Path | None = None) -> Animations:
    """Include the animation routes in `app`; the caller starts and closes the returned object in
    its lifespan (otherwise the manager starts at the first animation request)."""
    animations = Animations(service, data_dir)
    app.include_router(animations.router)
    app.state.animations = animations
    return animations


__all__ = ["animation_router", "mount_animations", "Animations", "AnimationRequest", "JobResponse",
           "MAX_UPLOAD_BYTES", "is_upload", "request_body_limit"]
