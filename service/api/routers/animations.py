"""Animation routes: animate a body with a library clip or an uploaded BVH, as an asynchronous job.

    POST   /bodies/{body_id}/animations   JSON {"clip": id, ...options} or multipart (`file` + options)
                                          -> 202 job (200 when an identical animation is already done)
    GET    /jobs/{job_id}                 status, progress, error (problem+json), links
    DELETE /jobs/{job_id}                 cancel: 204 (also when already cancelled); 409 when done/failed
    GET    /animations/{id}.glb | .npz    the result: immutable, ETag, If-None-Match -> 304;
                                          404 unknown (or made in the other format);
                                          409 `animation-not-ready` (+ Retry-After) while queued/running,
                                          409 `animation-unavailable` when the job failed or was cancelled

The job id is also the animation id: random, and the job belongs to the API key that made it
(another key gets 404 for it; without keys, anyone holding the id may use it). A key's identical
request joins its job; results are shared by content (body, clip SHA-256, options, rig) between keys.
Per-key (or per-address) quotas and a full queue answer 429 with a Retry-After from the queue's
measured pace; results removed by retention answer 410.

Uploads are checked synchronously before anything is queued: size (over `MAX_UPLOAD_BYTES`: 413),
then `parse_bvh` with the jobs' `CLIP_LIMITS` (422 `invalid-bvh`, naming the line and the reason),
then the time range against the clip's duration. The work itself runs in the `JobManager`'s worker
processes, never in the request handler. A failed job's error record becomes a problem document
here: its kind is the problem type, and this module gives it its HTTP status.
"""

from __future__ import annotations

import hashlib
import json
import re
from datetime import datetime, timezone
from pathlib import Path
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path as PathParam, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import FileResponse, Response

from service.api.animation_requests import Upload, invalid, parse_request
from service.api.animation_schemas import (DOCS, MAX_UPLOAD_BYTES, AnimationRequest, JobResponse, form_fields,
                                           id_param)
from service.api.body_service import BodyService
from service.api.deps import Bodies, Library, get_jobs
from service.api.http import IMMUTABLE, JSON, MULTIPART, etag_matches
from service.api.memory import release_memory
from service.api.problems import PROBLEM_TYPES, ProblemError, problem_type
from service.api.quotas import client_of
from service.assembly.animate import MAX_NPZ_FRAMES
from service.assembly.autorigged import RIG_FILE
from service.assembly.mesh_input import MAX_FILE_BYTES
from service.jobs.manager import JobFinished, JobManager, JobNotFound, ManagerClosed, QueueFull, QuotaExceeded
from service.jobs.store import (CANCELLED, DONE, FAILED, FORMATS, INVALID_BVH, QUEUED, REFUSED, RIG,
                                RIG_REFUSED, RIGGED_ANIMATION, RUNNING, TIMED_OUT, Job, canonical_options)
from service.jobs.worker import CLIP_LIMITS, bvh_error
from service.motion.anatomy import MatchError, analyse_skeleton
from service.motion.io.bvh_check import check_bvh_file
from service.motion.io.bvh_read import BvhError, parse_bvh
from service.motion.ops import rest_end_sites, rest_positions
from service.motion.library import CLIP_ID, ClipLibrary
from service.motion.skeleton import Motion

UPLOAD_PATH = re.compile(r"/bodies/[^/]+/animations|/rigs/[^/]+/animations")
MESH_PATH = "/rigs"  # mesh uploads (`routers.rigs`): up to MESH_UPLOAD_BYTES
POLL_AFTER_S = "1"
ERROR_STATUS = {INVALID_BVH: 422, REFUSED: 422, RIG_REFUSED: 422, TIMED_OUT: 504}  # any other kind of job error: 500
MESH_UPLOAD_BYTES = MAX_FILE_BYTES + 64 * 1024  # the mesh file and the form around it
_durations: dict[str, float] = {}  # library clip content hash -> duration (s); content never changes


def is_upload(method: str, path: str) -> bool:
    """Requests whose body may be up to MAX_UPLOAD_BYTES, or MESH_UPLOAD_BYTES for a mesh (instead of
    the API's JSON limit)."""
    return method == "POST" and (path == MESH_PATH or UPLOAD_PATH.fullmatch(path) is not None)


