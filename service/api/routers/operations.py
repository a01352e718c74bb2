"""Operations and model routes: `/healthz`, `/readyz`, `/metrics`, `/model`, and the undocumented
`/problems/{slug}` (the text of a problem type). `/` belongs to the studio router."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request
from starlette.responses import PlainTextResponse

from service.api.body_ids import DEFAULT_RIG, DEFAULT_SOLVER
from service.api.body_service import RETRY_AFTER_S
from service.api.deps import Bodies, get_metrics
from service.api.http import JSON, MAX_BODY_BYTES, OUTPUT_FORMATS
from service.api.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE, Metrics
from service.api.openapi import problem_responses
from service.api.problems import PROBLEM_TYPES, ProblemError
from service.api.schemas import ModelInfo, Status
from service.body.model import SOLVERS, BodyModel

router = APIRouter()

METRICS_EXAMPLE = ("# HELP bodies_http_requests_total HTTP requests answered, by method, route and status.\n"
                   "# TYPE bodies_http_requests_total counter\n"
                   'bodies_http_requests_total{method="POST",route="/bodies",status="201"} 3\n')
DEFAULT_UNITS = {"length": "cm", "mass": "kg", "mesh": "m"}


@router.get("/problems/{slug}", include_in_schema=False)
def problem_doc(slug: str):
    if slug not in PROBLEM_TYPES:
        raise ProblemError(404, "not-found", f"no problem type {slug!r}")
    title, text = PROBLEM_TYPES[slug]
    return PlainTextResponse(f"{title}\n\n{text}\n")


@router.get("/healthz", tags=["operations"], response_model=Status, response_model_exclude_none=True,
            summary="Liveness", responses={200: {"content": {JSON: {"example": {"status": "ok"}}}}})
async def healthz():
    """The process is up (says nothing about the model: see `/readyz`)."""
    return {"status": "ok"}


@router.get("/readyz", tags=["operations"], response_model=Status, summary="Readiness",
            responses={200: {"content": {JSON: {"example": {"status": "ready", "model_version": "d84aa883f3df66d8"}}}},
                       **problem_responses(503)})
def readyz(request: Request, bodies: Bodies):
    """200 once every worker of this server has loaded the model; 503 problem until then (or if loading failed)."""
    model = bodies.require_model()
    loading = request.app.state.siblings.loading()  # a look at the processes: a plain def, run off the event loop
    if loading:
        raise ProblemError(503, "not-ready", f"{loading} of this server's workers are still loading the body model",
                           headers={"Retry-After": RETRY_AFTER_S})
    return {"status": "ready", "model_version": model.version}


@router.get("/metrics", tags=["operations"], summary="Prometheus metrics", response_class=PlainTextResponse,
            responses={200: {"content": {METRICS_CONTENT_TYPE: {"example": METRICS_EXAMPLE}}}})
def metrics(bodies: Bodies, counters: Annotated[Metrics, Depends(get_metrics)]):
    """Requests by route and status, a latency histogram and bodies generated (this worker)."""
    return PlainTextResponse(counters.render(bodies.model is not None), media_type=METRICS_CONTENT_TYPE)


def _measurement_infos(model: BodyModel) -> list[dict]:
    """Each measurement with unit, description (the manifest's, else the definition's), range and mean."""
    means = model.mean_values()
    specs = {m["name"]: m for m in model.manifest["measurements"]}
    return [{"name": n, "unit": model.measurements[n].unit,
             "description": specs.get(n, {}).get("description", model.measurements[n].description),
             "iso_8559_1": specs.get(n, {}).get("iso_8559_1"),
             "min": model.ranges[n][0], "max": model.ranges[n][1], "mean": round(means[n], 4)} for n in model.names]


def _conditions(model: BodyModel) -> dict:
    """`sex` and `age` as the model takes them ({} for a model trained without their labels)."""
    if not model.conditions:
        return {}
    lo, hi = model.conditions["age"]
    return {"sex": {"values": model.conditions["sex"]}, "age": {"unit": "years", "min": lo, "max": hi}}


@router.get("/model", tags=["model"], response_model=ModelInfo, summary="The loaded model",
            responses=problem_responses(503))
def model_info(bodies: Bodies):
    """Model version; every measurement with unit, description, valid range and mean-body value;
    input sets; the `sex` and `age` conditions; rigs, solvers and output formats offered."""
    model = bodies.require_model()
    return {"model_version": model.version, "measurements": _measurement_infos(model),
            "input_sets": model.input_sets, "conditions": _conditions(model), "rigs": bodies.rigs, "default_rig": DEFAULT_RIG,
            "solvers": list(SOLVERS), "default_solver": DEFAULT_SOLVER, "output_formats": list(OUTPUT_FORMATS),
            "units": model.manifest.get("units", DEFAULT_UNITS), "max_request_bytes": MAX_BODY_BYTES}
