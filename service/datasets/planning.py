"""From a spec to a `Plan`: the model and clips resolved and checked, and the plan's estimates."""

from __future__ import annotations

from pathlib import Path

from service.body.model import BodyModel
from service.datasets.sampling import Plan, read_csv, resolve_clips
from service.datasets.spec import DatasetSpec
from service.errors import InputRejected

# Measured on one core of the development machine (bench section `dataset`, shared 2-core box):
# seconds per frame for the geometry (retarget amortised over a window, skinning, projection,
# encoding) and per camera render at 320 x 240; bytes of each output per frame.
_SECONDS_GEOMETRY = 0.0007
_SECONDS_RENDER_PER_MPIXEL = 0.11  # per camera: rasterise, read back, PNG-encode the three renders
_BYTES = {"joints3d": 12, "keypoints2d": 9, "vertices": 6 * 13380, "parts": 13380, "measurements": 400}
_RENDER_BYTES_PER_PIXEL = {"depth": 0.21, "segmentation": 0.03, "rgb": 0.24}


def _check_measurements(spec: DatasetSpec, model: BodyModel) -> None:
    for name, (lo, hi) in spec.bodies.measurements.items():
        field = f"bodies.measurements.{name}"
        if name not in model.ranges:
            raise InputRejected(f"{field}: unknown measurement; this model has {', '.join(model.names)}")
        mlo, mhi = model.ranges[name]
        if lo < mlo or hi > mhi:
            unit = model.measurements[name].unit
            raise InputRejected(f"{field}: [{lo}, {hi}] {unit} is outside the model's range [{mlo:g}, {mhi:g}] {unit}")


def make_plan(spec: DatasetSpec, model_dir: str | Path, library_dir: str | Path) -> Plan:
    """The plan of `spec` on the model at `model_dir` and the clip library at `library_dir`."""
    model_dir = Path(model_dir).resolve()
    if not (model_dir / "manifest.json").is_file():
        raise InputRejected(f"model: no trained model in {model_dir}")
    model = BodyModel.load(model_dir)
    _check_measurements(spec, model)
    rows = read_csv(spec.bodies.csv, model.names) if spec.bodies.csv is not None else ()
    for row in rows:
        model.validate({k: v for k, v in row.items() if k not in ("sex", "age")})
    return Plan(spec=spec, model_dir=str(model_dir), model_version=model.version, components=model.k,
                conditioned=bool(model.conditions), clips=resolve_clips(spec, Path(library_dir)), csv_rows=rows)


def estimate(plan: Plan) -> dict:
    """Counts, bytes and single-core seconds the plan is expected to take."""
    spec = plan.spec
    w, h = spec.cameras.resolution
    cams = spec.cameras.count
    per_frame = {o: b * (cams if o == "keypoints2d" else 1) for o, b in _BYTES.items() if o in spec.outputs}
    if "joints3d" in per_frame or "keypoints2d" in per_frame:
        per_frame = {o: b * 53 if o in ("joints3d", "keypoints2d") else b for o, b in per_frame.items()}
    if "vertices" in per_frame and spec.vertices_dtype == "float32":
        per_frame["vertices"] *= 2
    for r in spec.renders:
        per_frame[r] = int(_RENDER_BYTES_PER_PIXEL[r] * w * h * cams)
    per_frame["json"] = 600 + 400 * cams
    seconds = _SECONDS_GEOMETRY + (_SECONDS_RENDER_PER_MPIXEL * w * h * cams / 1e6 if spec.renders else 0.0)
    return {"bodies": spec.bodies.count, "sequences": plan.sequences, "samples": plan.samples,
            "shards": plan.shards, "cameras_per_sample": cams, "clips": [c.name for c in plan.clips],
            "bytes_per_sample": per_frame, "estimated_bytes": int(sum(per_frame.values()) * plan.samples),
            "estimated_core_seconds": round(seconds * plan.samples, 1)}


__all__ = ["make_plan", "estimate"]
