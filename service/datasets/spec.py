"""The dataset spec: what bodies, motions, cameras and outputs a synthetic dataset holds.

A YAML or JSON file validated by pydantic (`load_spec`); every error names the field and the
reason. The spec together with the body model and the clips fixes every byte of the output: all
random draws are seeded from `seed` and the index of the body, sequence or sample they belong to.
The JSON Schema (`spec_schema`) is published as docs/dataset-spec.schema.json.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from service.body.assets import RIG_NAMES
from service.body.prior import AGE_RANGE, SEXES
from service.errors import InputRejected

OUTPUTS = ("joints3d", "keypoints2d", "vertices", "measurements", "parts", "depth", "segmentation", "rgb")
RENDERS = ("depth", "segmentation", "rgb")
SENSOR_WIDTH_MM = 36.0  # focal lengths are full-frame equivalents

Range = tuple[float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _ordered(value: Range, lo: float | None = None, hi: float | None = None) -> Range:
    a, b = value
    if a > b:
        raise ValueError(f"[{a}, {b}]: the minimum is above the maximum")
    if (lo is not None and a < lo) or (hi is not None and b > hi):
        raise ValueError(f"[{a}, {b}] is outside [{lo}, {hi}]")
    return value


#: A [min, max] measurement range (cm, kg): validated per key, so an error names the measurement.
MeasurementRange = Annotated[Range, AfterValidator(lambda r: _ordered(r, 0.0))]


class Bodies(_Strict):
    """Who is in the dataset: `count` bodies drawn from the model's population (per sex and age),
    or meeting measurements drawn uniformly from `measurements` ranges, or rows of a CSV."""

    count: int = Field(ge=1, le=1_000_000)
    rig: Literal[RIG_NAMES] = "game_engine"  # type: ignore[valid-type]
    sex: dict[Literal[SEXES], float] = Field(  # type: ignore[valid-type]
        default_factory=lambda: {"female": 0.5, "male": 0.5}, description="sex -> weight (drawn per body)")
    age: Range = Field(AGE_RANGE, description="years, drawn uniformly per body")
    measurements: dict[str, MeasurementRange] = Field(default_factory=dict, description="name -> [min, max] (cm, kg)")
    csv: Path | None = Field(None, description="CSV with a header of measurement names (optional `sex`, `age`)")

    @field_validator("sex")
    @classmethod
    def _weights(cls, value: dict[str, float]) -> dict[str, float]:
        if not value or any(w < 0 for w in value.values()) or sum(value.values()) <= 0:
            raise ValueError("weights must be >= 0 with a positive sum")
        return value

    @field_validator("age")
    @classmethod
    def _age(cls, value: Range) -> Range:
        return _ordered(value, *AGE_RANGE)

    @model_validator(mode="after")
    def _one_source(self) -> "Bodies":
        if self.csv is not None and self.measurements:
            raise ValueError("give measurement ranges or a CSV, not both")
        return self


class Clip(_Strict):
    name: str = Field(description="a clip id of the clip library")
    weight: float = Field(1.0, gt=0)


class Motions(_Strict):
    """Which motions: library clips and/or every BVH of a folder, each sequence a `window` of
    frames at `fps` starting on a multiple of `stride` frames, clips drawn by weight."""

    clips: list[Clip] = Field(default_factory=list)
    bvh_dir: Path | None = None
    bvh_weight: float = Field(1.0, gt=0, description="weight of each file of `bvh_dir`")
    sequences_per_body: int = Field(1, ge=1, le=10_000)
    window: int = Field(ge=1, le=10_000, description="frames per sequence")
    fps: float = Field(30.0, gt=0, le=240)
    stride: int = Field(1, ge=1, description="frames between possible window starts")

    @model_validator(mode="after")
    def _some(self) -> "Motions":
        if not self.clips and self.bvh_dir is None:
            raise ValueError("name at least one clip or a bvh_dir")
        return self


class Cameras(_Strict):
    """Cameras of each sequence, aimed at the hips (a tracking camera) from a random direction:
    `azimuth` 0 is in front of the body's rest facing (+Z), `elevation` above the horizon."""

    count: int = Field(1, ge=1, le=64)
    distance: Range = Field((3.0, 4.0), description="metres from the hips")
    elevation: Range = Field((0.0, 20.0), description="degrees")
    azimuth: Range = Field((-180.0, 180.0), description="degrees")
    focal_mm: float = Field(35.0, gt=1, le=2000, description="full-frame (36 mm) equivalent")
    resolution: tuple[int, int] = Field((320, 240), description="width, height in pixels")

    @field_validator("distance")
    @classmethod
    def _distance(cls, value: Range) -> Range:
        return _ordered(value, 0.3)

    @field_validator("elevation")
    @classmethod
    def _elevation(cls, value: Range) -> Range:
        return _ordered(value, -89.0, 89.0)

    @field_validator("azimuth")
    @classmethod
    def _azimuth(cls, value: Range) -> Range:
        return _ordered(value, -360.0, 360.0)

    @field_validator("resolution")
    @classmethod
    def _resolution(cls, value: tuple[int, int]) -> tuple[int, int]:
        if not all(16 <= v <= 4096 for v in value):
            raise ValueError(f"{list(value)}: each side must be 16-4096 pixels")
        return value


