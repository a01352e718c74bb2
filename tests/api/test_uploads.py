"""Uploads: the streamed BVH check gives the whole-file parser's verdict (same errors, same lines),
a skeleton the worker would refuse is refused before queuing, and spooled uploads leave no file.
Memory per upload is measured by `bench/uploads.py`, not here."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from motion.test_bvh import edit

from service.api.app import create_app
from service.api.body_service import BodyService
from service.api.deps import get_bodies, get_jobs
from service.jobs.manager import JobManager
from service.jobs.worker import CLIP_LIMITS
from service.motion.io import bvh_check
from service.motion.io.bvh_check import SAMPLE_FRAMES, check_bvh_file
from service.motion.io.bvh_read import BvhError, parse_bvh

ONE_JOINT = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  End Site
  {
    OFFSET 0 5 0
  }
}
MOTION
Frames: 1
Frame Time: 0.04
0 90 0 0 0 0
"""
BROKEN = [edit(20, "1 90 0 90 0 0 0 0"), edit(19, "0 90 0 x 0 0 0 0 0"), edit(20, "1 90 0 90 0 nan 0 0 0"),
          edit(17, "Frames: 3"), edit(17, "Frames: 1"), edit(18, "Frame Time: 0"), edit(13, None),
          edit(1, None), "HIERARCHY\nROOT Hips\n{\n", ""]


def quick_work(vertices, rig, bvh, options, progress=None):
    return {"data": b"glTF", "media_type": "model/gltf-binary", "frames": 1, "fps": 30.0, "duration_s": 0.0}


@pytest.mark.parametrize("text", BROKEN)
def test_the_streamed_check_reports_what_the_parser_reports(tmp_path, text):
    path = tmp_path / "clip.bvh"
    path.write_text(text)
    with pytest.raises(BvhError) as whole:
        parse_bvh(text, limits=CLIP_LIMITS)
    with pytest.raises(BvhError) as streamed:
        check_bvh_file(path, CLIP_LIMITS)
    assert (str(streamed.value), streamed.value.line) == (str(whole.value), whole.value.line)


def test_a_long_clip_is_checked_in_batches(tmp_path, mocap_dir, monkeypatch):
    monkeypatch.setattr(bvh_check, "BATCH", 500)
    data = (mocap_dir / "cmu_01_01.bvh").read_bytes()
    whole = parse_bvh(data, limits=CLIP_LIMITS)
    assert whole.num_frames > 4 * bvh_check.BATCH  # several batches
    path = tmp_path / "long.bvh"
    path.write_bytes(data.replace(b"\n", b"\r\n"))
    sample, duration = check_bvh_file(path, CLIP_LIMITS)
    assert duration == pytest.approx(whole.num_frames * whole.frame_time)
    assert sample.num_frames == SAMPLE_FRAMES and sample.names == whole.names
    lines = data.splitlines()
    lines[-5] = lines[-5].replace(b" ", b" junk ", 1)  # a bad row in the last batch: found, with its line
    path.write_bytes(b"\n".join(lines) + b"\n")
    with pytest.raises(BvhError) as bad:
        check_bvh_file(path, CLIP_LIMITS)
    assert bad.value.line == len(lines) - 4


@pytest.fixture(scope="module")
def client(small_model_dir, tmp_path_factory):
    base = tmp_path_factory.mktemp("uploads")
    app = create_app()
    bodies = BodyService(small_model_dir, app.state.metrics)
    bodies.load()
    jobs = JobManager(base / "jobs", workers=1, work=quick_work, poll_s=0.05)
    app.dependency_overrides.update({get_bodies: lambda: bodies, get_jobs: lambda: jobs})
    c = TestClient(app, raise_server_exceptions=False)
    yield c, jobs
    c.close()
    jobs.close()


def test_what_the_worker_would_refuse_is_refused_before_queuing(client):
    c, jobs = client
    body = c.post("/bodies", json={"measurements": {"height": 170}}).json()["id"]
    r = c.post(f"/bodies/{body}/animations", files={"file": ("one.bvh", ONE_JOINT.encode())})
    assert r.status_code == 422 and r.json()["type"] == "/problems/animation-refused", r.text
    assert r.json()["errors"][0]["field"] == "file" and "biped" in r.json()["detail"]
    assert jobs.counts()["queued"] == 0 and not list(jobs.store.uploads.glob("*")), "nothing queued or left"
    ok = c.post(f"/bodies/{body}/animations", files={"file": ("walk.bvh", c.get("/clips/walk.bvh").content)})
    assert ok.status_code == 202, ok.text
    assert jobs.wait(ok.json()["job_id"]).state == "done"
    assert not list(jobs.store.uploads.glob("*")), "the spooled upload is removed once queued"
