"""Clip library routes: `GET /clips` (the built-in and imported clips) and `GET /clips/{clip_id}.bvh`."""

from __future__ import annotations

import hashlib
import json

from fastapi import APIRouter, Path as PathParam, Request
from starlette.responses import Response

from service.api.animation_schemas import DOCS, ClipList
from service.api.deps import Library
from service.api.http import JSON, etag_matches
from service.api.problems import ProblemError

router = APIRouter(tags=["animations"])


@router.get("/clips", summary="The clip library", response_model=ClipList)
def list_clips(library: Library):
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
def get_clip(request: Request, library: Library, clip_id: str = PathParam(examples=["walk"])):
    """The BVH of a library clip (metres, Y up, facing +Z for the built-in ones)."""
    try:
        data = library.get(clip_id)
    except KeyError:
        raise ProblemError(404, "clip-not-found", f"no clip {clip_id[:64]!r}") from None
    etag = f'"{hashlib.sha256(data).hexdigest()[:32]}"'
    headers = {"ETag": etag, "Cache-Control": "no-cache"}
    if etag_matches(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers=headers)
    headers["Content-Disposition"] = f'inline; filename="{clip_id}.bvh"'
    return Response(data, media_type="text/plain; charset=utf-8", headers=headers)


__all__ = ["router"]
