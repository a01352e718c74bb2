"""`JobManager`: queues animation jobs in the store and runs them in worker processes.

It never runs work in the caller's thread. It has `workers` slots, each its own worker process
(`pool.WorkerProcess`): a crash of one breaks only its job (`worker-crashed`), the slot gets a
fresh process and the other slots carry on. Queued jobs live in the database, not in the
processes: any manager with a free slot claims the oldest one (so several API processes share
one queue), and `max_queued` bounds it (`QueueFull`). A worker reports progress straight into
the database; cancelling a job marks it `cancelled` there, its worker is stopped (killed when it
is this process's, and it stops itself at its next progress report otherwise) and any result it
still produces is discarded. On start, `running` jobs whose manager is gone (a restart, a crashed
API process) are queued again; results and the history survive restarts.
"""

from __future__ import annotations

import atexit
import hashlib
import logging
import math
import os
import shutil
import socket
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.jobs.dask_pool import slot_factory as dask_slot_factory
from service.jobs.pool import Crashed, Outcome, WorkerProcess
from service.jobs.store import (ANIMATION_ERROR, CANCELLED, DONE, FAILED, FINISHED, INPUT_LOST, QUEUED, RUNNING,
                                TIMED_OUT, WORKER_CRASHED, Job, JobError, JobStore, canonical_options,
                                is_job_id, job_error, job_id)
from service.jobs.worker import CLIP_LIMITS, InitFailed, Task, WorkDone, WorkFailed
from service.motion.io.bvh_read import BvhLimits
from service.settings import DEFAULT_WORK

log = logging.getLogger("service.jobs")

_LIVE: set[str] = set()  # owner tokens of the managers running in this process
_HOST = socket.gethostname()
ORPHAN_MARGIN_S = 60.0  # beyond its timeout, a running job's owner must have killed it
ORPHAN_CHECK_S = 5.0


class QueueFull(Exception):
    """The queue holds `limit` jobs already; retry after `retry_after` seconds."""

    def __init__(self, limit: int, retry_after: int):
        super().__init__(f"the animation queue is full ({limit} jobs waiting); retry in {retry_after} s")
        self.limit, self.retry_after = limit, retry_after


class JobNotFound(KeyError):
    pass


class JobFinished(Exception):
    """The job has already finished (done or failed): it can no longer be cancelled."""

    def __init__(self, job: Job):
        super().__init__(f"job {job.id} has already finished ({job.state})")
        self.job = job


class ManagerClosed(RuntimeError):
    """The manager has been closed (the server is shutting down)."""


def _owner_alive(owner: str | None) -> bool:
    """Whether the manager that claimed a job still runs (unknown hosts count as alive)."""
    if not owner:
        return False
    host, _, rest = owner.partition(":")
    pid_text, _, _token = rest.partition(":")
    if host != _HOST:
        return True
    try:
        pid = int(pid_text)
    except ValueError:
        return False
    if pid == os.getpid():
        return owner in _LIVE
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass
class _Slot:
    index: int
    worker: WorkerProcess
    job: str | None = None
    started: float = 0.0
    stopped: str | None = None  # why its process was stopped on purpose: "cancelled" | "timeout"


