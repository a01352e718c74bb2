"""Animation jobs: a SQLite job store and a manager running the work in worker processes.

Data directory (`$BODIES_DATA`, else `./data`)::

    jobs.sqlite3            the job store (WAL mode; shared by every API process on the host)
    inputs/<job id>/        what a queued or running job needs: clip.bvh, vertices.npy
                            (removed when the job finishes, so a restart can re-run it)
    results/<job id>.<fmt>  finished results (glb or npz), kept across restarts
    results/.tmp/           results being written (moved into place atomically when done)

States: `queued` -> `running` -> `done` | `failed`; `queued`/`running` -> `cancelled`.

The job id is content-addressed: a hash of (body id, SHA-256 of the clip bytes, the options as
canonical JSON, rig), so an identical request reuses the finished result or joins the job in
flight. A failed or cancelled job, or a done one whose result file has gone, runs again when
requested again.

`JobManager` never runs work in the caller's thread. It has `workers` slots, each a
single-process `ProcessPoolExecutor`: a crash of one worker process (a segfault, `os._exit`,
the OOM killer) breaks only that executor, so exactly its job fails (`worker-crashed`), the slot
gets a fresh executor and the other slots carry on. Queued jobs live in the database, not in
the executors: any manager with a free slot claims the oldest one (so several API processes
share one queue), and `max_queued` bounds it (`QueueFull`, answered 429 with Retry-After).
A worker reports progress straight into the database; cancelling a job marks it `cancelled`
there, its worker is stopped (killed when it is this process's, and it stops itself at its next
progress report otherwise) and any result it still produces is discarded. On start, `running`
jobs whose manager is gone (a restart, a crashed API process) are queued again; results and
the history survive restarts.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import multiprocessing
import os
import shutil
import signal
import socket
import sqlite3
import threading
import time
import traceback
import uuid
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

log = logging.getLogger("service.jobs")

DATA_ENV = "BODIES_DATA"
WORKERS_ENV = "BODIES_ANIMATION_WORKERS"
QUEUE_ENV = "BODIES_ANIMATION_QUEUE"
TIMEOUT_ENV = "BODIES_ANIMATION_TIMEOUT"
DEFAULT_MAX_QUEUED = 64
DEFAULT_TIMEOUT_S = 600.0
DEFAULT_WORK = "service.assembly.animate:animate_body"
FORMATS = {"glb": "model/gltf-binary", "npz": "application/x-npz"}
ID_CHARS = 32

QUEUED, RUNNING, DONE, FAILED, CANCELLED = "queued", "running", "done", "failed", "cancelled"
STATES = (QUEUED, RUNNING, DONE, FAILED, CANCELLED)
UNFINISHED = (QUEUED, RUNNING)
FINISHED = (DONE, FAILED, CANCELLED)

# Problem types of job errors (slug -> title, explanation); the API serves them under /problems/.
JOB_PROBLEMS: dict[str, tuple[str, str]] = {
    "invalid-bvh": ("Invalid BVH file",
                    "The motion file could not be read: `errors[0]` gives the reason and the 1-based `line` "
                    "of the file where it was found (none when it concerns the whole file)."),
    "worker-crashed": ("Animation worker crashed",
                       "The process computing this animation exited unexpectedly (a crash, or killed, e.g. for "
                       "running out of memory). Other jobs were not affected; request the animation again to "
                       "retry."),
    "job-timed-out": ("Animation timed out", "The animation took longer than the server's time limit per job."),
    "animation-refused": ("Animation refused",
                          "The clip cannot drive this body with these options: e.g. its skeleton is not a biped, "
                          "the time range is empty, or the result would have too many frames; `detail` says why."),
    "animation-error": ("Animation failed",
                        "Computing the animation raised an unexpected error; `detail` says which."),
    "input-lost": ("Job input lost",
                   "The stored input of an unfinished job was missing after a restart; request it again."),
}


def default_data_dir() -> Path:
    return Path(os.environ.get(DATA_ENV) or "data")


def _env_number(name: str, default: float, cast=int):
    value = os.environ.get(name, "").strip()
    if not value:
        return default
    try:
        return cast(value)
    except ValueError:
        raise ValueError(f"{name} must be a number, got {value!r}") from None


def default_workers() -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, cores)


# ----------------------------------------------------------------------------- ids and records

class QueueFull(Exception):
    """The queue holds `limit` jobs already; retry after `retry_after` seconds."""

    def __init__(self, limit: int, retry_after: int):
        super().__init__(f"the animation queue is full ({limit} jobs waiting); retry in {retry_after} s")
        self.limit, self.retry_after = limit, retry_after


class JobNotFound(KeyError):
    pass


class JobFinished(Exception):
    """The job has already finished (done or failed): it can no longer be cancelled."""

    def __init__(self, job: "Job"):
        super().__init__(f"job {job.id} has already finished ({job.state})")
        self.job = job


class ManagerClosed(RuntimeError):
    """The manager has been closed (the server is shutting down)."""


class JobCancelled(Exception):
    """Raised inside a worker by the progress callback when its job is no longer its to run."""


def canonical_options(fps: float = 30.0, start: float | None = None, end: float | None = None,
                      in_place: bool = False, format: str = "glb") -> dict:
    """The options as they enter the job id: floats rounded to 1e-4, fixed keys."""
    def num(v):
        return None if v is None else float(round(float(v), 4))

    if format not in FORMATS:
        raise ValueError(f"format must be one of {sorted(FORMATS)}, got {format!r}")
    return {"end": num(end), "format": format, "fps": num(fps), "in_place": bool(in_place), "start": num(start)}


def _canonical_json(value) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def job_id(body_id: str, clip_sha256: str, options: dict, rig: str) -> str:
    payload = _canonical_json({"b": body_id, "c": clip_sha256, "o": canonical_options(**options), "r": rig})
    return hashlib.sha256(payload.encode()).hexdigest()[:ID_CHARS]


def is_job_id(value: str) -> bool:
    return isinstance(value, str) and len(value) == ID_CHARS and all(c in "0123456789abcdef" for c in value)


@dataclass
class Job:
    id: str
    state: str
    progress: float
    body_id: str
    rig: str
    clip: dict  # {"source": "library"|"upload", "id"?, "name"?, "sha256", "bytes"}
    options: dict  # canonical_options
    created: float
    updated: float
    error: dict | None = None  # problem+json
    result: str | None = None  # path relative to the data dir
    media_type: str | None = None
    meta: dict = field(default_factory=dict)  # frames, fps, duration_s, bytes, sha256, mapping
    started: float | None = None
    finished: float | None = None
    attempts: int = 0
    owner: str | None = None

    @property
    def format(self) -> str:
        return self.options["format"]

    @property
    def finished_state(self) -> bool:
        return self.state in FINISHED


_COLUMNS = ("id", "state", "progress", "body_id", "rig", "clip", "options", "created", "updated", "error",
            "result", "media_type", "meta", "started", "finished", "attempts", "owner")
_JSON_COLUMNS = {"clip", "options", "error", "meta"}

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    state TEXT NOT NULL CHECK (state IN ('queued', 'running', 'done', 'failed', 'cancelled')),
    progress REAL NOT NULL DEFAULT 0,
    body_id TEXT NOT NULL,
    rig TEXT NOT NULL,
    clip TEXT NOT NULL,
    options TEXT NOT NULL,
    created REAL NOT NULL,
    updated REAL NOT NULL,
    error TEXT,
    result TEXT,
    media_type TEXT,
    meta TEXT,
    started REAL,
    finished REAL,
    attempts INTEGER NOT NULL DEFAULT 0,
    owner TEXT,
    worker_pid INTEGER
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (state, created);
"""


