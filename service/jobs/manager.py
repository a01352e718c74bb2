"""`JobManager`: queues animation jobs in the store and runs them in worker processes.

It never runs work in the caller's thread. It has `workers` slots, each its own worker process
(`pool.WorkerProcess`): a crash of one breaks only its job (`worker-crashed`), the slot gets a
fresh process and the other slots carry on. Queued jobs live in the database, not in the
processes: any manager with a free slot claims the oldest one (so several API processes share
one queue), and `max_queued` bounds it (`QueueFull`). A worker reports progress straight into
the database; cancelling a job marks it `cancelled` there, its worker is stopped (killed when it
is this process's, and it stops itself at its next progress report otherwise) and any result it
still produces is discarded. On start, `running` jobs whose manager is gone (a restart, a crashed
API process) are queued again (their half-written results removed); a job whose worker process
crashed is run again `retries` times before it fails. Results and the history survive restarts;
the retention sweep (`retention.sweep`) runs every `sweep_s`. Each step of a job's life is a
`job_*` event in the log (`job_queued`, `job_started`, `job_retried`, `job_requeued`, `job_done`,
`job_failed`, `job_cancelled`), with the job id.
"""

from __future__ import annotations

import atexit
import hashlib
import logging
import os
import shutil
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.jobs.admission import (DRAIN_WINDOW_S, JobFinished, JobNotFound, ManagerClosed, QueueFull,
                                    QuotaExceeded, retry_after)
from service.jobs.pool import HOST, LIVE_OWNERS, Crashed, Outcome, WorkerProcess, owner_alive
from service.jobs.retention import Retention, sweep
from service.jobs.dask_pool import slot_factory as dask_slot_factory
from service.jobs.store import (ANIMATION_ERROR, CANCELLED, DONE, FAILED, FINISHED, INPUT_LOST, QUEUED, RUNNING,
                                TIMED_OUT, WORKER_CRASHED, Job, JobError, JobStore, canonical_options,
                                content_key, is_job_id, job_error, new_job_id)
from service.jobs.worker import CLIP_LIMITS, InitFailed, Task, WorkDone, WorkFailed
from service.motion.io.bvh_read import BvhLimits
from service.settings import DEFAULT_WORK

log = logging.getLogger("service.jobs")

ORPHAN_MARGIN_S = 60.0  # beyond its timeout, a running job's owner must have killed it
ORPHAN_CHECK_S = 5.0


