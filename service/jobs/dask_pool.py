"""Animation jobs on a Dask cluster: a slot whose "process" is a task on a remote worker.

`DaskWorkerProcess` has the interface of `pool.WorkerProcess` (run, outcome, kill, stop), so the
`JobManager` runs jobs on the cluster unchanged: the SQLite job store stays the source of truth
and the task works exactly as a local worker does (`worker.execute_job`: progress written
into the store, the result fsynced to the job's temporary path, then renamed by the manager), so
the data folder must be a path every worker and every API replica reads (shared storage).
API replicas and retargeting workers then scale apart: replicas queue jobs, the cluster runs them.

A lost worker is not a failed job: the scheduler reruns its tasks elsewhere. A cancelled or
timed-out job's task cannot be killed inside the remote worker's thread; its future is cancelled
and the task stops at its next progress report, which finds the job no longer `running`.
"""

from __future__ import annotations

import threading
import uuid
from collections.abc import Callable
from functools import lru_cache

from service.jobs.pool import Crashed, Outcome
from service.jobs.worker import Task, execute_job, resolve_work

_CLIENTS: dict[str, object] = {}
_CLIENTS_LOCK = threading.Lock()


def _client(scheduler: str):
    """One `distributed.Client` per scheduler address in this process, shared by every slot."""
    from distributed import Client  # only a cluster-backed manager needs distributed

    with _CLIENTS_LOCK:
        client = _CLIENTS.get(scheduler)
        if client is None or client.status not in ("running", "connecting"):
            client = Client(scheduler, timeout="30s", set_as_default=False)
            _CLIENTS[scheduler] = client
        return client


@lru_cache(maxsize=8)
def _work_function(work: Callable | str) -> Callable:
    return resolve_work(work)


def run_animation_task(work: Callable | str, task: Task):
    """What a Dask worker runs for one job (one BLAS thread, as in a local worker process)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        return execute_job(_work_function(work), task)


class DaskWorkerProcess:
    """A job slot backed by the Dask cluster at `scheduler`; `on_event` is called when the
    running job's task finishes (from the client's thread)."""

    def __init__(self, work: Callable | str, on_event: Callable[[], None], name: str, scheduler: str):
        self._work, self._on_event, self._name, self._scheduler = work, on_event, name, scheduler
        self._future = None

    def run(self, task: Task) -> None:
        client = _client(self._scheduler)
        self._future = client.submit(run_animation_task, self._work, task, pure=False,
                                     key=f"animation-{task.id}-{uuid.uuid4().hex[:8]}")
        self._future.add_done_callback(lambda _future: self._on_event())

    def outcome(self) -> Outcome | None:
        """The job's outcome once its task has ended; a task that errored or was cancelled on the
        cluster reports as a crash (the job fails as `worker-crashed`, or as its stop reason)."""
        future = self._future
        if future is None or not future.done():
            return None
        self._future = None
        if future.status == "finished":
            return future.result()
        if future.status == "cancelled":
            return Crashed("was cancelled on the Dask cluster")
        return Crashed(f"failed on the Dask cluster ({type(future.exception()).__name__})")

    def kill(self) -> None:
        if self._future is not None:
            self._future.cancel()

    def stop(self) -> None:
        future, self._future = self._future, None
        if future is not None and not future.done():
            future.cancel()


def slot_factory(scheduler: str) -> Callable[[Callable | str, Callable[[], None], str], DaskWorkerProcess]:
    """What `JobManager(slot_factory=...)` takes to run its slots on the cluster at `scheduler`."""
    return lambda work, on_event, name: DaskWorkerProcess(work, on_event, name, scheduler)


__all__ = ["DaskWorkerProcess", "run_animation_task", "slot_factory"]