class DatasetSpec(_Strict):
    """A synthetic dataset: bodies x motion windows x cameras, the outputs of each frame."""

    name: str = Field("dataset", pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
    seed: int = Field(0, ge=0)
    shard_size: int = Field(1000, ge=1, le=1_000_000, description="samples (frames) per shard")
    bodies: Bodies
    motions: Motions
    cameras: Cameras = Cameras()
    outputs: list[Literal[OUTPUTS]] = Field(default_factory=lambda: list(OUTPUTS))  # type: ignore[valid-type]
    vertices_dtype: Literal["float16", "float32"] = "float16"

    @field_validator("outputs")
    @classmethod
    def _unique(cls, value: list[str]) -> list[str]:
        if not value or len(set(value)) != len(value):
            raise ValueError("list each output once, at least one")
        return value

    @property
    def renders(self) -> list[str]:
        return [o for o in self.outputs if o in RENDERS]

    @property
    def focal_px(self) -> float:
        return self.cameras.focal_mm / SENSOR_WIDTH_MM * self.cameras.resolution[0]


def _field(loc: tuple) -> str:
    return ".".join(str(p) for p in loc) or "spec"


def parse_spec(data: object) -> DatasetSpec:
    """A validated spec from parsed YAML/JSON; `InputRejected` naming each bad field."""
    try:
        return DatasetSpec.model_validate(data)
    except ValidationError as exc:
        reasons = [f"{_field(e['loc'])}: {e['msg']}" for e in exc.errors()]
        raise InputRejected("invalid dataset spec: " + "; ".join(reasons)) from None


def load_spec(path: str | Path) -> DatasetSpec:
    """Read a `.yaml`/`.yml` or `.json` spec; relative paths in it are taken from its folder."""
    import yaml  # only the spec reader needs it

    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputRejected(f"cannot read the spec {path}: {exc.strerror}") from None
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (ValueError, yaml.YAMLError) as exc:
        raise InputRejected(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'YAML'}: {exc}") from None
    spec = parse_spec(data)
    return _relative_to(spec, path.parent)


def _relative_to(spec: DatasetSpec, folder: Path) -> DatasetSpec:
    bodies, motions = spec.bodies, spec.motions
    if bodies.csv is not None and not bodies.csv.is_absolute():
        bodies = bodies.model_copy(update={"csv": (folder / bodies.csv).resolve()})
    if motions.bvh_dir is not None and not motions.bvh_dir.is_absolute():
        motions = motions.model_copy(update={"bvh_dir": (folder / motions.bvh_dir).resolve()})
    return spec.model_copy(update={"bodies": bodies, "motions": motions})


def spec_schema() -> dict:
    return DatasetSpec.model_json_schema()


__all__ = ["OUTPUTS", "RENDERS", "DatasetSpec", "Bodies", "Motions", "Clip", "Cameras", "parse_spec",
           "load_spec", "spec_schema"]
