"""Cost of the shared request-rate quota (`service.jobs.rates.SharedRate.take`), the one database
statement every limited request pays: microseconds per call in one process, and with two
processes taking at once from the same store (the contended case: one write lock), for SQLite
(`<data>/rates.sqlite3`) and, with `--postgres URL`, PostgreSQL. 8 clients, as in the load run.

`python -m bench.rates [--postgres postgresql://...] [--calls N]`; prints JSON.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import statistics
import tempfile
import time

from service.jobs.rates import SharedRate, rate_database

CLIENTS = 8


def _timed(url: str, data_dir: str, calls: int, ready, go, results) -> None:
    limit = SharedRate(rate_database(url, data_dir), 1e6, 2e6)  # never refuses: every call writes
    limit.take("warm-up")
    ready.put(True)
    go.wait(60)
    times = []
    for i in range(calls):
        t0 = time.perf_counter()
        limit.take(f"client-{i % CLIENTS}")
        times.append(time.perf_counter() - t0)
    results.put(times)


def measure(url: str, data_dir: str, processes: int, calls: int) -> dict:
    ctx = multiprocessing.get_context("spawn")
    ready, go, results = ctx.Queue(), ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=_timed, args=(url, data_dir, calls, ready, go, results)) for _ in range(processes)]
    for p in procs:
        p.start()
    for _ in procs:
        ready.get(timeout=60)
    go.set()
    times = sorted(t for _ in procs for t in results.get(timeout=600))
    for p in procs:
        p.join(10)
    us = [t * 1e6 for t in times]
    return {"processes": processes, "calls": len(us), "median_us": round(statistics.median(us), 1),
            "p99_us": round(us[int(0.99 * (len(us) - 1))], 1), "max_us": round(us[-1], 1)}


def run(postgres: str | None = None, calls: int = 5000) -> dict:
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        out["sqlite"] = [measure("sqlite", tmp, n, calls) for n in (1, 2)]
    if postgres:
        out["postgres"] = [measure(postgres, "/nonexistent", n, calls) for n in (1, 2)]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--postgres", help="a postgresql:// URL to measure as well")
    p.add_argument("--calls", type=int, default=5000, help="calls per process")
    args = p.parse_args()
    print(json.dumps(run(args.postgres, args.calls), indent=1))


if __name__ == "__main__":
    main()
