"""`POST /bodies` answered before routing, on the path nearly every request takes.

Between the body guard and the route, FastAPI matches the path against every route, decodes the
JSON once more (the guard has already checked it), validates the resulting dicts in Python mode
and resolves the dependencies: about 0.8 ms a request on this 2-core machine, more than half of
what making a fresh JSON body costs (A/B in one process, `bench/body.py`'s fresh bodies). A
well-formed request is valid JSON for `BodyRequest`; pydantic validates it straight from the bytes
and the answer is the route's own (`created_body`). Everything else (another content type, an
unacceptable `Accept`, a query string, a body the schema refuses, a model still loading) is left
to the FastAPI route, so every error keeps the one documented form; refusals of a valid request
(out of range, unmet strict measurements) are the same ProblemError the route raises, answered as
its exception handler does. `tests/api/test_fast_bodies.py` checks both paths answer the same.
"""

from __future__ import annotations

from pydantic import ValidationError
from starlette.datastructures import Headers
from starlette.responses import Response

from service.api.body_service import BodyService
from service.api.http import BODIES_PATH, OUTPUT_FORMATS, is_json_media, negotiate
from service.api.problems import ProblemError, problem_response
from service.api.routers.bodies import created_body
from service.api.schemas import BodyRequest

def answer(bodies: BodyService, scope: dict, body: bytes, headers: Headers) -> Response | None:
    """The answer of a well-formed `POST /bodies` (`body`: the whole request body), or None to leave
    the request to the route."""
    if scope.get("query_string") or bodies.model is None or not is_json_media(headers.get("content-type", "")):
        return None
    media = negotiate(headers.get("accept"), OUTPUT_FORMATS)
    if media is None:
        return None
    try:
        spec = BodyRequest.model_validate_json(body)
    except ValidationError:
        return None
    try:
        return created_body(bodies, spec, media)
    except ProblemError as exc:
        return problem_response(exc.status, exc.slug, exc.detail, BODIES_PATH, scope.get("request_id", ""), exc.errors,
                                exc.headers)


__all__ = ["answer"]