def request_body_limit(method: str, path: str, default: int) -> int:
    if not is_upload(method, path):
        return default
    return MESH_UPLOAD_BYTES if path == MESH_PATH else MAX_UPLOAD_BYTES


async def started_jobs(jobs: Annotated[JobManager, Depends(get_jobs)]) -> JobManager:
    """The job manager, started: the app's lifespan normally starts it; this is the fallback (async
    like every dependency: `start` returns at once once started, and a plain `def` costs a thread hop)."""
    try:
        return jobs.start()
    except ManagerClosed:
        raise ProblemError(503, "not-ready", "the server is shutting down", headers={"Retry-After": "2"}) from None


Jobs = Annotated[JobManager, Depends(started_jobs)]
router = APIRouter(tags=["animations"])


# ----------------------------------------------------------------------------- job documents

def _iso(t: float | None) -> str | None:
    if t is None:
        return None
    return datetime.fromtimestamp(t, timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def result_link(job: Job) -> str:
    return f"/animations/{job.id}.{job.format}"


def _etag(job: Job) -> str:
    return f'"{(job.meta or {}).get("sha256", job.id)[:32]}"'


def error_problem(job: Job) -> dict | None:
    """A failed job's error record as the problem document `GET /jobs/{id}` shows."""
    if job.error is None:
        return None
    kind = job.error["kind"]
    return {"type": problem_type(kind), "title": PROBLEM_TYPES[kind][0], "status": ERROR_STATUS.get(kind, 500),
            "detail": job.error["detail"], "instance": f"/jobs/{job.id}", "errors": job.error["errors"]}


def job_json(job: Job) -> dict:
    result = None
    if job.state == DONE:
        meta = job.meta or {}
        result = {"media_type": job.media_type, "bytes": meta.get("bytes"), "frames": meta.get("frames"),
                  "fps": meta.get("fps"), "duration_s": meta.get("duration_s"), "etag": _etag(job)}
    links = {"self": f"/jobs/{job.id}", "result": result_link(job), "body": f"/bodies/{job.body_id}"}
    extra = {}
    if job.kind == RIG:  # an auto-rig job: its id is the rig's, its result the rigged GLB
        links = {"self": f"/jobs/{job.id}", "result": f"/rigs/{job.id}.glb", "body": None,
                 "animations": f"/rigs/{job.id}/animations"}
        extra = {"rig_id": job.id}
        if result is not None:
            result = {**result, "media_type": FORMATS["glb"], "bytes": None}  # the GLB is written when served
    elif job.kind == RIGGED_ANIMATION and job.clip.get("rig_id"):  # a rig's (not a scan model body's)
        links["body"] = f"/rigs/{job.clip.get('rig_id')}.glb"
        extra = {"rig_id": job.clip.get("rig_id")}
    return {"job_id": job.id, "status": job.state, "progress": round(float(job.progress), 4),
            "created": _iso(job.created), "updated": _iso(job.updated), "body_id": job.body_id, "rig": job.rig,
            "clip": job.clip, "options": job.options, "error": error_problem(job), "result": result,
            "links": links, **extra}


def _job_response(job: Job, status: int = 200, headers: dict[str, str] | None = None) -> Response:
    return Response(json.dumps(job_json(job), separators=(",", ":")).encode(), status_code=status,
                    media_type=JSON, headers=headers)


# ----------------------------------------------------------------------------- submitting

def clip_duration(data: bytes, clip_id: str | None) -> float:
    """The clip's length in seconds; 422 `invalid-bvh` when it cannot be read within CLIP_LIMITS,
    422 `animation-refused` when its skeleton is no biped (what the worker would refuse later)."""
    # Keyed by content, not id: `bodies clips import` may replace a clip under the same id.
    key = hashlib.sha256(data).hexdigest() if clip_id is not None else None
    if key is not None and key in _durations:
        return _durations[key]
    try:
        motion = parse_bvh(data, limits=CLIP_LIMITS)
    except BvhError as exc:
        error = bvh_error(exc, "file" if clip_id is None else "clip")
        raise ProblemError(422, INVALID_BVH, error["detail"], error["errors"]) from None
    _check_biped(motion, "file" if clip_id is None else "clip")
    duration = motion.num_frames * motion.frame_time
    if key is not None:
        _durations[key] = duration
    return duration


def _check_biped(motion: Motion, field: str) -> None:
    """422 `animation-refused` for a skeleton the worker's matching would refuse (one joint, no biped)."""
    try:
        analyse_skeleton(motion.parents, rest_positions(motion), rest_end_sites(motion))
    except MatchError as exc:
        raise ProblemError(422, REFUSED, f"the clip cannot drive a body: {exc}",
                           [{"field": field, "reason": f"{type(exc).__name__}: {exc}"}]) from None


def check_upload(path: Path) -> float:
    """`clip_duration` of an upload spooled to disk, read without decoding its whole motion."""
    try:
        motion, duration = check_bvh_file(path, CLIP_LIMITS)
    except BvhError as exc:
        error = bvh_error(exc, "file")
        raise ProblemError(422, INVALID_BVH, error["detail"], error["errors"]) from None
    _check_biped(motion, "file")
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
    if options.format == "npz":
        frames = ((end if end is not None else duration) - (start or 0.0)) * options.fps + 1
        if frames > MAX_NPZ_FRAMES + 1:
            raise invalid("fps", f"about {frames:.0f} frames exceed the NPZ limit of {MAX_NPZ_FRAMES}: "
                                 "shorten the range or lower fps")


def _library_clip(library: ClipLibrary, clip: str | None) -> bytes:
    if clip is None:
        raise invalid("clip", "required: a library clip id (`GET /clips`), or upload a BVH `file` as "
                              "multipart/form-data", allowed=library.ids())
    if not CLIP_ID.fullmatch(clip):
        raise invalid("clip", f"unknown clip {clip[:80]!r}", allowed=library.ids())
    try:
        return library.get(clip)
    except KeyError:
        raise invalid("clip", f"unknown clip {clip!r}", allowed=library.ids()) from None


def prepare(bodies: BodyService, jobs: JobManager, library: ClipLibrary, body_id: str, options: AnimationRequest,
            upload: Upload | None, client: str | None) -> tuple[Job, bool]:
    """Everything synchronous (in a worker thread): body, clip, validation, submission."""
    canon = bodies.canon_of(body_id)
    sha256 = None
    if upload is not None:
        if options.clip is not None:
            raise invalid("clip", "give either a library `clip` or an uploaded `file`, not both")
        clip, info, sha256 = upload.path, {"source": "upload", "filename": upload.filename}, upload.sha256
        duration = check_upload(upload.path)
    else:
        clip, info = _library_clip(library, options.clip), {"source": "library", "id": options.clip}
        duration = clip_duration(clip, options.clip)
    check_range(options, duration)
    rig = options.rig or canon["r"]
    opts = {"fps": options.fps, "start": options.start, "end": options.end, "in_place": options.in_place,
            "format": options.format, "contact": options.contact}

    def vertices():  # only for a new job: 422 problems of strict bodies propagate
        _body, weights = bodies.body(canon)
        return bodies.require_model().decode(weights)

    if bodies.topology is not None:  # a scan model's body: animated as a mesh with its placed rig
        rig_file = bodies.animation_rig(bodies.body(canon)[1], rig)
        return submit_job(jobs, body_id, rig, clip, opts, vertices, {**info, "kind": RIGGED_ANIMATION},
                          client=client, clip_sha256=sha256, extra={RIG_FILE: rig_file})
    return submit_job(jobs, body_id, rig, clip, opts, vertices, info, client=client, clip_sha256=sha256)


def submit_job(jobs: JobManager, *args: Any, **kwargs: Any) -> tuple[Job, bool]:
    """`JobManager.submit`, its refusals as problems (503 shutting down, 429 quota or queue full)."""
    try:
        return jobs.submit(*args, **kwargs)
    except ManagerClosed:
        raise ProblemError(503, "not-ready", "the server is shutting down", headers={"Retry-After": "2"}) from None
    except QuotaExceeded as exc:
        raise ProblemError(429, "quota-exceeded", str(exc), [{"field": "Authorization", "reason": "quota",
                                                              "max": exc.limit}],
                           headers={"Retry-After": str(exc.retry_after)}) from None
    except QueueFull as exc:
        raise ProblemError(429, "queue-full", str(exc), headers={"Retry-After": str(exc.retry_after)}) from None


# ----------------------------------------------------------------------------- routes

REQUEST_BODY = {"required": True, "content": {
    JSON: {"schema": AnimationRequest.model_json_schema(),
           "examples": {"walk": {"summary": "A library clip", "value": {"clip": "walk"}},
                        "options": {"summary": "All options", "value": {
                            "clip": "run", "fps": 24, "start": 0.5, "end": 2.5, "in_place": True,
                            "format": "npz", "rig": "mixamo"}}}},
    MULTIPART: {"schema": {"type": "object", "required": ["file"], "additionalProperties": False, "properties": {
        "file": {"type": "string", "format": "binary", "description": f"A BVH file (at most {MAX_UPLOAD_BYTES} bytes)."},
        **form_fields()}}}}}
POST_RESPONSES: dict[int | str, dict[str, Any]] = {
    202: {"description": "Queued (or joined the identical job in flight).",
          "headers": {"Location": {"description": "`/jobs/{job_id}`", "schema": {"type": "string"}}}},
    200: {"description": "An identical animation is already done: its job, with the result link.",
          "model": JobResponse},
    404: DOCS["body404"], 413: DOCS["413"], 415: DOCS["415"], 422: DOCS["422"], 429: DOCS["429quota"], 503: DOCS["503"]}


def _result_responses(description: str, fmt: str) -> dict[int | str, dict[str, Any]]:
    return {200: {"description": description,
                  "content": {FORMATS[fmt]: {"schema": {"type": "string", "format": "binary"}}},
                  "headers": {"ETag": {"description": "Strong validator (hash of the bytes).",
                                       "schema": {"type": "string"}}}},
            304: {"description": "Not modified (`If-None-Match` matched the ETag)."},
            404: DOCS["anim404"], 409: DOCS["anim409"], 410: DOCS["anim410"], 422: DOCS["422path"]}


@router.post("/bodies/{body_id}/animations", summary="Animate a body", status_code=202, response_model=JobResponse,
             openapi_extra={"requestBody": REQUEST_BODY}, responses=POST_RESPONSES)
async def create_animation(request: Request, bodies: Bodies, jobs: Jobs, library: Library,
                           body_id: str = PathParam(description="A body id, as returned by `POST /bodies`.")):
    """Animate the body with a library clip (JSON) or an uploaded BVH file (multipart `file`, the
    options as form fields). Answers `202` with the job and a `Location` to poll; the BVH is
    validated first (422 with the line). Identical requests share one job and result."""
    return await animation_job_response(request, jobs, lambda options, upload: prepare(
        bodies, jobs, library, body_id, options, upload, client_of(request.scope))[0])


async def animation_job_response(request: Request, jobs: JobManager,
                                 submit: Callable[[AnimationRequest, Upload | None], Job]) -> Response:
    """Parse an animation request (JSON, or multipart with a spooled upload), `submit` it in the
    thread pool, drop the spooled upload, and answer the job (202, or 200 when already done). Shared
    by the body and the rig animation routes."""
    options, upload = await parse_request(request, jobs.store.uploads)
    try:
        job = await run_in_threadpool(submit, options, upload)
    finally:
        if upload is not None:
            upload.path.unlink(missing_ok=True)
            release_memory()
    return _job_response(job, 200 if job.state == DONE else 202,
                         {"Location": f"/jobs/{job.id}", "Cache-Control": "no-store"})


def visible_job(request: Request, jobs: JobManager, job_id: str) -> Job | None:
    """The job when the caller may see it: with keys, only the key that made it does."""
    job = jobs.get(job_id)
    principal = request.scope.get("principal")
    if job is None or (principal is not None and job.client != principal):
        return None
    return job


def _job_or_404(request: Request, jobs: JobManager, job_id: str) -> Job:
    job = visible_job(request, jobs, job_id)
    if job is None:
        raise ProblemError(404, "job-not-found", f"no job {job_id[:64]}")
    return job


@router.get("/jobs/{job_id}", summary="An animation job", response_model=JobResponse,
            responses={404: DOCS["job404"], 422: DOCS["422path"]})
def get_job(request: Request, jobs: Jobs, job_id: str = id_param()):
    """Status (`queued`, `running`, `done`, `failed`, `cancelled`), progress, the error of a failed
    job as a problem document, and the result link. While unfinished, `Retry-After` suggests when
    to poll again."""
    job = _job_or_404(request, jobs, job_id)
    headers = {"Cache-Control": "no-store"}
    if job.state in (QUEUED, RUNNING):
        headers["Retry-After"] = POLL_AFTER_S
    return _job_response(job, headers=headers)


@router.delete("/jobs/{job_id}", summary="Cancel a job", status_code=204, response_class=Response,
               responses={204: {"description": "Cancelled (or already cancelled)."}, 404: DOCS["job404"],
                          409: DOCS["job409"], 422: DOCS["422path"]})
def cancel_job(request: Request, jobs: Jobs, job_id: str = id_param()):
    """Cancel a queued job, or stop a running one (its result is discarded). Already cancelled:
    204 again; done or failed: 409."""
    _job_or_404(request, jobs, job_id)
    try:
        jobs.cancel(job_id)
    except JobNotFound:
        raise ProblemError(404, "job-not-found", f"no job {job_id[:64]}") from None
    except JobFinished as exc:
        raise ProblemError(409, "job-finished", str(exc)) from None
    return Response(status_code=204)


def _finished_job(request: Request, jobs: JobManager, anim_id: str, fmt: str) -> Job:
    """The animation's job, done; 404 / 409 / 410 problems otherwise."""
    job = visible_job(request, jobs, anim_id)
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
        why = f": {job.error['detail']}" if job.state == FAILED and job.error else ""
        raise ProblemError(409, "animation-unavailable", f"the animation's job {job.state}{why}; see "
                           f"/jobs/{job.id}", [{"field": "status", "reason": job.state}])
    if job.expired is not None:
        raise ProblemError(410, "animation-expired", f"the result of animation {anim_id} was removed by the "
                           f"retention policy at {_iso(job.expired)}; request it again")
    return job


def send_result(request: Request, jobs: JobManager, anim_id: str, fmt: str) -> Response:
    job = _finished_job(request, jobs, anim_id, fmt)
    path = jobs.result_path(job)
    if path is None or not path.is_file():
        raise ProblemError(404, "animation-not-found", f"the result of animation {anim_id} is no longer stored; "
                           "request it again")
    etag = _etag(job)
    headers = {"ETag": etag, "Cache-Control": IMMUTABLE}
    if etag_matches(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers=headers)
    headers["Content-Disposition"] = f'inline; filename="animation-{job.id[:12]}.{fmt}"'
    return FileResponse(path, media_type=job.media_type or FORMATS[fmt], headers=headers)


@router.get("/animations/{anim_id}.glb", summary="An animation as GLB", response_class=Response,
            responses=_result_responses("The rigged, animated body.", "glb"))
def get_animation_glb(request: Request, jobs: Jobs, anim_id: str = id_param()):
    """The finished animation (immutable; `If-None-Match` -> 304). 409 while its job is unfinished."""
    return send_result(request, jobs, anim_id, "glb")


@router.get("/animations/{anim_id}.npz", summary="An animation as NPZ", response_class=Response,
            responses=_result_responses("The joint tracks as numpy arrays.", "npz"))
def get_animation_npz(request: Request, jobs: Jobs, anim_id: str = id_param()):
    """The finished animation as NPZ (immutable; `If-None-Match` -> 304). 409 while unfinished."""
    return send_result(request, jobs, anim_id, "npz")


__all__ = ["router", "request_body_limit", "is_upload", "submit_job", "MESH_UPLOAD_BYTES", "job_json", "error_problem", "ERROR_STATUS"]
