"""Job store and manager: worker processes, crashes, queue bound, cancellation, dedup, restarts.

The work functions here are scripted by the "clip" bytes (e.g. b"sleep=1;exit=3"), so each test
says what its worker does; they stand in for `animate_body` and are picklable by reference.
"""

from __future__ import annotations

import logging
import os
import time

import numpy as np
import pytest

from service.errors import InputRejected
from service.jobs.manager import ORPHAN_MARGIN_S, JobFinished, JobManager, JobNotFound, QueueFull
from service.jobs.store import CANCELLED, DONE, FAILED, QUEUED, RUNNING, canonical_options, content_key, new_job_id
from service.motion.io.bvh_read import BvhError, BvhLimits

VERTS = np.arange(12, dtype=float).reshape(4, 3)
OPTS = {"fps": 30, "format": "glb"}


def scripted_work(vertices, rig, bvh, options, progress=None):
    """Obeys `key=value` commands in the clip: sleep (s), exit (os._exit status), bvh (BvhError at
    that line), raise (RuntimeError), refuse (InputRejected), numpy (a bare ValueError)."""
    commands = dict(part.split("=", 1) for part in bvh.decode().split(";") if "=" in part)
    steps = 10
    for i in range(steps):
        if progress:
            progress(i, steps)
        time.sleep(float(commands.get("sleep", 0)) / steps)
        if i == steps // 2:
            if "exit" in commands:
                os._exit(int(commands["exit"]))
            if "bvh" in commands:
                raise BvhError("bad joint", int(commands["bvh"]))
            if "raise" in commands:
                raise RuntimeError(commands["raise"])
            if "refuse" in commands:
                raise InputRejected(commands["refuse"])
            if "numpy" in commands:
                np.zeros(3).reshape(int(commands["numpy"]))  # ValueError: cannot reshape
    data = b"ANIM" + bvh + np.asarray(vertices).tobytes()
    return {"data": data, "media_type": "model/gltf-binary", "frames": 10, "fps": options.fps,
            "duration_s": 10 / options.fps, "mapping": {"Hips": "pelvis", "rig": rig}}


def quick_work(vertices, rig, bvh, options, progress=None):
    """Ignores the script: what a fixed build of the worker would do."""
    return scripted_work(vertices, rig, b"", options, progress)


@pytest.fixture
def managers(tmp_path):
    made = []

    def make(**kw) -> JobManager:
        kw.setdefault("work", scripted_work)
        kw.setdefault("workers", 1)
        kw.setdefault("poll_s", 0.05)
        m = JobManager(tmp_path / "data", **kw).start()
        made.append(m)
        return m

    yield make
    for m in made:
        m.close()


def submit(m: JobManager, script: str, body: str = "body1", **options):
    return m.submit(body, "game_engine", script.encode(), {**OPTS, **options}, VERTS, {"source": "upload"})


