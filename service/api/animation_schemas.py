"""The animation routes' request and response models, and the problem documents their OpenAPI
entries show (one source for the JSON body, the multipart form fields and the docs)."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import Path as PathParam
from pydantic import BaseModel, ConfigDict, Field

from service.api.http import JSON, MULTIPART, PROBLEM_JSON
from service.api.problems import PROBLEM_TYPES, problem_type
from service.jobs.store import STATES
from service.jobs.worker import CLIP_LIMITS
from service.rig.rig import RIG_NAMES

MAX_UPLOAD_BYTES = CLIP_LIMITS.max_bytes  # uploaded BVH files (the whole multipart request)
MAX_FPS = 240.0
EXAMPLE_JOB = "3f9c1e0b7a5d4c2e8b6a1d3f0e9c8b7a"
EXAMPLE_POST = "/bodies/0123456789abeyJtIjp7fX0/animations"
EXAMPLE_REQUEST_ID = "5f0c3b1e9a7d4c2e8b6a1d3f0e9c8b7a"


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
    contact: Literal["auto", "off"] = Field(
        "auto", description="`auto`: feet that touch the floor stay on it (contacts detected per frame, the root "
                            "height set from the planted feet, planted feet pinned by leg IK so they neither slide "
                            "nor float) and arms are turned out of the torso and thighs where they would go "
                            "through them; `off`: the source's joint angles kept exactly, one lift for the whole "
                            "clip.")
    format: Literal["glb", "npz"] = Field(
        "glb", description="`glb`: the rigged body with the animation (`model/gltf-binary`); `npz`: numpy arrays "
                           "of the joint tracks.")
    rig: Literal[RIG_NAMES] | None = Field(  # type: ignore[valid-type]
        None, description="Skeleton to animate (default: the body's own rig).")


def form_fields() -> dict:
    """The multipart form fields: AnimationRequest's options with the same constraints (one source)."""
    props = AnimationRequest.model_json_schema()["properties"]
    fields = {}
    for name in ("fps", "start", "end", "in_place", "contact", "format", "rig"):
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
    body: str | None = Field(description="The animated body (a rig's GLB for an animation of a rig; none for a rig job).")
    animations: str | None = Field(None, description="A rig job: where to animate the rig (`POST`).")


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
    rig_id: str | None = Field(None, description="A rig job (`POST /rigs`): the rig's id (the job's); an "
                                                 "animation of a rig: that rig's id.")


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


def _problem_doc(status: int, slug: str, description: str, detail: str, instance: str = "/jobs/" + EXAMPLE_JOB,
                 errors: list[dict] | None = None) -> dict:
    example = {"type": problem_type(slug), "title": PROBLEM_TYPES[slug][0], "status": status, "detail": detail,
               "instance": instance, "errors": errors or [], "request_id": EXAMPLE_REQUEST_ID}
    return {"description": description,
            "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}, "example": example}}}


ANIM = f"/animations/{EXAMPLE_JOB}.glb"  # the example result link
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
    "anim410": _problem_doc(410, "animation-expired", "The result was removed by the retention policy: request the "
                            "animation again.", f"the result of animation {EXAMPLE_JOB} was removed by the retention "
                            "policy at 2025-01-08T12:00:00.000Z; request it again", ANIM),
    "429quota": _problem_doc(429, "quota-exceeded", "This key has too many unfinished jobs (`quota-exceeded`) or the "
                             "queue is full (`queue-full`): retry after `Retry-After` seconds.",
                             "8 animation jobs of this client are unfinished; retry in 12 s", EXAMPLE_POST,
                             [{"field": "Authorization", "reason": "quota", "max": 8}]),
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
    "503": _problem_doc(503, "not-ready", "The model is not loaded yet.", "the body model is loading",
                        EXAMPLE_POST),
}


def id_param() -> Any:
    """The job / animation id path parameter (a fresh one per route: FastAPI binds a parameter
    object to its first name)."""
    return PathParam(description="A job id (32 hex characters), as returned by `POST /bodies/{body_id}/animations`; "
                                 "also the animation id.", examples=[EXAMPLE_JOB])


__all__ = ["AnimationRequest", "JobResponse", "JobResult", "JobLinks", "ClipInfo", "ClipList", "DOCS",
           "MAX_UPLOAD_BYTES", "MAX_FPS", "form_fields", "id_param"]