def _row_to_job(row: sqlite3.Row) -> Job:
    values = {}
    for key in _COLUMNS:
        v = row[key]
        if key in _JSON_COLUMNS:
            v = json.loads(v) if v else ({} if key == "meta" else None)
        values[key] = v
    return Job(**values)


def problem(slug: str, status: int, detail: str, job: str, errors: list[dict] | None = None) -> dict:
    title = JOB_PROBLEMS.get(slug, (slug.replace("-", " ").capitalize(), ""))[0]
    return {"type": f"/problems/{slug}", "title": title, "status": status, "detail": detail,
            "instance": f"/jobs/{job}", "errors": errors or []}


# ----------------------------------------------------------------------------- the store

def _connect(path: Path) -> sqlite3.Connection:
    con = sqlite3.connect(path, timeout=30.0, isolation_level=None, check_same_thread=False)
    con.row_factory = sqlite3.Row
    con.execute("PRAGMA synchronous=NORMAL")
    return con


class JobStore:
    """The jobs table of `<data dir>/jobs.sqlite3` and the files next to it."""

    def __init__(self, data_dir: str | Path):
        self.dir = Path(data_dir)
        self.db = self.dir / "jobs.sqlite3"
        self.results = self.dir / "results"
        self.inputs = self.dir / "inputs"
        self._ready = False
        self._lock = threading.Lock()

    def exists(self) -> bool:
        return self._ready or self.db.is_file()

    def init(self) -> None:
        with self._lock:
            if self._ready:
                return
            for d in (self.dir, self.results, self.results / ".tmp", self.inputs):
                d.mkdir(parents=True, exist_ok=True)
            con = _connect(self.db)
            try:
                con.execute("PRAGMA journal_mode=WAL")
                con.executescript(SCHEMA)
            finally:
                con.close()
            self._ready = True

    @contextmanager
    def read(self):
        con = _connect(self.db)
        try:
            yield con
        finally:
            con.close()

    @contextmanager
    def transaction(self):
        """A write transaction (BEGIN IMMEDIATE: one writer at a time across processes)."""
        con = _connect(self.db)
        try:
            con.execute("BEGIN IMMEDIATE")
            try:
                yield con
            except BaseException:
                con.execute("ROLLBACK")
                raise
            con.execute("COMMIT")
        finally:
            con.close()

    def get(self, jid: str, con: sqlite3.Connection | None = None) -> Job | None:
        if con is None:
            if not self.exists():
                return None
            with self.read() as c:
                return self.get(jid, c)
        row = con.execute(f"SELECT {', '.join(_COLUMNS)} FROM jobs WHERE id = ?", (jid,)).fetchone()
        return _row_to_job(row) if row else None

    def update(self, con: sqlite3.Connection, jid: str, **values) -> None:
        values.setdefault("updated", time.time())
        sets = ", ".join(f"{k} = ?" for k in values)
        args = [json.dumps(v) if k in _JSON_COLUMNS and v is not None else v for k, v in values.items()]
        con.execute(f"UPDATE jobs SET {sets} WHERE id = ?", (*args, jid))

    def count(self, state: str, con: sqlite3.Connection | None = None) -> int:
        if con is None:
            if not self.exists():
                return 0
            with self.read() as c:
                return self.count(state, c)
        return con.execute("SELECT COUNT(*) FROM jobs WHERE state = ?", (state,)).fetchone()[0]

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(STATES, 0)
        if self.exists():
            with self.read() as con:
                out.update(dict(con.execute("SELECT state, COUNT(*) FROM jobs GROUP BY state").fetchall()))
        return out

    def input_dir(self, jid: str) -> Path:
        return self.inputs / jid

    def result_path(self, job: Job) -> Path | None:
        return self.dir / job.result if job.result else None

    def remove_inputs(self, jid: str) -> None:
        shutil.rmtree(self.input_dir(jid), ignore_errors=True)


