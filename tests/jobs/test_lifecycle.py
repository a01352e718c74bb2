"""Job ownership and quotas, retries, lifecycle log events, Retry-After against the truth, and
retention (TTL, byte budget, crash leftovers, the periodic sweeper).

The work is test_jobs' `scripted_work` (commands in the clip bytes), plus `crash_once`: a worker
that dies the first time it meets a job and succeeds the second time (as after a transient OOM).
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np
import pytest
from test_jobs import OPTS, VERTS, managers, scripted_work, wait_state  # noqa: F401 (managers: a fixture)

from service.jobs.admission import drain_rate
from service.jobs.manager import JobManager, QueueFull, QuotaExceeded
from service.jobs.retention import Retention, sweep
from service.jobs.store import DONE, QUEUED, RUNNING


def crash_once(vertices, rig, bvh, options, progress=None):
    """Exits the worker unless the marker file named by the clip exists (creating it first)."""
    marker = Path(bvh.decode())
    if not marker.exists():
        marker.write_text("crashed once")
        os._exit(9)
    return scripted_work(vertices, rig, b"", options, progress)


def submit(m: JobManager, script: str | bytes, client: str | None = None, **options):
    clip = script if isinstance(script, bytes) else script.encode()
    return m.submit("body1", "game_engine", clip, {**OPTS, **options}, VERTS, {"source": "upload"}, client=client)


def events(caplog, jid: str) -> list[str]:
    return [r.fields["event"] for r in caplog.records if getattr(r, "fields", {}).get("job") == jid]


def test_a_crashed_job_is_retried_once_and_its_life_is_logged(managers, tmp_path, caplog):
    m = managers(work=crash_once)
    with caplog.at_level(logging.INFO, logger="service.jobs"):
        job, _ = submit(m, str(tmp_path / "marker"))
        done = m.wait(job.id, timeout=30)
    assert done.state == DONE and done.attempts == 2
    assert events(caplog, job.id) == ["job_queued", "job_started", "job_retried", "job_started", "job_done"]
    assert not list(m.store.partial.iterdir()), "no half-written result left"


def test_failures_and_cancellations_are_logged(managers, caplog):
    m = managers()
    with caplog.at_level(logging.INFO, logger="service.jobs"):
        bad, _ = submit(m, "bvh=3")
        m.wait(bad.id)
        slow, _ = submit(m, "sleep=20")
        wait_state(m, slow.id, RUNNING)
        m.cancel(slow.id)
    assert events(caplog, bad.id) == ["job_queued", "job_started", "job_failed"]
    assert events(caplog, slow.id) == ["job_queued", "job_started", "job_cancelled"]
    failed = next(r for r in caplog.records if getattr(r, "fields", {}).get("event") == "job_failed")
    assert failed.fields["kind"] == "invalid-bvh"


def test_clients_own_jobs_and_share_results(managers):
    m = managers()
    a, created = submit(m, "sleep=0.3", client="alice")
    joined, again = submit(m, "sleep=0.3", client="alice")
    assert created and not again and joined.id == a.id
    b, created_b = submit(m, "sleep=0.3", client="bob")  # in flight for alice: bob gets his own job
    assert created_b and b.id != a.id and b.client == "bob" and b.state == QUEUED
    m.wait(a.id)
    m.wait(b.id)
    c, created_c = submit(m, "sleep=0.3", client="carol")  # done for others: done at once, same file
    assert created_c and c.state == DONE and m.result_path(c) == m.result_path(m.get(a.id))


def test_per_client_quota(managers):
    m = managers(per_client=2)
    submit(m, "sleep=20;1", client="alice")
    submit(m, "sleep=20;2", client="alice")
    with pytest.raises(QuotaExceeded) as info:
        submit(m, "sleep=20;3", client="alice")
    assert info.value.limit == 2 and info.value.retry_after >= 1
    assert submit(m, "sleep=20;3", client="bob")[1], "another client is not limited"
    assert not submit(m, "sleep=20;1", client="alice")[1], "joining its own job is not a new one"


def test_drain_rate_ignores_idle_time():
    busy = [(0.0, 1.0), (1.0, 2.0), (2.0, 3.0)]
    assert drain_rate(busy, workers=1) == pytest.approx(1.0)
    idle_between = [(0.0, 1.0), (1.0, 2.0), (500.0, 501.0), (501.0, 502.0)]
    assert drain_rate(idle_between, workers=1) == pytest.approx(1.0)
    parallel = [(0.0, 2.0), (0.0, 2.0), (2.0, 4.0), (2.0, 4.0), (4.0, 6.0)]  # 2 workers, 2 s jobs
    assert 0.7 < drain_rate(parallel, workers=2) <= 1.0
    assert drain_rate([], workers=2) == pytest.approx(2 / 5.0)


@pytest.mark.slow
def test_retry_after_is_within_a_factor_2_of_the_truth(managers):
    """Warm up (the pace is measured, not assumed), then another client's jobs fill the queue ahead
    of alice's; her Retry-After is compared with how long she actually has to wait."""
    m = managers(per_client=2, max_queued=3)
    warm = [submit(m, f"sleep=1;w{i}", client=f"warm{i}")[0] for i in range(3)]
    for job in warm:
        m.wait(job.id, timeout=30)
    first = submit(m, "sleep=1;b0", client="bob0")[0]
    wait_state(m, first.id, RUNNING)  # taken by the worker: it no longer counts against the queue
    for i in (1, 2):
        submit(m, f"sleep=1;b{i}", client=f"bob{i}")  # 1 running, 2 queued
    submit(m, "sleep=1;a0", client="alice")
    with pytest.raises(QueueFull) as full:
        submit(m, "sleep=1;a1", client="alice")
    start = time.monotonic()
    while True:
        try:
            submit(m, "sleep=1;a1", client="alice")
            break
        except QuotaExceeded:
            raise
        except QueueFull:
            time.sleep(0.05)
    queue_truth = time.monotonic() - start
    with pytest.raises(QuotaExceeded) as quota:
        submit(m, "sleep=1;a2", client="alice")
    start = time.monotonic()
    while True:
        try:
            submit(m, "sleep=1;a2", client="alice")
            break
        except QueueFull:
            time.sleep(0.05)
    quota_truth = time.monotonic() - start
    print(f"Retry-After vs truth: queue full {full.value.retry_after} s vs {queue_truth:.2f} s, "
          f"quota {quota.value.retry_after} s vs {quota_truth:.2f} s")
    for said, truth in ((full.value.retry_after, queue_truth), (quota.value.retry_after, quota_truth)):
        assert truth / 2 <= said <= 2 * max(truth, 0.5), (said, truth)
    assert quota.value.retry_after >= 2, "alice's jobs wait behind bob's"


