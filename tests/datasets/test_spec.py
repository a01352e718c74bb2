"""Spec validation: every error names the field and the reason; the published JSON Schema is current."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from service.datasets.spec import load_spec, parse_spec, spec_schema
from service.errors import InputRejected

REPO = Path(__file__).resolve().parents[2]
SMALL = REPO / "examples" / "datasets" / "small.yaml"


def _small() -> dict:
    return yaml.safe_load(SMALL.read_text())


def _rejected(data: dict) -> str:
    with pytest.raises(InputRejected) as info:
        parse_spec(data)
    return str(info.value)


def test_the_example_spec_is_valid_and_small():
    spec = load_spec(SMALL)
    samples = spec.bodies.count * spec.motions.sequences_per_body * spec.motions.window
    assert samples <= 200 and -(-samples // spec.shard_size) >= 4
    assert set(spec.outputs) == {"joints3d", "keypoints2d", "vertices", "measurements", "parts", "depth",
                                 "segmentation", "rgb"}
    assert len(spec.motions.clips) == 2


@pytest.mark.parametrize("path, value, field, reason", [
    (("bodies", "count"), 0, "bodies.count", "greater than or equal to 1"),
    (("bodies", "age"), [60, 20], "bodies.age", "minimum is above the maximum"),
    (("bodies", "measurements", "height"), [190, 150], "bodies.measurements.height", "minimum is above"),
    (("cameras", "resolution"), [8, 8], "cameras.resolution", "16-4096"),
    (("motions", "window"), -1, "motions.window", "greater than or equal to 1"),
    (("outputs",), ["joints3d", "normals"], "outputs.1", "joints3d"),
    (("bodies", "sex"), {"female": 0, "male": 0}, "bodies.sex", "positive sum"),
    (("cameras", "elevation"), [0, 95], "cameras.elevation", "outside"),
])
def test_spec_errors_name_the_field_and_the_reason(path, value, field, reason):
    data = _small()
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    message = _rejected(data)
    assert f"{field}:" in message and reason in message, message


def test_unknown_keys_are_refused():
    data = _small()
    data["cameras"]["fov"] = 60
    assert "cameras.fov: Extra inputs are not permitted" in _rejected(data)


def test_plan_errors_name_the_field(small_model_dir, clip_library):
    from service.datasets.planning import make_plan

    data = _small()
    data["bodies"]["measurements"] = {"height": [150, 190], "wingspan": [150, 190]}
    with pytest.raises(InputRejected, match=r"bodies\.measurements\.wingspan: unknown measurement"):
        make_plan(parse_spec(data), small_model_dir, clip_library)
    data["bodies"]["measurements"] = {"height": [100, 190]}
    with pytest.raises(InputRejected, match=r"bodies\.measurements\.height: \[100.0, 190.0\] cm is outside"):
        make_plan(parse_spec(data), small_model_dir, clip_library)
    data = _small()
    data["motions"]["clips"][1]["name"] = "moonwalk"
    with pytest.raises(InputRejected, match=r"motions\.clips\.1\.name: no clip 'moonwalk'"):
        make_plan(parse_spec(data), small_model_dir, clip_library)
    data = _small()
    data["motions"]["window"] = 5000
    with pytest.raises(InputRejected, match=r"motions: clip 'walk' has \d+ frames"):
        make_plan(parse_spec(data), small_model_dir, clip_library)


def test_the_published_schema_is_current():
    published = json.loads((REPO / "docs" / "dataset-spec.schema.json").read_text())
    assert published == spec_schema(), "regenerate: bodies dataset schema > docs/dataset-spec.schema.json"


def test_csv_bodies_meet_their_rows(small_model_dir, clip_library, tmp_path):
    """Bodies from a CSV of measurement vectors (with sex and age columns), relative to the spec."""
    from service.datasets.frames import Context
    from service.datasets.planning import make_plan
    from service.datasets.sampling import draw_body

    (tmp_path / "people.csv").write_text("height,weight,sex,age\n170,65,female,30\n185,90,male,45\n")
    data = _small()
    data["bodies"] = {"count": 3, "csv": "people.csv"}
    (tmp_path / "spec.yaml").write_text(yaml.safe_dump(data))
    plan = make_plan(load_spec(tmp_path / "spec.yaml"), small_model_dir, clip_library)
    draws = [draw_body(plan, i) for i in range(3)]
    assert [(d.sex, d.age, d.targets) for d in draws[:2]] == [("female", 30.0, {"height": 170.0, "weight": 65.0}),
                                                              ("male", 45.0, {"height": 185.0, "weight": 90.0})]
    assert draws[2].targets == draws[0].targets  # rows repeat when there are more bodies than rows
    body = Context.load(plan).body(1)
    assert abs(body.achieved["height"] - 185.0) < 0.5 and abs(body.achieved["weight"] - 90.0) < 0.5
    (tmp_path / "people.csv").write_text("height,wingspan\n170,180\n")
    with pytest.raises(InputRejected, match=r"bodies\.csv: unknown column\(s\) \['wingspan'\]"):
        make_plan(load_spec(tmp_path / "spec.yaml"), small_model_dir, clip_library)