def _event(message: str, event: str, jid: str, **fields) -> None:
    log.info(message, extra={"fields": {"event": event, "job": jid, **fields}})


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
                 clip_limits: BvhLimits = CLIP_LIMITS, retries: int = 1, per_client: int = 0,
                 retention: Retention | None = None, sweep_s: float = 300.0, database: str | None = None,
                 scheduler: str | None = None):
        if workers < 1 or max_queued < 0 or job_timeout_s <= 0 or retries < 0 or per_client < 0:
            raise ValueError("workers must be >= 1, max_queued, retries and per_client >= 0, the job timeout > 0")
        self.store = JobStore(data_dir, database)
        self.retries, self.per_client, self.retention, self.sweep_s = retries, per_client, retention, sweep_s
        self._last_sweep = 0.0
        self.workers, self.max_queued, self.job_timeout_s = workers, max_queued, job_timeout_s
        self.work, self.poll_s, self.clip_limits = work, poll_s, clip_limits
        self.owner = f"{HOST}:{os.getpid()}:{uuid.uuid4().hex[:12]}"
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
            LIVE_OWNERS.add(self.owner)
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
        LIVE_OWNERS.discard(self.owner)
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
                   if not owner_alive(owner) or (started or 0) < stale_before]
        for jid, owner in self.store.requeue(orphans):
            self._remove_partial(jid)
            _event("job requeued", "job_requeued", jid, previous_owner=owner)

    def _remove_partial(self, jid: str) -> None:
        """The half-written results of a job whose worker is gone."""
        for part in self.store.partial.glob(f"{jid}.*.part"):
            part.unlink(missing_ok=True)

    # -- requests

    def submit(self, body_id: str, rig: str, clip: bytes | Path, options: dict,
               vertices: np.ndarray | Callable[[], np.ndarray], clip_info: dict | None = None, *,
               client: str | None = None, clip_sha256: str | None = None,
               extra: dict[str, bytes] | None = None) -> tuple[Job, bool]:
        """`client`'s job for this request and whether it is new: its own queued, running or done
        one of the same content is returned as it is; another client's done result makes a new job
        done at once (results are shared by content). `clip` may be a file (a spooled upload, with
        its `clip_sha256`); `vertices` may be a function, called only when the job must run. A job of
        another kind than an animation names it in `clip_info["kind"]`, with its `extra` input files.
        Raises QueueFull, QuotaExceeded, ManagerClosed."""
        self.start()
        self.store.init()
        opts = canonical_options(**options)
        digest = clip_sha256 or hashlib.sha256(clip if isinstance(clip, bytes) else clip.read_bytes()).hexdigest()
        content = content_key(body_id, digest, opts, rig)
        info = {"sha256": digest, "bytes": len(clip) if isinstance(clip, bytes) else clip.stat().st_size,
                **(clip_info or {})}
        with self.store.transaction() as con:  # the common cases take no input staging
            known = self._known(con, body_id, rig, info, opts, client, content)
            if known is not None:
                return known
            self._admit(con, client)
        jid = new_job_id()
        array = np.asarray(vertices() if callable(vertices) else vertices, dtype=np.float64)
        staged: Path | None = self.store.stage_inputs(jid, clip, array, extra)
        try:
            with self.store.transaction() as con:
                known = self._known(con, body_id, rig, info, opts, client, content)
                if known is not None:
                    return known
                self._admit(con, client)
                self.store.place_inputs(staged, jid)
                staged = None
                job = self.store.insert(con, jid, body_id, rig, info, opts, client, content)
        finally:
            if staged is not None:
                shutil.rmtree(staged, ignore_errors=True)
        _event("job queued", "job_queued", jid, client=client, content=content)
        self._wake()
        return job, True

    def _known(self, con, body_id: str, rig: str, info: dict, opts: dict, client: str | None,
               content: str) -> tuple[Job, bool] | None:
        """The client's own job of this content, or a new done one sharing a finished result."""
        mine, done = self.store.find(con, content, client)
        if mine is not None:
            return mine, False
        if done is None:
            return None
        path = self.store.result_path(done)
        if path is not None:
            os.utime(path)  # retention counts from the last use
        job = self.store.insert(con, new_job_id(), body_id, rig, info, opts, client, content, done=done)
        _event("job done", "job_done", job.id, client=client, shared_from=done.id)
        return job, True

    def _admit(self, con, client: str | None) -> None:
        """QueueFull / QuotaExceeded (with the wait the queue's measured pace predicts), else nothing."""
        if self.per_client:  # first: a client over its quota would not be helped by a shorter queue
            mine = self.store.unfinished_of(con, client)
            if len(mine) >= self.per_client:
                ahead = self.store.unfinished_before(con, mine[0]) + len(mine) - self.per_client + 1
                raise QuotaExceeded(self.per_client, self._retry_after(con, ahead))
        queued = self.store.count(QUEUED, con)
        if queued >= self.max_queued:
            raise QueueFull(self.max_queued, self._retry_after(con, queued - self.max_queued + 1))

    def _retry_after(self, con, ahead: int) -> int:
        return retry_after(ahead, self.store.recent_finishes(con, time.time() - DRAIN_WINDOW_S), self.workers)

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
        _event("job cancelled", "job_cancelled", jid, was=job.state if not was_running else RUNNING)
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
        if self.retention is not None and time.monotonic() - self._last_sweep > self.sweep_s:
            self._last_sweep = time.monotonic()
            sweep(self.store, self.retention)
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
        task = Task(id=job.id, owner=self.owner, db=self.store.db.url, inputs=str(inputs), rig=job.rig,
                    options=job.options, tmp=str(tmp), limits=self.clip_limits, kind=job.kind)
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
        self._remove_partial(jid)  # a killed worker's half-written result
        if stopped is None and self._retry(jid, crash):
            return
        if stopped == "timeout":
            self._fail(jid, job_error(TIMED_OUT, f"the animation took longer than {self.job_timeout_s:g} s "
                                                 "and was stopped"))
        elif stopped != "cancelled":
            self._fail(jid, job_error(WORKER_CRASHED, f"the worker process running this job {crash.how}; "
                                                      "other jobs were not affected"))
            log.error("worker crashed", extra={"fields": {"event": "worker_crashed", "job": jid, "how": crash.how}})

    def _retry(self, jid: str, crash: Crashed) -> bool:
        """Queue a crashed job again (keeping its turn) unless it has had its `retries`."""
        job = self.store.get(jid)
        if job is None or job.attempts > self.retries or not self.store.requeue([(jid, self.owner)]):
            return False
        log.warning("job retried", extra={"fields": {"event": "job_retried", "job": jid, "attempt": job.attempts,
                                                     "how": crash.how}})
        self._wake()
        return True

    def _complete(self, jid: str, done: WorkDone) -> None:
        tmp = Path(done.tmp)
        with self.store.transaction() as con:
            job = self.store.get(jid, con)
            if job is None or job.state != RUNNING or job.owner != self.owner:
                tmp.unlink(missing_ok=True)  # cancelled meanwhile: the result is discarded
                return
            relative = Path("results") / f"{job.content or jid}.{job.format}"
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
        _event("job failed", "job_failed", jid, kind=error["kind"], detail=error["detail"][:200])

    def _stop_job(self, slot: _Slot, why: str) -> None:
        """Kill the slot's worker process; `_finish` then sees it ended and knows why."""
        if slot.stopped is None:
            slot.stopped = why
            slot.worker.kill()


__all__ = ["JobManager", "QueueFull", "QuotaExceeded", "JobNotFound", "JobFinished", "ManagerClosed", "ORPHAN_MARGIN_S"]
