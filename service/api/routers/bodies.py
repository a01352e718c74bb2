"""Body routes: `POST /bodies` (make one, as JSON or GLB), `GET /bodies/{body_id}` and
`GET /bodies/{body_id}.glb`. Bodies are immutable functions of their id, so answers carry strong
ETags and `Cache-Control: immutable`, and `If-None-Match` gets a 304 without recomputing."""

from __future__ import annotations

import hashlib
from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Body, Path as PathParam, Query, Request
from starlette.responses import Response

from service.api.body_ids import EXAMPLE_ID, HASH_CHARS, encode_id
from service.api.body_service import BodyService, glb_etag
from service.api.deps import Bodies
from service.api.http import GLB, IMMUTABLE, JSON, OUTPUT_FORMATS, etag_matches, negotiate
from service.api.openapi import problem_responses
from service.api.problems import ProblemError
from service.api.schemas import BodyRequest, BodyResponse, RigName

router = APIRouter(tags=["bodies"])

ID_PARAM = PathParam(description="A body id as returned by `POST /bodies`.", examples=[EXAMPLE_ID])
GLB_CONTENT = {GLB: {"schema": {"type": "string", "format": "binary"}}}
NOT_MODIFIED = {304: {"description": "Not modified (`If-None-Match` matched the ETag)."}}
STRING = {"type": "string"}
POST_RESPONSES = {
    201: {"description": "The body as JSON (`Accept: application/json`, the default).",
          "headers": {"Location": {"description": "`/bodies/{id}`", "schema": STRING}}},
    200: {"description": "The body as a rigged GLB (`Accept: model/gltf-binary`).", "content": GLB_CONTENT,
          "headers": {"X-Body-Id": {"description": "The body id.", "schema": STRING},
                      "X-Body-Achieved": {"description": "Compact JSON of the achieved measurements (cm, kg).",
                                          "schema": STRING},
                      "ETag": {"description": "Strong validator of the GLB (hash of body id and rig).",
                               "schema": STRING}}},
    **problem_responses(406, 413, 415, 422, 503)}
GLB_RESPONSES = {
    200: {"description": "The rigged GLB.", "content": GLB_CONTENT,
          "headers": {"ETag": {"description": "Strong validator (hash of body id and rig).", "schema": STRING},
                      "X-Body-Achieved": {"description": "Compact JSON of the achieved measurements (cm, kg).",
                                          "schema": STRING}}},
    **NOT_MODIFIED, **problem_responses(404, 406, 422, 503)}
GET_RESPONSES = {
    200: {"description": "The body as JSON, or as GLB with `Accept: model/gltf-binary`.", "content": GLB_CONTENT},
    **NOT_MODIFIED, **problem_responses(404, 406, 422, 503)}
POST_EXAMPLES = {
    "height_weight": {"summary": "Height and weight", "value": {"measurements": {"height": 180, "weight": 80}}},
    "reference6": {"summary": "Six reference measurements, Mixamo rig", "value": {
        "measurements": {"height": 172.0, "chest_girth": 95.0, "waist_girth": 82.0, "hip_girth": 100.0,
                         "leg_length": 80.0, "shoulder_girth": 115.0}, "rig": "mixamo", "solver": "forest"}},
    "sex_age": {"summary": "Height, weight, sex and age", "value": {
        "measurements": {"height": 165, "weight": 62}, "sex": "female", "age": 35}},
    "strict": {"summary": "Refuse unmet measurements", "value": {
        "measurements": {"height": 160.0, "weight": 110.0}, "strict": True}},
    "mean": {"summary": "The mean body", "value": {}},
}


def _json_bytes(data: Any) -> bytes:
    """Compact JSON (orjson: a tenth of json.dumps' time for a body; NaN cannot occur in a body)."""
    return orjson.dumps(data)


def _json_etag(content: bytes) -> str:
    return f'"{hashlib.sha256(content).hexdigest()[:32]}"'


def json_response(body: dict) -> Response:
    """The 201 answer of `POST /bodies` as JSON."""
    content = _json_bytes(body)
    return Response(content, status_code=201, media_type=JSON,
                    headers={"Location": body["links"]["self"], "ETag": _json_etag(content)})


