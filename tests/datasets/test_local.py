"""The local executor end to end on the example spec: layout, fields, determinism, resume, verify."""

from __future__ import annotations

import io
import json
import shutil
import tarfile

import numpy as np
import pytest

from service.datasets.parts import PARTS
from service.datasets.runner import read_manifest, run_dataset, sha256_file, verify_dataset
from service.datasets.worker import compute_shard

pytestmark = pytest.mark.slow  # worker processes, renders


def _members(path) -> dict[str, bytes]:
    with tarfile.open(path) as tar:
        return {m.name: tar.extractfile(m).read() for m in tar.getmembers()}


def test_the_output_folder_has_shards_manifest_and_readme(local_run, small_plan):
    manifest = read_manifest(local_run)
    assert manifest["complete"] and manifest["samples"] == small_plan.samples == 192
    assert [s["name"] for s in manifest["shards"]] == [f"small-{k:06d}.tar" for k in range(4)]
    assert sum(s["samples"] for s in manifest["shards"]) == 192
    assert manifest["parts"] == list(PARTS) and manifest["model_version"] == small_plan.model_version
    readme = (local_run / "README.md").read_text()
    for text in ("Y up", "OpenCV", "millimetres", "keypoints2d", "float16", "pelvis"):
        assert text in readme
    assert verify_dataset(local_run) == []


def test_every_sample_has_every_output_once_with_its_shape(local_run, small_plan):
    keys = []
    for shard in sorted(local_run.glob("small-*.tar")):
        members = _members(shard)
        names = list(members)
        shard_keys = sorted({n.split(".")[0] for n in names})
        keys += shard_keys
        for key in shard_keys:
            meta = json.loads(members[f"{key}.json"])
            assert meta["key"] == key and len(meta["cameras"]) == 2 and 150 < meta["measurements"]["height"] < 200
            with np.load(io.BytesIO(members[f"{key}.npz"])) as z:
                assert z["joints3d"].shape == (53, 3) and z["joints3d"].dtype == np.float32
                assert z["keypoints2d"].shape == (2, 53, 2) and z["visible"].shape == (2, 53)
                assert z["vertices"].shape == (13380, 3) and z["vertices"].dtype == np.float16
                assert z["parts"].shape == (13380,) and z["parts"].max() < len(PARTS)
                # the hips are 0.8-1.2 m above the floor and every vertex is above it (within 3 cm)
                assert z["vertices"][:, 1].min() > -0.03
            for c in range(2):
                for kind in ("depth", "seg", "rgb"):
                    assert members[f"{key}.cam{c}.{kind}.png"].startswith(b"\x89PNG")
    assert keys == [f"{i:09d}" for i in range(192)]  # no sample lost or duplicated


def test_a_shard_recomputed_in_this_process_is_byte_identical(local_run, small_plan, tmp_path):
    record = compute_shard(small_plan, 2, str(tmp_path))
    assert (tmp_path / record["name"]).read_bytes() == (local_run / record["name"]).read_bytes()
    manifest = read_manifest(local_run)
    assert record["sha256"] == manifest["shards"][2]["sha256"]


def test_resume_skips_finished_shards_and_redoes_only_the_missing(local_run, small_plan, tmp_path):
    out = tmp_path / "resume"
    shutil.copytree(local_run, out)
    manifest = read_manifest(out)
    manifest["shards"] = [s for s in manifest["shards"] if s["index"] != 1]  # as if interrupted
    manifest["complete"] = False
    (out / "manifest.json").write_text(json.dumps(manifest))
    (out / "small-000001.tar").unlink()
    (out / ".tmp-small-000003.tar.123.deadbeef").write_bytes(b"partial")  # a killed worker's leftover
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("small-*.tar")}
    records: list = []
    final = run_dataset(small_plan, out, workers=1, records=records)
    assert [r["index"] for r in records] == [1]
    assert final["complete"] and verify_dataset(out) == []
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("small-*.tar") if p.name in before} == before
    assert sha256_file(out / "small-000001.tar") == sha256_file(local_run / "small-000001.tar")
    assert not list(out.glob(".tmp-*"))


def test_verify_reports_a_corrupted_shard(local_run, tmp_path):
    out = tmp_path / "corrupt"
    shutil.copytree(local_run, out)
    data = bytearray((out / "small-000000.tar").read_bytes())
    data[1000] ^= 0xFF
    (out / "small-000000.tar").write_bytes(bytes(data))
    assert verify_dataset(out) == ["small-000000.tar: sha256 differs from the manifest"]


def test_another_spec_is_refused_in_the_same_folder(local_run, small_plan, tmp_path):
    from dataclasses import replace

    from service.errors import InputRejected

    out = tmp_path / "other"
    shutil.copytree(local_run, out)
    other = replace(small_plan, spec=small_plan.spec.model_copy(update={"seed": 8}))
    with pytest.raises(InputRejected, match="holds another dataset"):
        run_dataset(other, out, workers=1)


def test_an_interrupted_run_resumes_without_redoing_finished_shards(local_run, small_plan, tmp_path):
    out = tmp_path / "interrupted"

    def interrupt_after_the_first_shard(done: int, total: int) -> None:
        if done > 0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_dataset(small_plan, out, workers=1, progress=interrupt_after_the_first_shard)
    finished = [s["index"] for s in read_manifest(out)["shards"]]
    assert len(finished) == 1 and not read_manifest(out)["complete"]
    records: list = []
    final = run_dataset(small_plan, out, workers=2, records=records)
    assert sorted(r["index"] for r in records) == sorted(set(range(4)) - set(finished))
    assert final["complete"] and verify_dataset(out) == []
    assert {p.name: sha256_file(p) for p in out.glob("small-*.tar")} == \
        {p.name: sha256_file(p) for p in local_run.glob("small-*.tar")}
