"""`bodies dataset plan|run|info|verify|schema` through the command line's own entry point."""

from __future__ import annotations

import json

import pytest
import yaml

from service.cli.main import main

pytestmark = pytest.mark.slow  # a worker process


@pytest.fixture
def tiny_spec(tmp_path):
    spec = {"name": "tiny", "seed": 3, "shard_size": 10, "bodies": {"count": 1},
            "motions": {"clips": [{"name": "walk"}], "window": 20, "fps": 30, "stride": 5},
            "cameras": {"count": 2}, "outputs": ["joints3d", "keypoints2d", "measurements"]}
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def test_plan_run_info_verify(tiny_spec, small_model_dir, clip_library, tmp_path, capsys):
    common = ["--model", str(small_model_dir), "--library", str(clip_library)]
    assert main(["dataset", "plan", str(tiny_spec), *common]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["samples"] == 20 and plan["shards"] == 2 and plan["clips"] == ["walk"]
    out = tmp_path / "out"
    assert main(["dataset", "run", str(tiny_spec), *common, "--out", str(out), "--workers", "1"]) == 0
    captured = capsys.readouterr()
    assert "2/2 shards, 20 samples" in captured.out
    assert "20/20 samples" in captured.err and "samples/s" in captured.err and "ETA" in captured.err
    assert main(["dataset", "info", str(out)]) == 0
    assert "tiny: 20/20 samples in 2/2 shards" in capsys.readouterr().out
    assert main(["dataset", "verify", str(out)]) == 0
    (out / "tiny-000001.tar").write_bytes(b"not a shard")
    assert main(["dataset", "verify", str(out)]) == 1
    assert "tiny-000001.tar: sha256 differs" in capsys.readouterr().err


def test_a_bad_spec_exits_2_naming_the_field(tiny_spec, small_model_dir, clip_library, capsys):
    data = yaml.safe_load(tiny_spec.read_text())
    data["cameras"]["count"] = 0
    tiny_spec.write_text(yaml.safe_dump(data))
    assert main(["dataset", "plan", str(tiny_spec), "--model", str(small_model_dir), "--library", str(clip_library)]) == 2
    assert "cameras.count:" in capsys.readouterr().err


def test_schema_is_printed(capsys):
    assert main(["dataset", "schema"]) == 0
    assert json.loads(capsys.readouterr().out)["title"] == "DatasetSpec"
