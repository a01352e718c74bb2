"""`POST /bodies:batch`: up to 1,000 bodies in one request, answered as NDJSON while they are made.

For clients that make many bodies at once (synthetic data sets): one request instead of a
thousand, and the first lines arrive after the first bodies rather than after the last. Each line
is one item, in order: its body JSON (exactly what `POST /bodies` answers) or, for an item the
model refuses (outside the ranges, strict and not met), its RFC 9457 problem; one refused item
never fails the others. A malformed request (not a list of body requests) is one 422 problem
before any line. The GLBs are fetched by id (`body.links.glb`), from any replica.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Annotated

import orjson
from fastapi import APIRouter, Body, Request
from starlette.responses import StreamingResponse

from service.api.body_service import BodyService
from service.api.deps import Bodies
from service.api.http import BATCH_PATH, NDJSON
from service.api.openapi import problem_responses
from service.api.problems import PROBLEM_TYPES, ProblemError, problem_type, request_id_of
from service.api.schemas import BatchLine, BatchRequest

router = APIRouter(tags=["bodies"])

LINES_PER_CHUNK = 128  # bodies solved together and written at once (the first lines come after ~30 ms)
BATCH_EXAMPLES = {"two": {"summary": "Two bodies", "value": BatchRequest.model_json_schema()["examples"][0]}}
RESPONSES = {
    200: {"model": BatchLine, "description": f"One `BatchLine` JSON object per line (`{NDJSON}`), one per item, "
                                             "in order: `{\"index\", \"body\"}` or `{\"index\", \"problem\"}`."},
    **problem_responses(413, 415, 422, 503)}


class NdjsonResponse(StreamingResponse):
    media_type = NDJSON


def _problem_of(exc: ProblemError, index: int, request_id: str) -> dict:
    """The problem document of a refused item (as `POST /bodies` would answer it)."""
    title = PROBLEM_TYPES.get(exc.slug, ("Unprocessable Content", ""))[0]
    return {"type": problem_type(exc.slug), "title": title, "status": exc.status, "detail": exc.detail,
            "instance": f"{BATCH_PATH}#bodies.{index}", "errors": exc.errors, "request_id": request_id}


async def _lines(bodies: BodyService, canons: list[dict], request_id: str) -> AsyncIterator[bytes]:
    """The NDJSON lines, LINES_PER_CHUNK bodies solved together at a time."""
    for lo in range(0, len(canons), LINES_PER_CHUNK):
        lines = []
        for index, result in enumerate(bodies.bodies(canons[lo : lo + LINES_PER_CHUNK]), start=lo):
            if isinstance(result, ProblemError):
                if result.status != 422:
                    raise result
                lines.append(orjson.dumps({"index": index, "problem": _problem_of(result, index, request_id)}))
            else:
                lines.append(orjson.dumps({"index": index, "body": result}))
        yield b"\n".join(lines) + b"\n"
        await asyncio.sleep(0)  # between chunks the event loop serves other requests


@router.post(BATCH_PATH, summary="Make many bodies (NDJSON)", response_class=NdjsonResponse, responses=RESPONSES)
async def create_bodies(request: Request, bodies: Bodies,
                        spec: Annotated[BatchRequest, Body(openapi_examples=BATCH_EXAMPLES)]):
    """Make 1 to 1,000 bodies (cm, kg) and stream one NDJSON line per item, in order, as each is
    made. Refused items get a problem line; the request itself fails (422) only when malformed."""
    bodies.require_model()  # 503 before the first line, not in the middle of the stream
    canons = [bodies.canonical(b.measurements, b.rig, b.solver, b.strict, b.sex, b.age) for b in spec.bodies]
    return NdjsonResponse(_lines(bodies, canons, request_id_of(request)), headers={"Cache-Control": "no-store"})


__all__ = ["router", "LINES_PER_CHUNK", "NdjsonResponse"]
