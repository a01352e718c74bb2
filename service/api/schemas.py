"""The request and response models of the body and operations routes (the OpenAPI document's
schemas, with their examples). Model-independent on purpose: measurement names, ranges and means are
data served by `GET /model`, so `openapi.yaml` is the same whatever model is loaded."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from service.api.body_ids import DEFAULT_RIG, DEFAULT_SOLVER, EXAMPLE_ID
from service.api.http import MAX_BODY_BYTES, OUTPUT_FORMATS
from service.body.model import SOLVERS
from service.body.prior import AGE_RANGE, POOLED, SEXES
from service.rig.rig import RIG_NAMES

MAX_MEASUREMENTS = 64
MAX_BATCH = 1000  # bodies per `POST /bodies:batch`

RigName = Literal[RIG_NAMES]  # type: ignore[valid-type]
SolverName = Literal[SOLVERS]  # type: ignore[valid-type]
SexName = Literal[SEXES]  # type: ignore[valid-type]
Measurement = Annotated[float, Field(strict=True, allow_inf_nan=False)]

EXAMPLE_REQUEST = {"measurements": {"height": 180.0, "weight": 80.0, "waist_girth": 90.0},
                   "rig": "game_engine", "solver": "refine", "strict": False}
EXAMPLE_ACHIEVED = {"height": 180.0, "chest_girth": 96.8123, "waist_girth": 90.0, "hip_girth": 103.4411,
                    "leg_length": 84.9012, "shoulder_girth": 118.2301, "weight": 80.0001, "arm_length": 59.4402,
                    "shoulder_width": 39.1207, "neck_girth": 37.5513, "thigh_girth": 57.9021,
                    "upper_arm_girth": 31.2206}


class BodyRequest(BaseModel):
    """A body to make from any subset of measurements (lengths and girths in cm, weight in kg)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [EXAMPLE_REQUEST]})
    measurements: dict[str, Measurement] = Field(
        default_factory=dict, max_length=MAX_MEASUREMENTS,
        description="Measurement name -> target value: centimetres (cm) for lengths and girths, kilograms (kg) "
                    "for `weight`. Any subset of the model's measurements (see `GET /model` for names, units, "
                    "valid ranges and the mean body); unspecified ones take the most plausible values. Values "
                    "are finite JSON numbers (NaN and infinity are refused), rounded to 1e-4.",
        examples=[{"height": 180.0, "weight": 80.0}])
    sex: SexName | None = Field(None, description="The body's sex: its population's plausibility prior, forest and "
                                                  "start (omitted: either, the pooled population).")
    age: float | None = Field(None, strict=True, allow_inf_nan=False, ge=AGE_RANGE[0], le=AGE_RANGE[1],
                              description="Age in years: conditions the prior on it (omitted: any adult age).")
    rig: RigName = Field(DEFAULT_RIG, description="Skeleton of the GLB: joint names and hierarchy of a target ecosystem.")
    solver: SolverName = Field(
        DEFAULT_SOLVER, description="`refine`: exact (Gauss-Newton on the measurements, within 2 mm / 0.1 kg); "
                                    "`forest` / `linear`: the regression maps alone (need a full input set).")
    strict: bool = Field(False, strict=True,
                         description="Refuse (422) instead of warning when a measurement cannot be met.")


class Links(BaseModel):
    self: str = Field(description="This body as JSON.")
    glb: str = Field(description="This body as a rigged GLB (`model/gltf-binary`); `?rig=` picks another rig.")


class Plausibility(BaseModel):
    mahalanobis: float = Field(description="Distance of the body from the population mean, in standard deviations "
                                           "(of the prior named by `prior`).")
    prior: Literal[(POOLED, *SEXES)] = Field(  # type: ignore[valid-type]
        description="The population the body was made plausible for: `female` or `male` (with `sex`; conditioned "
                    "on `age` when given), else `pooled`.")
    radius: float = Field(description="The plausible radius: bodies farther out are projected back onto it.")