# ----------------------------------------------------------------------------- worker side

def _resolve(work: Callable | str) -> Callable:
    if callable(work):
        return work
    module, _, name = work.partition(":")
    import importlib

    return getattr(importlib.import_module(module), name)


def _init_worker(work: Callable | str) -> None:
    """Runs once in each worker process: Ctrl-C is the server's to handle; one BLAS thread; import
    the work early."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:  # the pool scales by processes: one BLAS thread each (as the API's own workers)
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:
        pass
    try:
        _resolve(work)
    except Exception:  # noqa: BLE001 - reported when the job runs
        pass


class _Progress:
    """The progress callback handed to the work: `progress(fraction)` or `progress(done, total)`.

    Writes at most every 0.2 s, only while the job is still this worker's to run; raises
    `JobCancelled` once it is not (cancelled, or taken over after a restart)."""

    def __init__(self, db: str, jid: str, owner: str):
        self.db, self.jid, self.owner = db, jid, owner
        self.last, self.value = 0.0, 0.0
        self.con: sqlite3.Connection | None = None

    def _write(self, value: float | None = None, pid: int | None = None) -> None:
        if self.con is None:
            self.con = _connect(Path(self.db))
        sets, args = ["updated = ?"], [time.time()]
        if value is not None:
            sets.append("progress = ?")
            args.append(value)
        if pid is not None:
            sets.append("worker_pid = ?")
            args.append(pid)
        cur = self.con.execute(f"UPDATE jobs SET {', '.join(sets)} WHERE id = ? AND owner = ? AND state = 'running'",
                               (*args, self.jid, self.owner))
        if cur.rowcount == 0:
            raise JobCancelled(self.jid)

    def __call__(self, done: float, total: float | None = None, *_args, **_kwargs) -> None:
        try:
            value = float(done) / float(total) if total else float(done)
        except (TypeError, ValueError, ZeroDivisionError):
            return
        if not math.isfinite(value):
            return
        value = min(max(value, self.value), 0.99)  # monotonic; 1.0 only once the result is stored
        now = time.monotonic()
        if now - self.last >= 0.2:
            self.last, self.value = now, value
            self._write(round(value, 4))

    def check(self) -> None:
        self._write()

    def close(self) -> None:
        if self.con is not None:
            self.con.close()


def _make_options(options: dict):
    try:
        from service.assembly.animate import AnimationOptions
    except ImportError:
        from types import SimpleNamespace

        return SimpleNamespace(**options)
    return AnimationOptions(**options)


def _field(result: Any, name: str, default=None):
    if isinstance(result, dict):
        return result.get(name, default)
    return getattr(result, name, default)


def _jsonable(value):
    try:
        json.dumps(value)
        return value
    except (TypeError, ValueError):
        if isinstance(value, dict):
            return {str(k): _jsonable(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [_jsonable(v) for v in value]
        return str(value)


def execute_job(work: Callable | str, task: dict) -> dict:
    """Run one job in a worker process; never raises for the job's own failures (they come back
    as {"error": ...}: exceptions such as BvhError do not survive pickling with their fields)."""
    progress = _Progress(task["db"], task["id"], task["owner"])
    try:
        progress._write(0.0, pid=os.getpid())
        inputs = Path(task["inputs"])
        vertices = np.load(inputs / "vertices.npy")
        clip = (inputs / "clip.bvh").read_bytes()
        fn = _resolve(work)
        result = fn(vertices, task["rig"], clip, _make_options(task["options"]), progress=progress)
        progress.check()
        data = _field(result, "data")
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise TypeError(f"the animation work returned {type(data).__name__} data, not bytes")
        data = bytes(data)
        tmp = Path(task["tmp"])
        tmp.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        meta = {"frames": _field(result, "frames"), "fps": _field(result, "fps"),
                "duration_s": _field(result, "duration_s"), "bytes": len(data),
                "sha256": hashlib.sha256(data).hexdigest(), "mapping": _jsonable(_field(result, "mapping"))}
        return {"tmp": str(tmp), "media_type": _field(result, "media_type") or FORMATS[task["options"]["format"]],
                "meta": _jsonable(meta)}
    except JobCancelled:
        return {"cancelled": True}
    except Exception as exc:  # noqa: BLE001 - reported as the job's error
        from service.motion.bvh import BvhError

        if isinstance(exc, BvhError):
            return {"error": {"kind": "bvh", "message": str(exc), "line": exc.line}}
        if isinstance(exc, ValueError):  # the work's verdict on its input (animate: MatchError, bad options)
            return {"error": {"kind": "refused", "type": type(exc).__name__, "message": str(exc)}}
        return {"error": {"kind": "exception", "type": type(exc).__name__, "message": str(exc),
                          "traceback": traceback.format_exc(limit=20)}}
    finally:
        progress.close()


# ----------------------------------------------------------------------------- the manager

_LIVE: set[str] = set()  # owner tokens of the managers running in this process
_HOST = socket.gethostname()
ORPHAN_MARGIN_S = 60.0  # beyond its timeout, a running job's owner must have killed it


def _owner_alive(owner: str | None) -> bool:
    """Whether the manager that claimed a job still runs (unknown hosts count as alive)."""
    if not owner:
        return False
    host, _, rest = owner.partition(":")
    pid_text, _, token = rest.partition(":")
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
    executor: ProcessPoolExecutor | None = None
    job: str | None = None
    future: Future | None = None
    started: float = 0.0
    processes: list = field(default_factory=list)
    outcome: str | None = None  # why this process was stopped on purpose: "cancelled" | "timeout"


def _exit_description(processes: list) -> str:
    codes = [p.exitcode for p in processes if getattr(p, "exitcode", None) is not None]
    if not codes:
        return "exited unexpectedly"
    code = codes[0]
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        hint = " (killed: out of memory?)" if -code == signal.SIGKILL else ""
        return f"was killed by {name}{hint}"
    return f"exited unexpectedly with status {code}"


class JobManager:
    """Runs animation jobs in worker processes; see the module docstring.

    `work(vertices, rig, bvh_bytes, options, progress=callback)` returns an object (or dict) with
    `data` (bytes), `media_type`, `frames`, `fps`, `duration_s`, `mapping`; it must be picklable
    by reference (a module-level function) or a "module:function" string. Defaults: data dir
    `$BODIES_DATA` or ./data, `workers` `$BODIES_ANIMATION_WORKERS` or one per core, `max_queued`
    `$BODIES_ANIMATION_QUEUE` or 64, `job_timeout_s` `$BODIES_ANIMATION_TIMEOUT` or 600.
    """

    def __init__(self, data_dir: str | Path | None = None, workers: int | None = None,
                 max_queued: int | None = None, work: Callable | str = DEFAULT_WORK,
                 job_timeout_s: float | None = None, poll_s: float = 0.25, mp_context: str | None = None):
        self.store = JobStore(data_dir if data_dir is not None else default_data_dir())
        self.workers = workers if workers is not None else _env_number(WORKERS_ENV, default_workers())
        self.max_queued = max_queued if max_queued is not None else _env_number(QUEUE_ENV, DEFAULT_MAX_QUEUED)
        self.job_timeout_s = (job_timeout_s if job_timeout_s is not None
                              else _env_number(TIMEOUT_ENV, DEFAULT_TIMEOUT_S, float))
        if self.workers < 1 or self.max_queued < 0 or self.job_timeout_s <= 0:
            raise ValueError("workers must be >= 1, max_queued >= 0 and the job timeout > 0")
        self.work = work
        self.poll_s = poll_s
        methods = multiprocessing.get_all_start_methods()
        self._context = multiprocessing.get_context(mp_context or ("forkserver" if "forkserver" in methods
                                                                   else "spawn"))
        self.owner = f"{_HOST}:{os.getpid()}:{uuid.uuid4().hex[:12]}"
        self._slots = [_Slot(i) for i in range(self.workers)]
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

    def start(self) -> "JobManager":
        """Recover unfinished jobs (if a store exists) and start dispatching; idempotent."""
        with self._start_lock:
            if self._started:
                return self
            if self._closing:
                raise ManagerClosed("the animation job manager is shut down")
            _LIVE.add(self.owner)
            try:  # before concurrent.futures' own exit hook, which would wait for running jobs
                threading._register_atexit(self.close)  # type: ignore[attr-defined]
            except (AttributeError, RuntimeError):
                import atexit

                atexit.register(self.close)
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
            self._stop_slot(slot)
        _LIVE.discard(self.owner)
        self._started = False

    def __enter__(self) -> "JobManager":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _sweep_partial_results(self) -> None:
        """Half-written results older than any job may run (left by workers killed mid-write)."""
        stale_before = time.time() - self.job_timeout_s - ORPHAN_MARGIN_S
        for part in (self.store.results / ".tmp").glob("*.part"):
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
        with self.store.read() as con:
            rows = con.execute("SELECT id, owner, started FROM jobs WHERE state = 'running'").fetchall()
        orphans = [(row["id"], row["owner"]) for row in rows
                   if not _owner_alive(row["owner"]) or (row["started"] or 0) < stale_before]
        if not orphans:
            return
        with self.store.transaction() as con:
            for jid, owner in orphans:
                cur = con.execute("UPDATE jobs SET state = 'queued', progress = 0, owner = NULL, worker_pid = NULL, "
                                  "updated = ? WHERE id = ? AND state = 'running' AND owner IS ?",
                                  (time.time(), jid, owner))
                if cur.rowcount:
                    log.info("job requeued", extra={"fields": {"event": "job_requeued", "job": jid,
                                                               "previous_owner": owner}})

    # -- requests

    def submit(self, body_id: str, rig: str, clip: bytes, options: dict,
               vertices: np.ndarray | Callable[[], np.ndarray], clip_info: dict | None = None) -> tuple[Job, bool]:
        """The job for this request and whether it was (re)queued now; an existing queued, running or
        done one is returned as it is. Raises QueueFull."""
        self.start()
        self.store.init()
        opts = canonical_options(**options)
        digest = hashlib.sha256(clip).hexdigest()
        jid = job_id(body_id, digest, opts, rig)
        existing = self.store.get(jid)
        if existing is not None and self._reusable(existing):
            return existing, False
        array = np.asarray(vertices() if callable(vertices) else vertices, dtype=np.float64)
        staged = self._stage_inputs(jid, clip, array)
        try:
            with self.store.transaction() as con:
                existing = self.store.get(jid, con)
                if existing is not None and self._reusable(existing):
                    return existing, False
                queued = self.store.count(QUEUED, con)
                if queued >= self.max_queued:
                    raise QueueFull(self.max_queued, self._retry_after(con, queued))
                target = self.store.input_dir(jid)
                if target.exists():
                    shutil.rmtree(target, ignore_errors=True)
                os.replace(staged, target)
                staged = None
                now = time.time()
                info = {"sha256": digest, "bytes": len(clip), **(clip_info or {})}
                con.execute("DELETE FROM jobs WHERE id = ?", (jid,))
                con.execute(
                    "INSERT INTO jobs (id, state, progress, body_id, rig, clip, options, created, updated, meta, "
                    "attempts) VALUES (?, 'queued', 0, ?, ?, ?, ?, ?, ?, '{}', 0)",
                    (jid, body_id, rig, json.dumps(info), json.dumps(opts), now, now))
                job = self.store.get(jid, con)
        finally:
            if staged is not None:
                shutil.rmtree(staged, ignore_errors=True)
        self._wake()
        return job, True

    def _reusable(self, job: Job) -> bool:
        if job.state in UNFINISHED:
            return True
        if job.state == DONE:
            path = self.store.result_path(job)
            return path is not None and path.is_file()
        return False

    def _stage_inputs(self, jid: str, clip: bytes, vertices: np.ndarray) -> Path:
        staged = self.store.inputs / f".{jid}.{uuid.uuid4().hex[:8]}"
        staged.mkdir(parents=True)
        (staged / "clip.bvh").write_bytes(clip)
        np.save(staged / "vertices.npy", vertices)
        return staged

    def _retry_after(self, con: sqlite3.Connection, queued: int) -> int:
        row = con.execute("SELECT AVG(finished - started) FROM (SELECT finished, started FROM jobs WHERE "
                          "state = 'done' AND started IS NOT NULL ORDER BY finished DESC LIMIT 20)").fetchone()
        per_job = row[0] if row and row[0] else 5.0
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
            if slot.future is not None and slot.future.done():
                self._finish(slot)
        if not self.store.exists():
            return
        running = [s for s in self._slots if s.job]
        if running:
            with self.store.read() as con:
                marks = ",".join("?" * len(running))
                rows = dict(con.execute(f"SELECT id, state FROM jobs WHERE id IN ({marks})",
                                        [s.job for s in running]).fetchall())
            now = time.monotonic()
            for slot in running:
                if rows.get(slot.job) != RUNNING or slot.job in kill:
                    self._kill_slot(slot, "cancelled")
                elif now - slot.started > self.job_timeout_s:
                    self._kill_slot(slot, "timeout")
        if time.monotonic() - self._last_orphan_check > 5.0:
            self._last_orphan_check = time.monotonic()
            self._recover()
        for slot in self._slots:
            if slot.job is None and not self._closing:
                if not self._dispatch(slot):
                    break

    def _claim(self) -> Job | None:
        with self.store.read() as con:  # the common case, nothing queued, takes no write lock
            if con.execute("SELECT 1 FROM jobs WHERE state = 'queued' LIMIT 1").fetchone() is None:
                return None
        with self.store.transaction() as con:
            row = con.execute("SELECT id FROM jobs WHERE state = 'queued' ORDER BY created, id LIMIT 1").fetchone()
            if row is None:
                return None
            now = time.time()
            con.execute("UPDATE jobs SET state = 'running', owner = ?, started = ?, updated = ?, progress = 0, "
                        "attempts = attempts + 1, worker_pid = NULL WHERE id = ?", (self.owner, now, now, row["id"]))
            return self.store.get(row["id"], con)

    def _dispatch(self, slot: _Slot) -> bool:
        job = self._claim()
        if job is None:
            return False
        inputs = self.store.input_dir(job.id)
        if not (inputs / "clip.bvh").is_file() or not (inputs / "vertices.npy").is_file():
            self._fail(job.id, problem("input-lost", 500, "the stored input of this job is missing", job.id))
            return True
        if slot.executor is None:
            slot.executor = ProcessPoolExecutor(max_workers=1, mp_context=self._context, initializer=_init_worker,
                                                initargs=(self.work,))
        tmp = self.store.results / ".tmp" / f"{job.id}.{job.attempts}.{uuid.uuid4().hex[:8]}.part"
        task = {"id": job.id, "owner": self.owner, "db": str(self.store.db), "inputs": str(inputs),
                "rig": job.rig, "options": job.options, "tmp": str(tmp)}
        try:
            future = slot.executor.submit(execute_job, self.work, task)
        except (BrokenProcessPool, RuntimeError) as exc:  # a fresh executor refusing work: give up on this job
            self._stop_slot(slot)
            self._fail(job.id, problem("animation-error", 500, f"no worker process could be started: {exc}", job.id))
            return True
        slot.job, slot.future, slot.started, slot.outcome = job.id, future, time.monotonic(), None
        slot.processes = list(getattr(slot.executor, "_processes", {}).values())
        future.add_done_callback(lambda _f: self._wake())
        log.info("job started", extra={"fields": {"event": "job_started", "job": job.id, "slot": slot.index,
                                                  "attempt": job.attempts}})
        return True

    def _finish(self, slot: _Slot) -> None:
        jid = slot.job
        try:
            self._settle(slot)
        finally:
            job = self.store.get(jid)
            if job is None or job.state in FINISHED:
                self.store.remove_inputs(jid)

    def _settle(self, slot: _Slot) -> None:
        jid, future, outcome = slot.job, slot.future, slot.outcome
        processes = slot.processes
        slot.job = slot.future = None
        slot.processes, slot.outcome = [], None
        try:
            result = future.result()
        except BrokenProcessPool:
            self._stop_slot(slot)  # this slot only: a fresh executor next time
            for part in (self.store.results / ".tmp").glob(f"{jid}.*.part"):  # a killed worker's half-written result
                part.unlink(missing_ok=True)
            if outcome == "timeout":
                self._fail(jid, problem("job-timed-out", 504, f"the animation took longer than "
                                        f"{self.job_timeout_s:g} s and was stopped", jid))
            elif outcome != "cancelled":
                how = _exit_description(processes)
                self._fail(jid, problem("worker-crashed", 500, f"the worker process running this job {how}; "
                                        "other jobs were not affected", jid))
                log.error("worker crashed", extra={"fields": {"event": "worker_crashed", "job": jid, "how": how}})
            return
        except Exception as exc:  # noqa: BLE001 - e.g. the task could not be pickled
            self._fail(jid, problem("animation-error", 500, f"{type(exc).__name__}: {exc}", jid))
            return
        if result.get("cancelled"):
            return
        error = result.get("error")
        if error:
            if error["kind"] == "bvh":
                entry = {"field": "file", "reason": error["message"]}
                if error.get("line") is not None:
                    entry["line"] = error["line"]
                self._fail(jid, problem("invalid-bvh", 422, error["message"], jid, [entry]))
            elif error["kind"] == "refused":
                self._fail(jid, problem("animation-refused", 422, error["message"], jid,
                                        [{"field": "clip", "reason": f"{error['type']}: {error['message']}"}]))
            else:
                self._fail(jid, problem("animation-error", 500, f"{error['type']}: {error['message']}", jid))
                log.error("animation failed", extra={"fields": {"event": "animation_failed", "job": jid,
                                                                "traceback": error.get("traceback")}})
            return
        self._complete(jid, result)

    def _complete(self, jid: str, result: dict) -> None:
        tmp = Path(result["tmp"])
        with self.store.transaction() as con:
            job = self.store.get(jid, con)
            if job is None or job.state != RUNNING or job.owner != self.owner:
                tmp.unlink(missing_ok=True)  # cancelled meanwhile: the result is discarded
                return
            relative = Path("results") / f"{jid}.{job.format}"
            os.replace(tmp, self.store.dir / relative)
            now = time.time()
            self.store.update(con, jid, state=DONE, progress=1.0, result=relative.as_posix(),
                              media_type=result["media_type"], meta=result["meta"], finished=now, updated=now,
                              error=None)
        log.info("job done", extra={"fields": {"event": "job_done", "job": jid}})

    def _fail(self, jid: str, error: dict) -> None:
        with self.store.transaction() as con:
            job = self.store.get(jid, con)
            if job is None or job.state != RUNNING or job.owner != self.owner:
                return
            now = time.time()
            self.store.update(con, jid, state=FAILED, error=error, finished=now, updated=now)
        self.store.remove_inputs(jid)

    def _kill_slot(self, slot: _Slot, outcome: str) -> None:
        """Stop the slot's worker process; `_finish` then sees a broken pool and knows why."""
        if slot.outcome is not None:
            return
        slot.outcome = outcome
        for p in slot.processes or list(getattr(slot.executor, "_processes", {}).values()):
            try:
                p.kill()
            except (OSError, AttributeError):
                pass

    def _stop_slot(self, slot: _Slot) -> None:
        executor, slot.executor = slot.executor, None
        if executor is None:
            return
        processes = list((getattr(executor, "_processes", None) or {}).values()) or slot.processes
        manager_thread = getattr(executor, "_executor_manager_thread", None)
        executor.shutdown(wait=False, cancel_futures=True)
        for p in processes:
            try:
                if p.is_alive():
                    p.kill()
                p.join(5)
            except (OSError, AttributeError, ValueError, AssertionError):
                pass
        if manager_thread is not None and manager_thread is not threading.current_thread():
            # let it finish closing its pipes: at interpreter exit, concurrent.futures would otherwise
            # write to a wakeup pipe that this thread is closing at the same moment
            manager_thread.join(5)


__all__ = ["Job", "JobManager", "JobStore", "QueueFull", "JobNotFound", "JobFinished", "JobCancelled", "ManagerClosed",
           "canonical_options", "job_id", "is_job_id", "default_data_dir", "execute_job", "FORMATS", "STATES",
           "JOB_PROBLEMS", "problem"]
