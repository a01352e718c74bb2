"""What runs inside a worker process: set the process up once, then execute one job at a time.

`serve(conn, work)` is the process's main loop: it receives `Task`s on its pipe and sends back
one outcome each, never an exception: `WorkDone` (the result is written to `task.tmp`),
`WorkFailed` (a `JobError` record, and the traceback of an unexpected error for the server's
log) or `WorkCancelled`. When setting up fails (e.g. the work cannot be imported) it sends
`InitFailed` with the traceback and exits, so the job fails with that reason instead of hanging.

What counts as the client's fault: `BvhError` (`invalid-bvh`, with the line) and any other
`service.errors.InputRejected` (`animation-refused`). Every other exception, a plain `ValueError`
from numpy included, is the service's own (`animation-error`).
"""

from __future__ import annotations

import hashlib
import importlib
import json
import math
import os
import signal
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from service.assembly.animate import AnimationOptions
from service.errors import InputRejected
from service.jobs.db import open_database
from service.jobs.store import (ANIMATION, ANIMATION_ERROR, FORMATS, INVALID_BVH, REFUSED, RIG, RIG_REFUSED,
                                RIGGED_ANIMATION, JobError, job_error)
from service.motion.io.bvh_read import MIB, BvhError, BvhLimits

#: The BVH limits of an animation job: the API enforces them on uploads, the worker on every clip.
CLIP_LIMITS = BvhLimits(max_bytes=16 * MIB)
PROGRESS_EVERY_S = 0.2
#: The work of the other kinds of job (the animation work is the manager's, swappable by tests): called
#: as `work(vertices, rig, clip_bytes, options, progress=..., inputs=<the job's input folder>)`.
KIND_WORK = {RIG: "service.assembly.autorigged:rig_work",
             RIGGED_ANIMATION: "service.assembly.autorigged:rigged_animation_work"}


@dataclass(frozen=True)
class Task:
    """One job as a worker process sees it: where its inputs are and where its result goes."""

    id: str
    owner: str  # the manager that claimed it: progress is written only while it still owns the job
    db: str  # the job store's database: an SQLite file's path or a postgresql:// URL
    inputs: str
    rig: str
    options: dict
    tmp: str
    limits: BvhLimits = CLIP_LIMITS
    kind: str = ANIMATION  # one of the store's JOB_KINDS


@dataclass(frozen=True)
class WorkDone:
    tmp: str
    media_type: str
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class WorkFailed:
    error: JobError
    traceback: str | None = None  # an unexpected error's, for the server's log (never the client's)


@dataclass(frozen=True)
class WorkCancelled:
    """The job stopped being this worker's to run (cancelled, or taken over after a restart)."""


@dataclass(frozen=True)
class InitFailed:
    summary: str
    traceback: str


class JobCancelled(Exception):
    """Raised inside a worker by the progress callback when its job is no longer its to run."""


def resolve_work(work: Callable | str) -> Callable:
    """The work function itself, or the one a "module:function" string names."""
    if callable(work):
        return work
    module, _, name = work.partition(":")
    return getattr(importlib.import_module(module), name)


def init_worker(work: Callable | str) -> Callable:
    """Once per worker process: Ctrl-C is the server's to handle; one BLAS thread (the pool scales
    by processes); the work imported before the first job."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threadpool_limits(1)
    return resolve_work(work)


def serve(conn: Connection, work: Callable | str) -> None:
    """The worker process's main loop, until its manager closes the pipe."""
    try:
        fn = init_worker(work)
    except BaseException as exc:  # noqa: BLE001 - reported to the manager, which fails the job and logs it
        conn.send(InitFailed(f"{type(exc).__name__}: {exc}", traceback.format_exc()))
        conn.close()
        return
    while True:
        try:
            task = conn.recv()
        except EOFError:
            return
        conn.send(execute_job(fn, task))


