"""Auto-rigging routes: rig any humanoid mesh as a job, fetch the rigged GLB, animate the rig.

    POST /rigs                         multipart: `file` (OBJ, PLY or GLB mesh), `rig` (game_engine |
                                       mixamo | cmu_mb), optional `units`, `up`, `front` -> 202 job
                                       (200 when an identical rig is already done); the job id is the rig id
    GET  /rigs/{rig_id}.glb            the rigged mesh (immutable, ETag); 409 while unfinished
    POST /rigs/{rig_id}/animations     as `POST /bodies/{id}/animations` (library clip or BVH upload)

The cheap checks run before queuing (the file is read and normalised by `load_mesh`: format, size,
triangles, units, axes; 422 `rig-refused`); the auto-rigger runs in the job manager's worker pool
(a job of kind `rig`), and what it refuses (no interior, not a humanoid) fails the job with a
`rig-refused` problem. The job's result is the rig as NPZ (mesh, joints, skin): the GLB is written
from it when asked for, and an animation job of the rig gets it as an input file. Rigs belong to the
API key that made them, like animation jobs; results are shared by content (mesh bytes, rig, axes).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Path as PathParam, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from service.api.animation_requests import Upload, invalid
from service.api.animation_schemas import DOCS, EXAMPLE_JOB, AnimationRequest, JobResponse, _problem_doc
from service.api.deps import Library
from service.api.http import IMMUTABLE, MULTIPART, etag_matches
from service.api.problems import ProblemError
from service.api.memory import release_memory
from service.api.quotas import client_of
from service.api.routers.animations import (MESH_UPLOAD_BYTES, POLL_AFTER_S, REQUEST_BODY, Jobs, _iso, _job_response,
                                            _library_clip, animation_job_response, check_range, check_upload,
                                            clip_duration, submit_job, visible_job)
from service.assembly.autorigged import AUTORIG_RIGS, RIG_FILE, load_rig_npz, rig_inputs, rigged_glb
from service.assembly.mesh_input import AXES, MAX_FILE_BYTES, MESH_FORMATS, UNITS, LoadedMesh, load_mesh
from service.errors import InputRejected
from service.jobs.manager import JobManager
from service.jobs.store import CANCELLED, DONE, FAILED, FORMATS, QUEUED, RIG, RIG_REFUSED, RIGGED_ANIMATION, RUNNING, Job
from service.motion.library import ClipLibrary

router = APIRouter(tags=["rigs"])
MESH_FIELDS = {"rig": AUTORIG_RIGS, "units": tuple(UNITS), "up": AXES, "front": AXES}


def _refused(exc: InputRejected | str, field: str = "file") -> ProblemError:
    return ProblemError(422, RIG_REFUSED, str(exc), [{"field": field, "reason": str(exc)}])


async def _mesh_form(request: Request) -> tuple[bytes, str, dict[str, str]]:
    """(the file's bytes, its format from the file name, the form's fields) of a `POST /rigs`."""
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media != MULTIPART:
        raise ProblemError(415, "unsupported-media-type", f"POST /rigs takes {MULTIPART} with the mesh as `file`",
                           [{"field": "Content-Type", "reason": "unsupported media type", "allowed": [MULTIPART]}],
                           headers={"Accept-Post": MULTIPART})
    try:
        form = await request.form(max_files=1, max_fields=8, max_part_size=64 * 1024)
    except ProblemError:  # the body guard's 413 / 408
        raise
    except Exception as exc:  # noqa: BLE001 - malformed multipart bodies
        raise invalid("body", f"invalid multipart/form-data: {exc}") from None
    try:
        upload = form.get("file")
        if upload is None or isinstance(upload, str):
            raise invalid("file", f"required: the mesh as a file part ({', '.join(MESH_FORMATS)})")
        fields = {k: v.strip() for k, v in form.multi_items() if k != "file" and isinstance(v, str) and v.strip()}
        for name, value in fields.items():
            if name not in MESH_FIELDS:
                raise invalid(name, "unknown field", allowed=["file", *MESH_FIELDS])
            if value not in MESH_FIELDS[name]:
                raise invalid(name, f"unknown value {value[:40]!r}", allowed=list(MESH_FIELDS[name]))
        fmt = Path(upload.filename or "").suffix.lower().lstrip(".")
        if fmt not in MESH_FORMATS:
            raise invalid("file", f"the file name must end in one of {MESH_FORMATS}, got {upload.filename!r}",
                          allowed=list(MESH_FORMATS))
        data = await upload.read(MAX_FILE_BYTES + 1)
        if len(data) > MAX_FILE_BYTES:
            raise ProblemError(413, "payload-too-large", f"the mesh exceeds {MAX_FILE_BYTES} bytes",
                               [{"field": "file", "reason": "too large", "max": MAX_FILE_BYTES, "unit": "bytes"}])
        return data, fmt, {**fields, "filename": Path(upload.filename or "").name[:200]}
    finally:
        await form.close()


#: In the rig job's key, so that an upload made again after the rig's content changed is rigged
#: again instead of joining the old result: v2 keeps the mesh's texture coordinates.
RIG_FORMAT = "v2"


def _submit_rig(jobs: JobManager, data: bytes, fmt: str, fields: dict[str, str], client: str | None) -> Job:
    """Read and check the mesh (in a worker thread), then queue its auto-rig job."""
    try:
        mesh: LoadedMesh = load_mesh(data, fmt, fields.get("units"), fields.get("up"), fields.get("front"))
    except InputRejected as exc:
        raise _refused(exc) from None
    rig = fields.get("rig", "game_engine")
    info = {"kind": RIG, "source": "upload", "filename": fields["filename"], "format": fmt, "bytes": len(data),
            "vertices": len(mesh.vertices), "triangles": len(mesh.faces), "units": mesh.units, "up": mesh.up,
            "front": mesh.front, "texture_coordinates": mesh.texture is not None, "notes": list(mesh.notes)}
    job, _new = submit_job(jobs, f"mesh:{RIG_FORMAT}:{mesh.units}:{mesh.up}:{mesh.front}", rig,
                           rig_inputs(mesh.faces, mesh.texture), {"format": "npz"}, mesh.vertices, info, client=client,
                           clip_sha256=hashlib.sha256(data).hexdigest())
    return job


@router.post("/rigs", summary="Auto-rig a mesh", status_code=202, response_model=JobResponse,
             openapi_extra={"requestBody": {"required": True, "content": {MULTIPART: {"schema": {
                 "type": "object", "required": ["file"], "properties": {
                     "file": {"type": "string", "format": "binary",
                              "description": f"An OBJ, PLY or GLB humanoid mesh, any topology (at most "
                                             f"{MAX_FILE_BYTES} bytes, 500k triangles)."},
                     "rig": {"type": "string", "enum": list(AUTORIG_RIGS), "default": "game_engine"},
                     "units": {"type": "string", "enum": list(UNITS), "description": "Default: from the height."},
                     "up": {"type": "string", "enum": list(AXES), "description": "Default: detected."},
                     "front": {"type": "string", "enum": list(AXES), "description": "Default: detected."}}}}}}},
             responses={200: {"description": "An identical rig is already done.", "model": JobResponse},
                        413: DOCS["413"], 415: DOCS["415"], 422: DOCS["422"], 429: DOCS["429quota"],
                        503: DOCS["503"]})
async def create_rig(request: Request, jobs: Jobs):
    """Auto-rig a humanoid mesh with one of our rigs, as a job: poll `/jobs/{job_id}`; once `done`,
    `rig_id` (the job id) names the rigged GLB `/rigs/{rig_id}.glb`. Meshes refused are 422
    `rig-refused` problems saying why (before queuing when cheap to tell, else the failed job's error)."""
    data, fmt, fields = await _mesh_form(request)
    try:
        job = await run_in_threadpool(_submit_rig, jobs, data, fmt, fields, client_of(request.scope))
    finally:
        del data
        release_memory()
    return _job_response(job, 200 if job.state == DONE else 202,
                         {"Location": f"/jobs/{job.id}", "Cache-Control": "no-store"})


def finished_rig(request: Request, jobs: JobManager, rig_id: str) -> Job:
    """The rig's job, done and stored; 404 / 409 / 410 problems otherwise."""
    job = visible_job(request, jobs, rig_id)
    if job is None or job.kind != RIG:
        raise ProblemError(404, "rig-not-found", f"no rig {rig_id[:64]}")
    if job.state in (QUEUED, RUNNING):
        raise ProblemError(409, "rig-not-ready", f"the rig is still {job.state}; poll /jobs/{job.id}",
                           [{"field": "status", "reason": job.state}], headers={"Retry-After": POLL_AFTER_S})
    if job.state in (FAILED, CANCELLED):
        why = f": {job.error['detail']}" if job.state == FAILED and job.error else ""
        raise ProblemError(409, "rig-unavailable", f"the rig's job {job.state}{why}; see /jobs/{job.id}",
                           [{"field": "status", "reason": job.state}])
    path = jobs.result_path(job)
    if job.expired is not None or path is None or not path.is_file():
        raise ProblemError(410, "rig-expired", f"rig {rig_id} was removed by the retention policy"
                           f"{f' at {_iso(job.expired)}' if job.expired else ''}; upload the mesh again")
    return job


def _rig_glb(path: Path) -> bytes:
    vertices, faces, rigged, texture = load_rig_npz(path.read_bytes())
    return rigged_glb(vertices, faces, rigged, texture, extras={"autorig": {"rig": rigged.name,
                                                                    "penalty": round(rigged.penalty, 4)}})


RIG_URL = f"/rigs/{EXAMPLE_JOB}.glb"
RESULT_404 = _problem_doc(404, "rig-not-found", "No rig has this id (or it is another key's).",
                          f"no rig {EXAMPLE_JOB}", RIG_URL)
RIG_409 = _problem_doc(409, "rig-not-ready", "Its job is not finished (`rig-not-ready`, with Retry-After), or it "
                       "failed or was cancelled (`rig-unavailable`).", f"the rig is still running; poll /jobs/"
                       f"{EXAMPLE_JOB}", RIG_URL, [{"field": "status", "reason": "running"}])
RIG_410 = _problem_doc(410, "rig-expired", "The rig was removed by the retention policy.",
                       f"rig {EXAMPLE_JOB} was removed by the retention policy; upload the mesh again", RIG_URL)


@router.get("/rigs/{rig_id}.glb", summary="A rigged mesh as GLB", response_class=Response,
            responses={200: {"description": "The auto-rigged, skinned mesh.",
                             "content": {FORMATS["glb"]: {"schema": {"type": "string", "format": "binary"}}}},
                       304: {"description": "Not modified."}, 404: RESULT_404, 409: RIG_409, 410: RIG_410})
async def get_rig_glb(request: Request, jobs: Jobs, rig_id: str = PathParam(description="A rig id (`POST /rigs`).")):
    """The rigged mesh (immutable; `If-None-Match` -> 304). 409 while its job is unfinished."""
    job = finished_rig(request, jobs, rig_id)
    etag = f'"{(job.meta or {}).get("sha256", job.id)[:32]}"'
    headers = {"ETag": etag, "Cache-Control": IMMUTABLE}
    if etag_matches(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers=headers)
    data = await run_in_threadpool(_rig_glb, jobs.result_path(job))
    headers["Content-Disposition"] = f'inline; filename="rig-{job.id[:12]}.glb"'
    return Response(data, media_type=FORMATS["glb"], headers=headers)


def _submit_animation(jobs: JobManager, library: ClipLibrary, rig_id: str, request: Request,
                      options: AnimationRequest, upload: Upload | None) -> Job:
    """Check the clip and options as for a body, then queue the animation of the rig."""
    rig_job = finished_rig(request, jobs, rig_id)
    if options.rig is not None and options.rig != rig_job.rig:
        raise invalid("rig", f"the rig {rig_id} is a {rig_job.rig} rig", allowed=[rig_job.rig])
    if upload is not None:
        if options.clip is not None:
            raise invalid("clip", "give either a library `clip` or an uploaded `file`, not both")
        clip: Any = upload.path
        info: dict[str, Any] = {"source": "upload", "filename": upload.filename}
        duration, sha256 = check_upload(upload.path), upload.sha256
    else:
        clip, info, sha256 = _library_clip(library, options.clip), {"source": "library", "id": options.clip}, None
        duration = clip_duration(clip, options.clip)
    check_range(options, duration)
    rig_npz = jobs.result_path(rig_job).read_bytes()
    opts = {"fps": options.fps, "start": options.start, "end": options.end, "in_place": options.in_place,
            "format": options.format, "contact": options.contact}
    job, _new = submit_job(jobs, f"rig:{rig_job.content}", rig_job.rig, clip, opts, lambda: load_rig_npz(rig_npz)[0],
                           {**info, "kind": RIGGED_ANIMATION, "rig_id": rig_id}, client=client_of(request.scope),
                           clip_sha256=sha256, extra={RIG_FILE: rig_npz})
    return job


@router.post("/rigs/{rig_id}/animations", summary="Animate a rig", status_code=202, response_model=JobResponse,
             openapi_extra={"requestBody": REQUEST_BODY},
             responses={200: {"description": "An identical animation is already done.", "model": JobResponse},
                        404: RESULT_404, 409: RIG_409, 410: RIG_410, 413: DOCS["413"], 415: DOCS["415"],
                        422: DOCS["422"], 429: DOCS["429quota"], 503: DOCS["503"]})
async def create_rig_animation(request: Request, jobs: Jobs, library: Library,
                               rig_id: str = PathParam(description="A rig id (`POST /rigs`).")):
    """Animate an auto-rigged mesh exactly as `POST /bodies/{body_id}/animations` animates a body
    (the same options, library clips or BVH uploads, job and result links)."""
    return await animation_job_response(request, jobs, lambda options, upload: _submit_animation(
        jobs, library, rig_id, request, options, upload))


__all__ = ["router", "finished_rig", "MESH_UPLOAD_BYTES"]