class JobManager:
    """Runs animation jobs in worker processes; see the module docstring.

    `work(vertices, rig, bvh_bytes, options, progress=callback)` returns an object (or dict) with
    `data` (bytes), `media_type`, `frames`, `fps`, `duration_s`, `mapping`; it must be picklable
    by reference (a module-level function) or a "module:function" string. `clip_limits` bound
    every clip a worker reads (the API enforces the same ones on uploads). With `scheduler` (a
    Dask address) each slot runs its jobs on that cluster (`service.jobs.dask_pool`).
    """

    def __init__(self, data_dir: str | Path, *, workers: int = 1, max_queued: int = 64,
                 job_timeout_s: float = 600.0, work: Callable | str = DEFAULT_WORK, poll_s: float = 0.25,
                 clip_limits: BvhLimits = CLIP_LIMITS, scheduler: str | None = None):
        if workers < 1 or max_queued < 0 or job_timeout_s <= 0:
            raise ValueError("workers must be >= 1, max_queued >= 0 and the job timeout > 0")
        self.store = JobStore(data_dir)
        self.workers, self.max_queued, self.job_timeout_s = workers, max_queued, job_timeout_s
        self.work, self.poll_s, self.clip_limits = work, poll_s, clip_limits
        self.owner = f"{_HOST}:{os.getpid()}:{uuid.uuid4().hex[:12]}"
        slot = WorkerProcess if scheduler is None else dask_slot_factory(scheduler)  # scheduler: slots on Dask
        self._slots = [_Slot(i, slot(work, self._wake, f"animation-worker-{i}")) for i in range(workers)]
        self._cv = threading.Condition()
        self._thread: threading.Thread | None = None
        self._started = False
        self._closing = False
        self._kill: set[str] = set()
        self._start_lock = threading.Lock()
        self._last_orphan_check = 0.0

    @property
    def data_dir(self) -> Path:
        return self.store.dir

    # -- lifecycle

    def start(self) -> JobManager:
        """Recover unfinished jobs (if a store exists) and start dispatching; idempotent."""
        with self._start_lock:
            if self._started:
                return self
            if self._closing:
                raise ManagerClosed("the animation job manager is shut down")
            _LIVE.add(self.owner)
            atexit.register(self.close)  # runs before multiprocessing's own exit hook: workers are killed first
            if self.store.exists():
                self.store.init()
                self._recover()
                self._sweep_partial_results()
            self._thread = threading.Thread(target=self._loop, name="animation-jobs", daemon=True)
            self._started = True
            self._thread.start()
            return self

    def close(self, wait: bool = False) -> None:
        """Stop dispatching. `wait`: let running jobs finish first; otherwise their worker processes
        are stopped and the jobs stay `running` in the store, to be re-run at the next start."""
        if wait:
            while any(s.job for s in self._slots) and self._started:
                time.sleep(0.05)
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(10)
        for slot in self._slots:
            slot.worker.stop()
        _LIVE.discard(self.owner)
        atexit.unregister(self.close)
        self._started = False

    def _sweep_partial_results(self) -> None:
        """Half-written results older than any job may run (left by workers killed mid-write)."""
        stale_before = time.time() - self.job_timeout_s - ORPHAN_MARGIN_S
        for part in self.store.partial.glob("*.part"):
            try:
                if part.stat().st_mtime < stale_before:
                    part.unlink(missing_ok=True)
            except FileNotFoundError:
                pass

    def _recover(self) -> None:
        """`running` jobs of managers that are gone go back to the queue (they keep their turn).

        A manager on another host cannot be asked whether it lives (a recreated container has a new
        hostname); a job claimed longer ago than the timeout plus a margin is orphaned all the same,
        since a live owner would have killed it by then."""
        stale_before = time.time() - self.job_timeout_s - ORPHAN_MARGIN_S
        orphans = [(jid, owner) for jid, owner, started in self.store.running()
                   if not _owner_alive(owner) or (started or 0) < stale_before]
        for jid, owner in self.store.requeue(orphans):
            log.info("job requeued", extra={"fields": {"event": "job_requeued", "job": jid, "previous_owner": owner}})

    # -- requests

    def submit(self, body_id: str, rig: str, clip: bytes, options: dict,
               vertices: np.ndarray | Callable[[], np.ndarray], clip_info: dict | None = None) -> tuple[Job, bool]:
        """The job for this request and whether it was (re)queued now; an existing queued, running or
        done one is returned as it is. `vertices` may be a function, called only for a new job.
        Raises QueueFull, ManagerClosed."""
        self.start()
        self.store.init()
        opts = canonical_options(**options)
        digest = hashlib.sha256(clip).hexdigest()
        jid = job_id(body_id, digest, opts, rig)
        existing = self.store.get(jid)
        if existing is not None and self.store.reusable(existing):
            return existing, False
        array = np.asarray(vertices() if callable(vertices) else vertices, dtype=np.float64)
        staged: Path | None = self.store.stage_inputs(jid, clip, array)
        try:
            with self.store.transaction() as con:
                existing = self.store.get(jid, con)
                if existing is not None and self.store.reusable(existing):
                    return existing, False
                queued = self.store.count(QUEUED, con)
                if queued >= self.max_queued:
                    raise QueueFull(self.max_queued, self._retry_after(con, queued))
                self.store.place_inputs(staged, jid)
                staged = None
                info = {"sha256": digest, "bytes": len(clip), **(clip_info or {})}
                job = self.store.insert(con, jid, body_id, rig, info, opts)
        finally:
            if staged is not None:
                shutil.rmtree(staged, ignore_errors=True)
        self._wake()
        return job, True

    def _retry_after(self, con: sqlite3.Connection, queued: int) -> int:
        per_job = self.store.recent_run_s(con) or 5.0
        return int(min(max(math.ceil(per_job * max(queued, 1) / self.workers), 1), 600))

    def get(self, jid: str) -> Job | None:
        return self.store.get(jid) if is_job_id(jid) else None

    def cancel(self, jid: str) -> Job:
        """Cancel a queued or running job (a cancelled one stays cancelled); JobNotFound, JobFinished."""
        if not is_job_id(jid) or not self.store.exists():
            raise JobNotFound(jid)
        with self.store.transaction() as con:
            job = self.store.get(jid, con)
            if job is None:
                raise JobNotFound(jid)
            if job.state in (DONE, FAILED):
                raise JobFinished(job)
            was_running = job.state == RUNNING
            if job.state != CANCELLED:
                now = time.time()
                self.store.update(con, jid, state=CANCELLED, finished=now, updated=now)
            job = self.store.get(jid, con)
        if not was_running:
            self.store.remove_inputs(jid)
        else:
            with self._cv:
                self._kill.add(jid)
                self._cv.notify_all()
        return job

    def result_path(self, job: Job) -> Path | None:
        return self.store.result_path(job)

    def counts(self) -> dict[str, int]:
        return self.store.counts()

    def wait(self, jid: str, timeout: float = 30.0, poll: float = 0.02) -> Job:
        """Poll until the job has finished (for tests and scripts); TimeoutError otherwise."""
        deadline = time.monotonic() + timeout
        while True:
            job = self.get(jid)
            if job is not None and job.state in FINISHED:
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {jid} still {job.state if job else 'missing'} after {timeout} s")
            time.sleep(poll)

    # -- the dispatcher thread

    def _wake(self) -> None:
        with self._cv:
            self._cv.notify_all()

    def _loop(self) -> None:
        while True:
            with self._cv:
                if self._closing:
                    return
                self._cv.wait(self.poll_s)
                if self._closing:
                    return
                kill, self._kill = self._kill, set()
            try:
                self._tick(kill)
            except Exception:  # noqa: BLE001 - the dispatcher must survive a bad tick (e.g. disk full)
                log.exception("job dispatcher error", extra={"fields": {"event": "job_dispatcher_error"}})
                time.sleep(min(1.0, self.poll_s * 4))

    def _tick(self, kill: set[str]) -> None:
        for slot in self._slots:
            outcome = slot.worker.outcome() if slot.job is not None else None
            if outcome is not None:
                self._finish(slot, outcome)
        if not self.store.exists():
            return
        self._police(kill)
        if time.monotonic() - self._last_orphan_check > ORPHAN_CHECK_S:
            self._last_orphan_check = time.monotonic()
            self._recover()
        for slot in self._slots:
            if slot.job is None and not self._closing and not self._dispatch(slot):
                break

    def _police(self, kill: set[str]) -> None:
        """Stop the workers of jobs cancelled (here or by another process) or over their time."""
        running = [s for s in self._slots if s.job]
        if not running:
            return
        states = self.store.states([s.job for s in running])
        now = time.monotonic()
        for slot in running:
            if states.get(slot.job) != RUNNING or slot.job in kill:
                self._stop_job(slot, "cancelled")
            elif now - slot.started > self.job_timeout_s:
                self._stop_job(slot, "timeout")

    def _dispatch(self, slot: _Slot) -> bool:
        """Claim the oldest queued job for `slot`; False when there is none."""
        job = self.store.claim(self.owner)
        if job is None:
            return False
        inputs = self.store.input_dir(job.id)
        if not (inputs / "clip.bvh").is_file() or not (inputs / "vertices.npy").is_file():
            self._fail(job.id, job_error(INPUT_LOST, "the stored input of this job is missing"))
            return True
        tmp = self.store.partial / f"{job.id}.{job.attempts}.{uuid.uuid4().hex[:8]}.part"
        task = Task(id=job.id, owner=self.owner, db=str(self.store.db), inputs=str(inputs), rig=job.rig,
                    options=job.options, tmp=str(tmp), limits=self.clip_limits)
        try:
            slot.worker.run(task)
        except Exception as exc:  # noqa: BLE001 - e.g. no process can be forked, or the work cannot be pickled
            slot.worker.stop()
            log.exception("worker start failed", extra={"fields": {"event": "worker_start_failed", "job": job.id}})
            self._fail(job.id, job_error(ANIMATION_ERROR, f"no worker process could be started: {exc}"))
            return True
        slot.job, slot.started, slot.stopped = job.id, time.monotonic(), None
        log.info("job started", extra={"fields": {"event": "job_started", "job": job.id, "slot": slot.index,
                                                  "attempt": job.attempts}})
        return True

    def _finish(self, slot: _Slot, outcome: Outcome) -> None:
        jid, stopped = slot.job, slot.stopped
        slot.job = slot.stopped = None
        if jid is None:
            raise RuntimeError(f"slot {slot.index} finished with no job")
        try:
            self._settle(jid, outcome, stopped)
        finally:
            job = self.store.get(jid)
            if job is None or job.state in FINISHED:
                self.store.remove_inputs(jid)

    def _settle(self, jid: str, outcome: Outcome, stopped: str | None) -> None:
        """Record what became of the job: its result, its error, or nothing (cancelled)."""
        if isinstance(outcome, WorkDone):
            self._complete(jid, outcome)
        elif isinstance(outcome, WorkFailed):
            if outcome.traceback:
                log.error("animation failed", extra={"fields": {"event": "animation_failed", "job": jid,
                                                                "traceback": outcome.traceback}})
            self._fail(jid, outcome.error)
        elif isinstance(outcome, InitFailed):
            log.error("worker start failed", extra={"fields": {"event": "worker_init_failed", "job": jid,
                                                               "traceback": outcome.traceback}})
            self._fail(jid, job_error(ANIMATION_ERROR, f"the animation worker could not start: {outcome.summary}"))
        elif isinstance(outcome, Crashed):
            self._crashed(jid, outcome, stopped)
        # WorkCancelled: the job stopped being this worker's (its new state is already stored)

    def _crashed(self, jid: str, crash: Crashed, stopped: str | None) -> None:
        for part in self.store.partial.glob(f"{jid}.*.part"):  # a killed worker's half-written result
            part.unlink(missing_ok=True)
        if stopped == "timeout":
            self._fail(jid, job_error(TIMED_OUT, f"the animation took longer than {self.job_timeout_s:g} s "
                                                 "and was stopped"))
        elif stopped != "cancelled":
            self._fail(jid, job_error(WORKER_CRASHED, f"the worker process running this job {crash.how}; "
                                                      "other jobs were not affected"))
            log.error("worker crashed", extra={"fields": {"event": "worker_crashed", "job": jid, "how": crash.how}})

    def _complete(self, jid: str, done: WorkDone) -> None:
        tmp = Path(done.tmp)
        with self.store.transaction() as con:
            job = self.store.get(jid, con)
            if job is None or job.state != RUNNING or job.owner != self.owner:
                tmp.unlink(missing_ok=True)  # cancelled meanwhile: the result is discarded
                return
            relative = Path("results") / f"{jid}.{job.format}"
            os.replace(tmp, self.store.dir / relative)
            now = time.time()
            self.store.update(con, jid, state=DONE, progress=1.0, result=relative.as_posix(),
                              media_type=done.media_type, meta=done.meta, finished=now, updated=now, error=None)
        log.info("job done", extra={"fields": {"event": "job_done", "job": jid}})

    def _fail(self, jid: str, error: JobError) -> None:
        with self.store.transaction() as con:
            job = self.store.get(jid, con)
            if job is None or job.state != RUNNING or job.owner != self.owner:
                return
            now = time.time()
            self.store.update(con, jid, state=FAILED, error=error, finished=now, updated=now)
        self.store.remove_inputs(jid)

    def _stop_job(self, slot: _Slot, why: str) -> None:
        """Kill the slot's worker process; `_finish` then sees it ended and knows why."""
        if slot.stopped is None:
            slot.stopped = why
            slot.worker.kill()


__all__ = ["JobManager", "QueueFull", "JobNotFound", "JobFinished", "ManagerClosed", "ORPHAN_MARGIN_S"]
