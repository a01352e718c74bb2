"""Where shards are computed: local processes (one per core) or a Dask distributed cluster.

Both run the same task, `compute_shard(plan, shard, out_dir)`, and yield its records as shards
finish, in any order. On Dask a task whose worker dies is rescheduled on another worker by the
scheduler; the shard's atomic write makes the retry indistinguishable from a first run.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed

from service.datasets.sampling import Plan
from service.datasets.worker import compute_shard

DASK_RETRIES = 3  # a task that fails (raises) this many times fails the run; a lost worker is not a failure
#: The environment the README and compose.yaml give dataset workers: Dask's statistical profiler
#: walks the running task's stack every 10 ms on the worker's event loop, which took 3 % of a core
#: per worker on geometry shards (event loop 8.5 % -> 5.5 %) and put Dask 7-11 % behind local
#: processes on 2 cores (measured by bench.dataset's scaling runs; 2-3 % behind without it).
WORKER_ENV = {"DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False"}


def run_local(plan: Plan, shards: list[int], out_dir: str, workers: int) -> Iterator[dict]:
    """Shards on `workers` spawned processes (spawn: no GL or BLAS state inherited from the parent)."""
    if not shards:
        return
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(shards)), mp_context=context) as pool:
        futures = [pool.submit(compute_shard, plan, k, out_dir) for k in shards]
        try:
            for future in as_completed(futures):
                yield future.result()
        finally:
            for future in futures:
                future.cancel()


def run_dask(plan: Plan, shards: list[int], out_dir: str, scheduler: str,
             workers: list[str] | None = None) -> Iterator[dict]:
    """Shards as tasks on the cluster at `scheduler` (tcp://host:port); `out_dir` must be a path
    every worker can write (shared storage). `workers` (addresses) restricts the tasks to those."""
    if not shards:
        return
    from distributed import Client, as_completed as dask_completed  # only a cluster run needs it

    with Client(scheduler, timeout="30s") as client:
        futures = [client.submit(compute_shard, plan, k, out_dir, key=f"shard-{plan.key[:16]}-{k}",
                                 pure=False, retries=DASK_RETRIES, workers=workers) for k in shards]
        try:
            for future in dask_completed(futures):
                yield future.result()
        finally:
            client.cancel(futures)


__all__ = ["run_local", "run_dask", "DASK_RETRIES", "WORKER_ENV"]