def _media(request: Request, offered: tuple[str, ...]) -> str:
    """The media type to answer with; ProblemError 406 when Accept allows none of `offered`."""
    media = negotiate(request.headers.get("accept"), offered)
    if media is None:
        raise ProblemError(406, "not-acceptable", f"this route produces {', '.join(offered)}; Accept was "
                           f"{request.headers.get('accept')!r}",
                           [{"field": "Accept", "reason": "no acceptable media type", "allowed": list(offered)}])
    return media


def glb_response(data: bytes | bytearray, etag: str, body: dict, status: int, extra: dict[str, str]) -> Response:
    """The GLB answer; a bytearray (the patched template's buffer) is sent without a copy."""
    headers = {"ETag": etag, "X-Body-Id": body["id"], "X-Body-Achieved": orjson.dumps(body["achieved"]).decode(),
               "Content-Disposition": f'inline; filename="body-{body["id"][:HASH_CHARS]}.glb"', **extra}
    return Response(memoryview(data), status_code=status, media_type=GLB, headers=headers)


def _not_modified(request: Request, etag: str, vary: bool) -> Response | None:
    """The 304 when If-None-Match names `etag`, else None."""
    if not etag_matches(request.headers.get("if-none-match"), etag):
        return None
    headers = {"ETag": etag, "Cache-Control": IMMUTABLE}
    if vary:
        headers["Vary"] = "Accept"
    return Response(status_code=304, headers=headers)


def _send_glb(request: Request, bodies: BodyService, canon: dict, rig: str, vary: bool) -> Response:
    not_modified = _not_modified(request, glb_etag(encode_id(canon), rig), vary)
    if not_modified is not None:
        return not_modified  # answered without solving or encoding the body
    data, etag, body = bodies.glb(canon, rig)
    extra = {"Cache-Control": IMMUTABLE, **({"Vary": "Accept"} if vary else {})}
    return glb_response(data, etag, body, 200, extra)


@router.post("/bodies", status_code=201, response_model=BodyResponse, summary="Make a body",
             responses=POST_RESPONSES)
async def create_body(request: Request, bodies: Bodies,
                spec: Annotated[BodyRequest, Body(openapi_examples=POST_EXAMPLES)]):
    """Make a body from any subset of measurements (cm, kg). Answers `201` with the body JSON and a
    `Location`, or with `Accept: model/gltf-binary`, `200` with the GLB itself."""
    return created_body(bodies, spec, _media(request, OUTPUT_FORMATS))


def created_body(bodies: BodyService, spec: BodyRequest, media: str) -> Response:
    """The answer of `POST /bodies` for a valid request in `media` (JSON: 201; GLB: 200); shared by
    the route and its pre-routing fast path (`service.api.fast_bodies`). ProblemError when refused."""
    canon = bodies.canonical(spec.measurements, spec.rig, spec.solver, spec.strict, spec.sex, spec.age)
    if media == GLB:
        data, etag, body = bodies.glb(canon, spec.rig)
        return glb_response(data, etag, body, 200, {"Content-Location": body["links"]["glb"],
                                                     "Location": body["links"]["self"]})
    return json_response(bodies.body(canon)[0])


@router.get("/bodies/{body_id}.glb", summary="A body as GLB", response_class=Response, responses=GLB_RESPONSES)
async def get_body_glb(
    request: Request,
    bodies: Bodies,
    body_id: Annotated[str, ID_PARAM],
    rig: Annotated[RigName | None, Query(description="Another rig than the one requested.",
                                          examples=["mixamo"])] = None,
):
    """The body's rigged GLB, recomputed from the id if not cached (immutable; `If-None-Match` -> 304)."""
    _media(request, (GLB,))
    canon = bodies.canon_of(body_id)
    return _send_glb(request, bodies, canon, rig or canon["r"], vary=False)


@router.get("/bodies/{body_id}", summary="A body", response_model=BodyResponse, responses=GET_RESPONSES)
async def get_body(request: Request, bodies: Bodies, body_id: Annotated[str, ID_PARAM]):
    """The body of an id, recomputed from the id alone when not cached: the same on every replica and
    after restarts (immutable; `If-None-Match` -> 304)."""
    media = _media(request, OUTPUT_FORMATS)
    canon = bodies.canon_of(body_id)
    if media == GLB:
        return _send_glb(request, bodies, canon, canon["r"], vary=True)
    body, _ = bodies.body(canon)
    content = _json_bytes(body)
    etag = _json_etag(content)
    return _not_modified(request, etag, True) or Response(
        content, media_type=JSON, headers={"ETag": etag, "Cache-Control": IMMUTABLE, "Vary": "Accept"})
