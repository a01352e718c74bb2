"""The PostgreSQL job store against a real server started here (`postgres_server`): the manager's
behaviour as on SQLite, two managers ("replicas") sharing one queue, and a worker process
reporting progress through its own connection."""

from __future__ import annotations

import time

import pytest
from postgres_server import postgres
from test_jobs import OPTS, VERTS, scripted_work, wait_state

from service.jobs.manager import JobManager, QuotaExceeded
from service.jobs.store import CANCELLED, DONE, FAILED, RUNNING

pytestmark = pytest.mark.slow  # starts a PostgreSQL server


@pytest.fixture(scope="module")
def pg_url():
    with postgres() as url:
        yield url


@pytest.fixture
def managers(tmp_path, pg_url):
    import psycopg

    with psycopg.connect(pg_url, autocommit=True) as con:
        con.execute("DROP TABLE IF EXISTS jobs")
    made = []

    def make(**kw) -> JobManager:
        kw.setdefault("work", scripted_work)
        kw.setdefault("workers", 1)
        kw.setdefault("poll_s", 0.05)
        m = JobManager(tmp_path / "data", database=pg_url, **kw).start()
        made.append(m)
        return m

    yield make
    for m in made:
        m.close()


def submit(m: JobManager, script: str, client: str | None = None, **options):
    return m.submit("body1", "game_engine", script.encode(), {**OPTS, **options}, VERTS, {"source": "upload"},
                    client=client)


def test_jobs_run_dedup_share_and_fail_as_on_sqlite(managers):
    m = managers()
    job, created = submit(m, "sleep=0.3", client="alice")
    assert created and not submit(m, "sleep=0.3", client="alice")[1]
    done = m.wait(job.id)
    assert done.state == DONE and done.progress == 1.0 and done.attempts == 1
    assert m.result_path(done).read_bytes().startswith(b"ANIMsleep=0.3")
    assert abs(done.created - time.time()) < 60, "timestamps keep their precision (double, not real)"
    shared, created = submit(m, "sleep=0.3", client="bob")
    assert created and shared.state == DONE and m.result_path(shared) == m.result_path(done)
    bad, _ = submit(m, "bvh=4")
    assert m.wait(bad.id).error["kind"] == "invalid-bvh"
    crash, _ = submit(m, "exit=3")
    failed = m.wait(crash.id, timeout=30)
    assert failed.state == FAILED and failed.attempts == 2 and failed.error["kind"] == "worker-crashed"
    assert m.counts()[DONE] == 2


def test_a_sql_ascii_database_works_too(pg_url, tmp_path):
    """A database created without a locale (SQL_ASCII, as a bare `initdb` makes it): text must still
    come back as text, or claiming a job compares an id of bytes with a text column."""
    import psycopg

    with psycopg.connect(pg_url, autocommit=True) as con:
        con.execute("DROP DATABASE IF EXISTS ascii_jobs")
        con.execute("CREATE DATABASE ascii_jobs ENCODING 'SQL_ASCII' LC_COLLATE 'C' LC_CTYPE 'C' TEMPLATE template0")
    m = JobManager(tmp_path / "data", database=pg_url.rsplit("/", 1)[0] + "/ascii_jobs", work=scripted_work,
                   workers=1, poll_s=0.05).start()
    try:
        job, _ = submit(m, "sleep=0.1", client="ascii")
        done = m.wait(job.id, timeout=30)
        assert done.state == DONE and isinstance(done.id, str), done
    finally:
        m.close()


def test_cancel_and_quota(managers):
    m = managers(per_client=1)
    slow, _ = submit(m, "sleep=20", client="alice")
    wait_state(m, slow.id, RUNNING)
    assert 0 <= m.get(slow.id).progress < 1
    with pytest.raises(QuotaExceeded):
        submit(m, "sleep=0;other", client="alice")
    assert m.cancel(slow.id).state == CANCELLED
    assert m.wait(submit(m, "sleep=0;other", client="alice")[0].id).state == DONE


def test_two_replicas_share_one_queue(managers):
    a, b = managers(), managers()  # two API processes on one database and one shared volume
    jobs = [submit(a if i % 2 else b, f"sleep=0.5;{i}")[0] for i in range(6)]
    finished = [a.wait(j.id, timeout=60) for j in jobs]
    assert all(j.state == DONE and j.attempts == 1 for j in finished), "each job claimed exactly once"
    owners = {j.owner for j in finished}
    assert owners == {a.owner, b.owner}, "both replicas took work"
    assert b.get(jobs[0].id).state == DONE, "every replica sees every job"