def _done_result(m: JobManager, script: str) -> tuple[str, Path]:
    job, _ = submit(m, script)
    done = m.wait(job.id)
    return done.id, m.result_path(done)


def test_retention_expires_old_results_and_keeps_the_budget(managers):
    m = managers()
    old_id, old = _done_result(m, "sleep=0;old")
    mid_id, mid = _done_result(m, "sleep=0;mid")
    new_id, new = _done_result(m, "sleep=0;new")
    now = time.time()
    os.utime(old, (now - 8 * 86400, now - 8 * 86400))
    os.utime(mid, (now - 3600, now - 3600))
    swept = sweep(m.store, Retention(ttl_s=7 * 86400, max_bytes=new.stat().st_size + 1))
    assert swept.results == 2 and not old.exists() and not mid.exists() and new.exists()
    assert m.get(old_id).expired is not None and m.get(mid_id).expired is not None
    assert m.get(new_id).expired is None
    again, created = submit(m, "sleep=0;old")  # an expired result is made anew when asked again
    assert created and m.wait(again.id).state == DONE and m.result_path(m.get(again.id)).is_file()


def test_crash_leftovers_are_removed(managers):
    m = managers()
    _done_result(m, "sleep=0")
    stale = time.time() - 2 * 3600
    leftovers = [m.store.partial / "x.1.abcd.part", m.store.uploads / "u.bvh", m.store.inputs / ".x.1234"]
    leftovers[2].mkdir(parents=True)
    for path in leftovers[:2]:
        path.write_bytes(b"half")
    orphan_inputs = m.store.inputs / ("e" * 32)
    orphan_inputs.mkdir()
    for path in (*leftovers, orphan_inputs):
        os.utime(path, (stale, stale))
    fresh = m.store.uploads / "arriving.bvh"
    fresh.write_bytes(b"still arriving")
    swept = sweep(m.store, Retention())
    assert swept.leftovers == 3 and swept.inputs == 1
    assert not any(p.exists() for p in (*leftovers, orphan_inputs)) and fresh.exists()


@pytest.mark.slow
def test_recovery_removes_the_half_written_results_of_crashed_jobs(managers):
    m1 = managers()
    job, _ = submit(m1, "sleep=30")
    wait_state(m1, job.id, RUNNING)
    m1.close()
    part = m1.store.partial / f"{job.id}.1.deadbeef.part"
    part.write_bytes(np.zeros(1000).tobytes())  # what a worker killed mid-write leaves
    with m1.store.transaction() as con:
        con.execute("UPDATE jobs SET owner = 'gone-host:1:x', started = 0 WHERE id = ?", (job.id,))
    m2 = managers(work=scripted_work)
    assert not part.exists(), "removed when its job was requeued"
    assert m2.get(job.id).state in (QUEUED, RUNNING)


def test_the_sweeper_runs_periodically(managers):
    m = managers(retention=Retention(ttl_s=0.5), sweep_s=0.1)
    jid, path = _done_result(m, "sleep=0")
    deadline = time.monotonic() + 10
    while m.get(jid).expired is None and time.monotonic() < deadline:  # the file goes first, then the mark
        time.sleep(0.05)
    assert not path.exists() and m.get(jid).expired is not None
