"""The shared request-rate limit (`service.jobs.rates`): the GCRA's exact answers on a fake clock,
and two processes counting against one file (or one PostgreSQL database) together enforcing one
rate, where per-process buckets would allow twice as many."""

from __future__ import annotations

import multiprocessing
import time

import pytest
from postgres_server import postgres

from service.jobs.rates import RATES_FILE, SharedRate, rate_database

RATE, BURST, SECONDS = 20.0, 10.0, 2.0


def test_burst_then_the_exact_wait(tmp_path):
    now = [1000.0]
    limit = SharedRate(rate_database("sqlite", tmp_path), rate=2.0, burst=4.0, clock=lambda: now[0])
    assert [limit.take("a") for _ in range(4)] == [0.0] * 4  # the burst
    assert limit.take("a") == pytest.approx(0.5) and limit.take("a") == pytest.approx(0.5), "refusals take nothing"
    assert limit.take("b") == 0.0, "clients have their own buckets"
    now[0] += 0.5
    assert limit.take("a") == 0.0 and limit.take("a") == pytest.approx(0.5)
    now[0] += 10.0  # idle: the bucket fills up to the burst, no more
    assert [limit.take("a") for _ in range(5)][-2:] == [0.0, pytest.approx(0.5)]
    assert (tmp_path / RATES_FILE).is_file()


def test_full_buckets_are_pruned(tmp_path):
    now = [1000.0]
    limit = SharedRate(rate_database("sqlite", tmp_path), rate=1.0, burst=2.0, clock=lambda: now[0])
    for client in ("a", "b", "c"):
        limit.take(client)
    now[0] += 120.0
    limit.take("d")
    con = limit.database.connect()
    assert [row[0] for row in con.execute("SELECT client FROM rate_buckets")] == ["d"]
    con.close()


def _hammer(url: str, data_dir: str, ready, go, results) -> None:
    """Requests as fast as one process can send them for SECONDS from `go`; how many were allowed."""
    limit = SharedRate(rate_database(url, data_dir), RATE, BURST)
    limit.take("warm-up")  # connection and table, before the clock starts
    ready.put(True)
    go.wait(60)
    allowed, end = 0, time.time() + SECONDS
    while time.time() < end:
        allowed += limit.take("client") == 0.0
    results.put(allowed)


def _allowed(url: str, data_dir, processes: int) -> list[int]:
    ctx = multiprocessing.get_context("spawn")
    ready, go, results = ctx.Queue(), ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=_hammer, args=(url, str(data_dir), ready, go, results)) for _ in range(processes)]
    for p in procs:
        p.start()
    for _ in procs:
        ready.get(timeout=60)
    go.set()
    counts = [results.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(10)
    return counts


def assert_one_rate(counts: list[int]) -> None:
    expected = BURST + RATE * SECONDS  # 50: what one client may send in SECONDS from a full bucket
    assert all(c > 0 for c in counts), f"both processes took part: {counts}"
    assert expected - 3 <= sum(counts) <= expected + 3, f"{counts} allowed; one rate allows {expected:.0f}"


def test_two_processes_on_one_sqlite_file_enforce_one_rate(tmp_path):
    assert_one_rate(_allowed("sqlite", tmp_path, 2))


@pytest.mark.slow  # starts a PostgreSQL server
def test_two_processes_on_one_postgres_database_enforce_one_rate(tmp_path):
    with postgres() as url:
        assert_one_rate(_allowed(url, tmp_path, 2))