class BodyResponse(BaseModel):
    """A solved body: what was asked, what the mesh measures, and where to fetch it."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": EXAMPLE_ID, "model_version": "d84aa883f3df66d8",
        "requested": {"height": 180.0},
        "achieved": EXAMPLE_ACHIEVED, "residuals": {"height": 0.0},
        "plausibility": {"mahalanobis": 1.2345, "prior": "pooled", "radius": 7.2539}, "warnings": [],
        "sex": None, "age": None, "rig": "game_engine", "solver": "refine", "strict": False,
        "links": {"self": f"/bodies/{EXAMPLE_ID}", "glb": f"/bodies/{EXAMPLE_ID}.glb"},
    }]})
    id: str = Field(description="Deterministic id of the canonical request (valid on any replica, after restarts).")
    model_version: str
    requested: dict[str, float] = Field(description="The requested measurements as used (rounded to 1e-4; cm, kg).")
    achieved: dict[str, float] = Field(description="Every measurement of the resulting mesh (cm, kg).")
    residuals: dict[str, float] = Field(description="achieved - requested, for the requested measurements (cm, kg).")
    plausibility: Plausibility
    warnings: list[str] = Field(description="Measurements moved to keep the body plausible (only when `strict` is "
                                            "false), or that the body is far out in its population.")
    sex: SexName | None = Field(description="The requested sex (null: not given).")
    age: float | None = Field(description="The requested age in years (null: not given).")
    rig: RigName
    solver: SolverName
    strict: bool
    links: Links


class MeasurementInfo(BaseModel):
    name: str
    unit: Literal["cm", "kg"]
    description: str
    iso_8559_1: str | None = Field(None, description="The ISO 8559-1 measurement it corresponds to.")
    min: float = Field(description="Lowest accepted value (in `unit`).")
    max: float = Field(description="Highest accepted value (in `unit`).")
    mean: float = Field(description="The value on the mean body (in `unit`).")


class SexInfo(BaseModel):
    values: list[str] = Field(description="The values `sex` accepts.")


class AgeInfo(BaseModel):
    unit: Literal["years"]
    min: float = Field(description="Lowest accepted age.")
    max: float = Field(description="Highest accepted age.")


class ConditionsInfo(BaseModel):
    """The request fields beside `measurements` that condition the body (null: the model has none)."""

    sex: SexInfo | None = None
    age: AgeInfo | None = None


class ModelInfo(BaseModel):
    """What the loaded model can make."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "model_version": "d84aa883f3df66d8",
        "measurements": [{"name": "height", "unit": "cm", "description": "top of head to sole, vertical",
                          "iso_8559_1": "stature", "min": 148.96, "max": 190.01, "mean": 170.12},
                         {"name": "weight", "unit": "kg", "description": "enclosed volume of the body surface "
                          "x 1010 kg/m^3", "iso_8559_1": "body mass", "min": 42.0, "max": 119.52, "mean": 71.3}],
        "input_sets": {"reference6": ["height", "chest_girth", "waist_girth", "hip_girth", "leg_length",
                                      "shoulder_girth"]},
        "conditions": {"sex": {"values": list(SEXES)}, "age": {"unit": "years", "min": AGE_RANGE[0],
                                                                "max": AGE_RANGE[1]}},
        "rigs": list(RIG_NAMES), "default_rig": DEFAULT_RIG, "solvers": list(SOLVERS),
        "default_solver": DEFAULT_SOLVER, "output_formats": list(OUTPUT_FORMATS),
        "units": {"length": "cm", "mass": "kg", "mesh": "m"}, "max_request_bytes": MAX_BODY_BYTES,
    }]})
    model_version: str
    measurements: list[MeasurementInfo]
    input_sets: dict[str, list[str]] = Field(description="Measurement sets the `forest`/`linear` solvers need one of "
                                                         "(and that give `refine` its best start).")
    conditions: ConditionsInfo = Field(description="`sex` and `age`: their values and range.")
    rigs: list[str]
    default_rig: str
    solvers: list[str]
    default_solver: str
    output_formats: list[str] = Field(description="Media types `POST /bodies` and `GET /bodies/{body_id}` produce "
                                                  "(choose with `Accept`).")
    units: dict[str, str] = Field(description="Units of measurements (cm, kg) and of mesh coordinates (m).")
    max_request_bytes: int


class BatchRequest(BaseModel):
    """Many bodies in one request (`POST /bodies:batch`): each item is a `POST /bodies` body."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"bodies": [
        {"measurements": {"height": 180, "weight": 80}}, {"measurements": {"height": 165, "weight": 62},
                                                           "sex": "female", "age": 35}]}]})
    bodies: list[BodyRequest] = Field(min_length=1, max_length=MAX_BATCH,
                                      description=f"1 to {MAX_BATCH} body requests (cm, kg), answered in order.")


class BatchLine(BaseModel):
    """One line of the NDJSON answer of `POST /bodies:batch`: the item's body, or its problem."""

    model_config = ConfigDict(json_schema_extra={"examples": [
        {"index": 0, "body": {"id": EXAMPLE_ID, "achieved": {"height": 180.0, "weight": 80.0}, "warnings": [],
                              "links": {"self": f"/bodies/{EXAMPLE_ID}", "glb": f"/bodies/{EXAMPLE_ID}.glb"}}},
        {"index": 1, "problem": {"type": "/problems/invalid-request", "status": 422,
                                 "detail": "measurements.height: 500.0 cm is outside the valid range",
                                 "errors": [{"field": "measurements.height", "min": 140.0, "max": 210.0}]}}]})

    index: int = Field(description="Position of the item in `bodies` (0-based).")
    body: BodyResponse | None = Field(None, description="The body (cm, kg), as `POST /bodies` answers it; its GLB "
                                                        "is at `body.links.glb`.")
    problem: dict | None = Field(None, description="RFC 9457 problem of an item that was refused (422: outside the "
                                                   "ranges, or a strict request not met); the other items still "
                                                   "get their bodies.")


class Status(BaseModel):
    status: str
    model_version: str | None = None


__all__ = ["BodyRequest", "BodyResponse", "Links", "Plausibility", "MeasurementInfo", "ModelInfo", "ConditionsInfo",
           "SexInfo", "AgeInfo", "Status", "BatchRequest", "BatchLine", "MAX_BATCH", "RigName", "SolverName", "SexName", "MAX_MEASUREMENTS"]