def wait_state(m: JobManager, jid: str, state: str, timeout: float = 20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = m.get(jid)
        if job.state == state:
            return job
        time.sleep(0.02)
    raise AssertionError(f"job {jid} is {m.get(jid).state}, not {state}")


def test_content_keys_are_content_addressed_and_job_ids_random():
    a = content_key("b", "0" * 64, {"fps": 30, "format": "glb"}, "mixamo")
    assert a == content_key("b", "0" * 64, {"fps": 30.0, "format": "glb", "start": None, "in_place": False}, "mixamo")
    assert len({a, content_key("c", "0" * 64, OPTS, "mixamo"), content_key("b", "1" * 64, OPTS, "mixamo"),
                content_key("b", "0" * 64, {**OPTS, "in_place": True}, "mixamo"),
                content_key("b", "0" * 64, {**OPTS, "format": "npz"}, "mixamo"),
                content_key("b", "0" * 64, OPTS, "game_engine")}) == 6
    ids = {new_job_id() for _ in range(100)}
    assert len(ids) == 100 and all(len(i) == 32 for i in ids) and a not in ids
    with pytest.raises(ValueError):
        canonical_options(format="fbx")


def test_runs_in_a_worker_process_and_dedups(managers):
    m = managers()
    job, created = submit(m, "sleep=0.2")
    assert created and job.state == QUEUED and len(job.id) == 32
    again, created2 = submit(m, "sleep=0.2")  # in flight: joined
    assert again.id == job.id and not created2
    done = m.wait(job.id)
    assert done.state == DONE and done.progress == 1.0 and done.error is None
    path = m.result_path(done)
    assert path == m.data_dir / "results" / f"{job.content}.glb" and job.content != job.id
    assert path.read_bytes() == b"ANIMsleep=0.2" + VERTS.tobytes()
    assert done.meta["frames"] == 10 and done.meta["fps"] == 30.0 and done.meta["bytes"] == path.stat().st_size
    assert done.meta["mapping"] == {"Hips": "pelvis", "rig": "game_engine"}
    assert done.media_type == "model/gltf-binary" and done.attempts == 1
    # Inputs go once the job is finished: just after its state is committed (a crash in between
    # must leave a re-runnable job), so a reader can briefly see `done` with them still there.
    deadline = time.monotonic() + 5
    while (m.data_dir / "inputs" / job.id).exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not (m.data_dir / "inputs" / job.id).exists(), "inputs are removed once finished"
    reused, created3 = submit(m, "sleep=0.2")
    assert reused.id == job.id and not created3 and reused.state == DONE
    other, created4 = submit(m, "sleep=0.2", format="npz")
    assert other.id != job.id and created4
    assert m.result_path(m.wait(other.id)).name == f"{other.content}.npz"
    assert m.counts()[DONE] == 2


@pytest.mark.slow
def test_progress_is_reported(managers):
    m = managers()
    job, _ = submit(m, "sleep=1.5")
    seen = set()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and m.get(job.id).state != DONE:
        seen.add(m.get(job.id).progress)
        time.sleep(0.05)
    assert any(0.0 < p < 1.0 for p in seen), seen


def test_queue_full(managers):
    m = managers(max_queued=2)
    running, _ = submit(m, "sleep=20;a")
    wait_state(m, running.id, RUNNING)
    submit(m, "sleep=20;b")
    submit(m, "sleep=20;c")
    with pytest.raises(QueueFull) as info:
        submit(m, "sleep=20;d")
    assert info.value.retry_after >= 1 and info.value.limit == 2
    again, created = submit(m, "sleep=20;b")  # a job already queued is not a new one
    assert not created and again.state == QUEUED


def test_cancellation(managers):
    m = managers()
    running, _ = submit(m, "sleep=20;a")
    queued, _ = submit(m, "sleep=0;b")
    wait_state(m, running.id, RUNNING)
    job = m.cancel(queued.id)
    assert job.state == CANCELLED and not (m.data_dir / "inputs" / queued.id).exists()
    t0 = time.monotonic()
    assert m.cancel(running.id).state == CANCELLED
    assert m.cancel(running.id).state == CANCELLED  # idempotent
    nxt, _ = submit(m, "sleep=0;c")
    assert m.wait(nxt.id, timeout=15).state == DONE
    assert time.monotonic() - t0 < 10, "the cancelled worker was stopped, not waited for"
    for jid in (running.id, queued.id):
        job = m.get(jid)
        assert job.state == CANCELLED and job.result is None and job.error is None
        assert not (m.data_dir / "results" / f"{jid}.glb").exists()
    assert not list((m.data_dir / "results" / ".tmp").iterdir())
    with pytest.raises(JobFinished):
        m.cancel(nxt.id)
    with pytest.raises(JobNotFound):
        m.cancel("0" * 32)
    with pytest.raises(JobNotFound):
        m.cancel("not-a-job")
    again, created = submit(m, "sleep=0;b")  # a cancelled job runs again (as a new job) when asked again
    assert created and again.id != queued.id and again.content == queued.content
    assert m.wait(again.id).state == DONE


@pytest.mark.slow
def test_crash_fails_only_its_job(managers):
    m = managers(workers=2)
    slow, _ = submit(m, "sleep=1.5")
    crash, _ = submit(m, "sleep=0.2;exit=3")
    failed = m.wait(crash.id)
    assert failed.state == FAILED and failed.attempts == 2, "retried once, then failed"
    assert failed.error["kind"] == "worker-crashed" and "status 3" in failed.error["detail"]
    assert m.wait(slow.id).state == DONE, "the other worker carried on"
    after, _ = submit(m, "sleep=0")
    assert m.wait(after.id).state == DONE, "the crashed slot got a fresh process"
    retry, created = submit(m, "sleep=0.2;exit=3")  # a failed job runs again when asked again
    assert created and retry.id != crash.id and m.wait(retry.id).state == FAILED


def test_worker_errors_become_error_records(managers):
    m = managers()
    bad, _ = submit(m, "bvh=7")
    err = m.wait(bad.id).error
    assert err == {"kind": "invalid-bvh", "detail": "BVH line 7: bad joint",
                   "errors": [{"field": "file", "reason": "BVH line 7: bad joint", "line": 7}]}
    boom, _ = submit(m, "raise=kaputt")
    err = m.wait(boom.id).error
    assert err["kind"] == "animation-error" and "RuntimeError: kaputt" in err["detail"]
    refused, _ = submit(m, "refuse=not a biped")
    err = m.wait(refused.id).error
    assert err == {"kind": "animation-refused", "detail": "not a biped",
                   "errors": [{"field": "clip", "reason": "InputRejected: not a biped"}]}


def test_a_bare_value_error_is_the_services_fault_and_logged(managers, caplog):
    """Only InputRejected is the client's fault: a ValueError from numpy inside the work is an
    `animation-error` (a 500), with its traceback in the server log."""
    m = managers()
    with caplog.at_level(logging.ERROR, logger="service.jobs"):
        job, _ = submit(m, "numpy=7")
        failed = m.wait(job.id)
    assert failed.state == FAILED and failed.error["kind"] == "animation-error"
    assert failed.error["detail"].startswith("ValueError: cannot reshape")
    logged = [r for r in caplog.records if getattr(r, "fields", {}).get("job") == job.id]
    assert logged and logged[0].fields["event"] == "animation_failed"
    assert "Traceback" in logged[0].fields["traceback"] and "reshape" in logged[0].fields["traceback"]


def test_a_worker_that_cannot_start_fails_its_job_clearly(managers, caplog):
    """The worker's set-up (importing the work) failing is a job error naming why, and logged."""
    m = managers(work="service.no_such_module:work")
    with caplog.at_level(logging.ERROR, logger="service.jobs"):
        job, _ = submit(m, "sleep=0")
        failed = m.wait(job.id)
    assert failed.state == FAILED and failed.error["kind"] == "animation-error"
    assert "could not start" in failed.error["detail"] and "service.no_such_module" in failed.error["detail"]
    logged = [r for r in caplog.records if getattr(r, "fields", {}).get("event") == "worker_init_failed"]
    assert logged and "ModuleNotFoundError" in logged[0].fields["traceback"]


def test_clips_over_the_job_limit_are_refused_by_the_worker(managers):
    """The worker reads every clip with the limits the manager hands it with the job."""
    m = managers(clip_limits=BvhLimits(max_bytes=8))
    job, _ = submit(m, "sleep=0;too long")
    assert m.wait(job.id).error == {"kind": "invalid-bvh", "detail": "BVH: file is larger than 8 bytes",
                                    "errors": [{"field": "file", "reason": "BVH: file is larger than 8 bytes"}]}


def test_timeout(managers):
    m = managers(job_timeout_s=0.5)
    job, _ = submit(m, "sleep=10")
    err = m.wait(job.id, timeout=10).error
    assert err["kind"] == "job-timed-out" and "0.5 s" in err["detail"]


@pytest.mark.slow
def test_restart_keeps_results_and_reruns_unfinished(managers):
    m1 = managers()
    done, _ = submit(m1, "sleep=0")
    m1.wait(done.id)
    running, _ = submit(m1, "sleep=30")
    queued, _ = submit(m1, "sleep=30;q")
    wait_state(m1, running.id, RUNNING)
    m1.close()  # as at a server restart: the worker is stopped, the jobs stay unfinished in the store
    assert m1.get(running.id).state == RUNNING and m1.get(queued.id).state == QUEUED
    m2 = managers(work=quick_work)  # a new server process, here with a worker that is quick
    job = m2.get(done.id)
    assert job.state == DONE and m2.result_path(job).read_bytes().startswith(b"ANIM")
    reused, created = submit(m2, "sleep=0")
    assert not created and reused.id == done.id
    rerun = m2.wait(running.id)
    assert rerun.state == DONE and rerun.attempts == 2
    assert m2.wait(queued.id).state == DONE


def test_job_of_a_manager_on_another_host_is_requeued_after_its_timeout(managers):
    """A recreated container has a new hostname: its old manager cannot be asked, so a job it claimed
    longer ago than the timeout (plus a margin) goes back to the queue."""
    m1 = managers()
    job, _ = submit(m1, "sleep=30")
    wait_state(m1, job.id, RUNNING)
    m1.close()
    with m1.store.transaction() as con:
        con.execute("UPDATE jobs SET owner = 'gone-host:1:token', started = ? WHERE id = ?",
                    (time.time() - m1.job_timeout_s - ORPHAN_MARGIN_S - 1, job.id))
    m2 = managers(work=quick_work)
    assert m2.wait(job.id).state == DONE


def test_lost_result_file_reruns(managers):
    m = managers()
    job, _ = submit(m, "sleep=0")
    path = m.result_path(m.wait(job.id))
    path.unlink()
    again, created = submit(m, "sleep=0")
    assert created and again.id != job.id
    assert m.result_path(m.wait(again.id)).is_file()


def test_no_data_dir_until_used(tmp_path):
    m = JobManager(tmp_path / "data", work=scripted_work, workers=1).start()
    try:
        assert m.get("0" * 32) is None and m.counts()[QUEUED] == 0
        assert not (tmp_path / "data").exists()
    finally:
        m.close()


def test_errors_stored_as_problem_documents_read_as_records(managers):
    """A data dir from before the error record held the problem document itself: it reads as a record."""
    m = managers()
    job, _ = submit(m, "bvh=3")
    m.wait(job.id)
    old = {"type": "/problems/invalid-bvh", "title": "Invalid BVH file", "status": 422, "detail": "BVH line 3: x",
           "instance": f"/jobs/{job.id}", "errors": [{"field": "file", "reason": "BVH line 3: x", "line": 3}]}
    with m.store.transaction() as con:
        m.store.update(con, job.id, error=old)
    assert m.get(job.id).error == {"kind": "invalid-bvh", "detail": "BVH line 3: x", "errors": old["errors"]}