class _Progress:
    """The progress callback handed to the work: `progress(fraction)` or `progress(done, total)`.

    Writes at most every PROGRESS_EVERY_S, only while the job is still this worker's to run;
    raises `JobCancelled` once it is not."""

    def __init__(self, task: Task):
        self.task = task
        self.last, self.value = 0.0, 0.0
        self.con = None

    def write(self, value: float | None = None, pid: int | None = None) -> None:
        if self.con is None:
            self.con = open_database(self.task.db, Path(self.task.inputs)).connect()
        sets, args = ["updated = ?"], [time.time()]
        if value is not None:
            sets.append("progress = ?")
            args.append(value)
        if pid is not None:
            sets.append("worker_pid = ?")
            args.append(pid)
        cur = self.con.execute(f"UPDATE jobs SET {', '.join(sets)} WHERE id = ? AND owner = ? AND state = 'running'",
                               (*args, self.task.id, self.task.owner))
        if cur.rowcount == 0:
            raise JobCancelled(self.task.id)

    def __call__(self, done: float, total: float | None = None, *_args: Any, **_kwargs: Any) -> None:
        try:
            value = float(done) / float(total) if total else float(done)
        except (TypeError, ValueError, ZeroDivisionError):
            return
        if not math.isfinite(value):
            return
        value = min(max(value, self.value), 0.99)  # monotonic; 1.0 only once the result is stored
        now = time.monotonic()
        if now - self.last >= PROGRESS_EVERY_S:
            self.last, self.value = now, value
            self.write(round(value, 4))

    def close(self) -> None:
        if self.con is not None:
            self.con.close()


def _field(result: Any, name: str, default: Any = None) -> Any:
    """A field of the work's result: an object (`AnimationResult`) or a dict."""
    if isinstance(result, dict):
        return result.get(name, default)
    return getattr(result, name, default)


def _jsonable(value: Any) -> Any:
    try:
        json.dumps(value)
        return value
    except (TypeError, ValueError):
        if isinstance(value, dict):
            return {str(k): _jsonable(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [_jsonable(v) for v in value]
        return str(value)


def _read_clip(task: Task) -> bytes:
    clip = (Path(task.inputs) / "clip.bvh").read_bytes()
    if len(clip) > task.limits.max_bytes:  # before the work parses it (with its own, larger default)
        raise BvhError(f"file is larger than {task.limits.max_bytes} bytes")
    return clip


def _store_result(task: Task, result: Any) -> WorkDone:
    data = _field(result, "data")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"the animation work returned {type(data).__name__} data, not bytes")
    data = bytes(data)
    tmp = Path(task.tmp)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    meta = {"frames": _field(result, "frames"), "fps": _field(result, "fps"),
            "duration_s": _field(result, "duration_s"), "bytes": len(data),
            "sha256": hashlib.sha256(data).hexdigest(), "mapping": _field(result, "mapping")}
    media_type = _field(result, "media_type") or FORMATS[task.options["format"]]
    return WorkDone(str(tmp), media_type, _jsonable(meta))


def bvh_error(exc: BvhError, field_name: str = "file") -> JobError:
    """The record of an unreadable clip: the reason, and the 1-based line when there is one."""
    entry: dict[str, Any] = {"field": field_name, "reason": str(exc)}
    if exc.line is not None:
        entry["line"] = exc.line
    return job_error(INVALID_BVH, str(exc), [entry])


def execute_job(fn: Callable, task: Task) -> WorkDone | WorkFailed | WorkCancelled:
    """Run one job; the job's own failures come back as `WorkFailed`, never raised (exceptions such
    as BvhError do not survive pickling with their fields)."""
    progress = _Progress(task)
    try:
        progress.write(0.0, pid=os.getpid())
        vertices = np.load(Path(task.inputs) / "vertices.npy")
        work, extra = (fn, {}) if task.kind == ANIMATION else (resolve_work(KIND_WORK[task.kind]),
                                                               {"inputs": Path(task.inputs)})
        result = work(vertices, task.rig, _read_clip(task), AnimationOptions(**task.options), progress=progress, **extra)
        progress.write()
        return _store_result(task, result)
    except JobCancelled:
        return WorkCancelled()
    except BvhError as exc:
        return WorkFailed(bvh_error(exc))
    except InputRejected as exc:
        kind, name = (RIG_REFUSED, "file") if task.kind == RIG else (REFUSED, "clip")
        return WorkFailed(job_error(kind, str(exc), [{"field": name, "reason": f"{type(exc).__name__}: {exc}"}]))
    except Exception as exc:  # noqa: BLE001 - the service's own fault: a 500 for the client, the traceback logged
        return WorkFailed(job_error(ANIMATION_ERROR, f"{type(exc).__name__}: {exc}"), traceback.format_exc(limit=20))
    finally:
        progress.close()


__all__ = ["CLIP_LIMITS", "KIND_WORK", "Task", "WorkDone", "WorkFailed", "WorkCancelled", "InitFailed", "JobCancelled",
           "resolve_work", "init_worker", "serve", "execute_job", "bvh_error"]
