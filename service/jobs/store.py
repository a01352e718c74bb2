"""The job store: one table (SQLite in `<data dir>/jobs.sqlite3` by default, or PostgreSQL: `db`)
and the files next to it.

Data directory::

    jobs.sqlite3            the SQLite job store (shared by every API process on the host)
    inputs/<job id>/        what a queued or running job needs: clip.bvh, vertices.npy
                            (removed when the job finishes, so a restart can re-run it)
    results/<content>.<fmt> finished results (glb or npz), named by their content key, kept across
                            restarts until the retention sweep (`retention`) removes them
    results/.tmp/           results being written (moved into place atomically when done)
    uploads/                uploaded clips spooled to disk while they arrive (removed once queued)

States: `queued` -> `running` -> `done` | `failed`; `queued`/`running` -> `cancelled`.

Job ids are random (a client cannot compute another's id); each job belongs to its `client` (the
API key's principal, None without keys). The *content key* is a hash of (body id, SHA-256 of the
clip bytes, the options as canonical JSON, rig): a client's identical request joins its job in
flight, and a finished result is shared by content with every client (one file per content key). A failed job keeps its error as a plain record (`JobError`): what went wrong in the
domain's terms; the API decides how to answer it.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict

import numpy as np

from service.jobs.db import Database, open_database

FORMATS = {"glb": "model/gltf-binary", "npz": "application/x-npz"}
CONTACT_MODES = ("auto", "off")  # per-frame ground contact with leg IK, or one lift per clip
ID_CHARS = 32

QUEUED, RUNNING, DONE, FAILED, CANCELLED = "queued", "running", "done", "failed", "cancelled"
STATES = (QUEUED, RUNNING, DONE, FAILED, CANCELLED)
UNFINISHED = (QUEUED, RUNNING)
FINISHED = (DONE, FAILED, CANCELLED)

# the kinds of JobError.kind (problem slugs of the API's registry)
INVALID_BVH, REFUSED, ANIMATION_ERROR = "invalid-bvh", "animation-refused", "animation-error"
WORKER_CRASHED, TIMED_OUT, INPUT_LOST = "worker-crashed", "job-timed-out", "input-lost"
ERROR_KINDS = (INVALID_BVH, REFUSED, ANIMATION_ERROR, WORKER_CRASHED, TIMED_OUT, INPUT_LOST)
RIG_REFUSED = "rig-refused"  # the one kind of its own of a rig job: a mesh the auto-rigger cannot rig

# Job kinds, kept in the job's `clip` record (`kind`; absent: an animation, as every job before them):
# an auto-rig job (`clip.bvh` holds the faces, its result is the rig as NPZ) and an animation of a rig.
ANIMATION, RIG, RIGGED_ANIMATION = "animation", "rig", "rigged-animation"
JOB_KINDS = (ANIMATION, RIG, RIGGED_ANIMATION)


class JobError(TypedDict):
    """Why a job failed: `kind` (one of ERROR_KINDS), `detail` and per-field `errors`."""

    kind: str
    detail: str
    errors: list[dict[str, Any]]


def job_error(kind: str, detail: str, errors: list[dict[str, Any]] | None = None) -> JobError:
    return {"kind": kind, "detail": detail, "errors": errors or []}


def canonical_options(fps: float = 30.0, start: float | None = None, end: float | None = None,
                      in_place: bool = False, format: str = "glb", contact: str = "auto") -> dict:
    """The options as they enter the job id: floats rounded to 1e-4, fixed keys (`contact` only when
    it is not the default, so the ids of jobs made before it existed stay valid)."""
    def num(v: float | None) -> float | None:
        return None if v is None else float(round(float(v), 4))

    if format not in FORMATS:
        raise ValueError(f"format must be one of {sorted(FORMATS)}, got {format!r}")
    if contact not in CONTACT_MODES:
        raise ValueError(f"contact must be one of {list(CONTACT_MODES)}, got {contact!r}")
    out = {"end": num(end), "format": format, "fps": num(fps), "in_place": bool(in_place), "start": num(start)}
    return out if contact == "auto" else {**out, "contact": contact}


def _canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def content_key(body_id: str, clip_sha256: str, options: dict, rig: str) -> str:
    """The hash of what a job computes (its result's name): equal requests, equal keys."""
    payload = _canonical_json({"b": body_id, "c": clip_sha256, "o": canonical_options(**options), "r": rig})
    return hashlib.sha256(payload.encode()).hexdigest()[:ID_CHARS]


def new_job_id() -> str:
    return secrets.token_hex(ID_CHARS // 2)


def is_job_id(value: str) -> bool:
    return isinstance(value, str) and len(value) == ID_CHARS and all(c in "0123456789abcdef" for c in value)


@dataclass
class Job:
    id: str
    state: str
    progress: float
    body_id: str
    rig: str
    clip: dict  # {"source": "library"|"upload", "id"?, "filename"?, "sha256", "bytes"}
    options: dict  # canonical_options
    created: float
    updated: float
    error: JobError | None = None
    result: str | None = None  # path relative to the data dir
    media_type: str | None = None
    meta: dict = field(default_factory=dict)  # frames, fps, duration_s, bytes, sha256, mapping
    started: float | None = None
    finished: float | None = None
    attempts: int = 0
    owner: str | None = None  # the manager running it
    client: str | None = None  # the principal that asked for it
    content: str | None = None  # content_key
    expired: float | None = None  # when retention removed its result

    @property
    def format(self) -> str:
        return self.options["format"]

    @property
    def kind(self) -> str:
        return (self.clip or {}).get("kind", ANIMATION)


_COLUMNS = ("id", "state", "progress", "body_id", "rig", "clip", "options", "created", "updated", "error",
            "result", "media_type", "meta", "started", "finished", "attempts", "owner",
            "client", "content", "expired")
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
    worker_pid INTEGER,
    client TEXT,
    content TEXT,
    expired REAL
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (state, created);
"""
# columns added after the first release: (name, type), added to older stores at `init`; then the
# statements that need them (an older store's ids were content keys)
ADDED_COLUMNS = (("client", "TEXT"), ("content", "TEXT"), ("expired", "REAL"))
AFTER_COLUMNS = ("CREATE INDEX IF NOT EXISTS jobs_by_content ON jobs (content, state)",
                 "CREATE INDEX IF NOT EXISTS jobs_by_client ON jobs (client, state)",
                 "UPDATE jobs SET content = id WHERE content IS NULL")


def _error_record(stored: dict | None) -> JobError | None:
    """The stored error as a JobError; stores written before the record existed hold the
    problem document itself, whose `type` ends with the kind."""
    if stored is None or "kind" in stored:
        return stored  # type: ignore[return-value]
    return job_error(str(stored.get("type", "")).rsplit("/", 1)[-1], stored.get("detail", ""),
                     stored.get("errors"))


def _row_to_job(row) -> Job:
    values = {}
    for key in _COLUMNS:
        v = row[key]
        if key in _JSON_COLUMNS:
            v = json.loads(v) if v else ({} if key == "meta" else None)
        values[key] = v
    values["error"] = _error_record(values["error"])
    return Job(**values)


class JobStore:
    """The jobs table (`db`: SQLite in the data dir, or PostgreSQL) and the files in the data dir. Nothing is created
    on disk until the first job (`init`), so a server that never animates leaves no data dir."""

    def __init__(self, data_dir: str | Path, database: str | None = None):
        self.dir = Path(data_dir)
        self.db: Database = open_database(database, self.dir)
        self.results = self.dir / "results"
        self.partial = self.results / ".tmp"
        self.inputs = self.dir / "inputs"
        self.uploads = self.dir / "uploads"
        self._ready = False
        self._lock = threading.Lock()

    def exists(self) -> bool:
        return self._ready or self.db.exists()

    def init(self) -> None:
        with self._lock:
            if self._ready:
                return
            for d in (self.dir, self.results, self.partial, self.inputs, self.uploads):
                d.mkdir(parents=True, exist_ok=True)
            self.db.create(SCHEMA, ADDED_COLUMNS, AFTER_COLUMNS)
            self._ready = True

    def read(self):
        """A connection for reads (a context manager)."""
        self.init()
        return self.db.read()

    def transaction(self):
        """A write transaction, exclusive across processes (a context manager yielding the connection)."""
        self.init()
        return self.db.transaction()

    def get(self, jid: str, con=None) -> Job | None:
        if con is None:
            if not self.exists():
                return None
            with self.read() as c:
                return self.get(jid, c)
        row = con.execute(f"SELECT {', '.join(_COLUMNS)} FROM jobs WHERE id = ?", (jid,)).fetchone()
        return _row_to_job(row) if row else None

    def states(self, jids: list[str]) -> dict[str, str]:
        """The state of each of these jobs (those that exist)."""
        with self.read() as con:
            marks = ",".join("?" * len(jids))
            return dict(con.execute(f"SELECT id, state FROM jobs WHERE id IN ({marks})", jids).fetchall())

    def update(self, con, jid: str, **values: Any) -> None:
        values.setdefault("updated", time.time())
        sets = ", ".join(f"{k} = ?" for k in values)
        args = [json.dumps(v) if k in _JSON_COLUMNS and v is not None else v for k, v in values.items()]
        con.execute(f"UPDATE jobs SET {sets} WHERE id = ?", (*args, jid))

    def count(self, state: str, con) -> int:
        return con.execute("SELECT COUNT(*) FROM jobs WHERE state = ?", (state,)).fetchone()[0]

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(STATES, 0)
        if self.exists():
            with self.read() as con:
                out.update(dict(con.execute("SELECT state, COUNT(*) FROM jobs GROUP BY state").fetchall()))
        return out

    def running(self) -> list[tuple[str, str | None, float | None]]:
        """(id, owner, started) of every running job."""
        with self.read() as con:
            rows = con.execute("SELECT id, owner, started FROM jobs WHERE state = 'running'").fetchall()
        return [(row["id"], row["owner"], row["started"]) for row in rows]

    def requeue(self, jobs: list[tuple[str, str | None]]) -> list[tuple[str, str | None]]:
        """Put these running (id, owner) jobs back in the queue unless they changed meanwhile;
        those requeued."""
        if not jobs:
            return []
        done = []
        with self.transaction() as con:
            for jid, owner in jobs:
                cur = con.execute("UPDATE jobs SET state = 'queued', progress = 0, owner = NULL, worker_pid = NULL, "
                                  "updated = ? WHERE id = ? AND state = 'running' AND owner IS ?",
                                  (time.time(), jid, owner))
                if cur.rowcount:
                    done.append((jid, owner))
        return done

    def claim(self, owner: str) -> Job | None:
        """Mark the oldest queued job `running` for `owner`; None when nothing is queued."""
        with self.read() as con:  # the common case, nothing queued, takes no write lock
            if con.execute("SELECT 1 FROM jobs WHERE state = 'queued' LIMIT 1").fetchone() is None:
                return None
        with self.transaction() as con:
            row = con.execute("SELECT id FROM jobs WHERE state = 'queued' ORDER BY created, id LIMIT 1").fetchone()
            if row is None:
                return None
            now = time.time()
            con.execute("UPDATE jobs SET state = 'running', owner = ?, started = ?, updated = ?, progress = 0, "
                        "attempts = attempts + 1, worker_pid = NULL WHERE id = ?", (owner, now, now, row["id"]))
            return self.get(row["id"], con)

    def insert(self, con, jid: str, body_id: str, rig: str, clip: dict, options: dict,
               client: str | None, content: str, done: Job | None = None) -> Job:
        """A fresh job: queued, or done at once with the result of `done` (same content)."""
        now = time.time()
        con.execute("INSERT INTO jobs (id, state, progress, body_id, rig, clip, options, created, updated, meta, "
                    "attempts, client, content) VALUES (?, 'queued', 0, ?, ?, ?, ?, ?, ?, '{}', 0, ?, ?)",
                    (jid, body_id, rig, json.dumps(clip), json.dumps(options), now, now, client, content))
        if done is not None:
            self.update(con, jid, state=DONE, progress=1.0, result=done.result, media_type=done.media_type,
                        meta=done.meta, started=now, finished=now)
        job = self.get(jid, con)
        if job is None:
            raise RuntimeError(f"job {jid} vanished right after its insert")
        return job

    def find(self, con, content: str, client: str | None) -> tuple[Job | None, Job | None]:
        """(this client's job of this content that a request joins, any client's done one with its file)."""
        rows = con.execute(f"SELECT {', '.join(_COLUMNS)} FROM jobs WHERE content = ? AND state IN "
                           "('queued', 'running', 'done') AND expired IS NULL ORDER BY created DESC LIMIT 50",
                           (content,)).fetchall()
        jobs = [_row_to_job(row) for row in rows]
        mine = next((j for j in jobs if j.client == client and self.reusable(j)), None)
        return mine, next((j for j in jobs if j.state == DONE and self.reusable(j)), None)

    def unfinished_of(self, con, client: str | None) -> list[float]:
        """Creation times of this client's queued and running jobs, oldest first."""
        rows = con.execute("SELECT created FROM jobs WHERE client IS ? AND state IN ('queued', 'running') "
                           "ORDER BY created", (client,)).fetchall()
        return [row[0] for row in rows]

    def unfinished_before(self, con, created: float) -> int:
        return con.execute("SELECT COUNT(*) FROM jobs WHERE state IN ('queued', 'running') AND created < ?",
                           (created,)).fetchone()[0]

    def recent_finishes(self, con, since: float) -> list[tuple[float, float]]:
        """(started, finished) of the last 21 jobs run to an end since `since`, oldest first."""
        rows = con.execute("SELECT started, finished FROM jobs WHERE state IN ('done', 'failed') AND started IS NOT "
                           "NULL AND finished > ? AND finished > started ORDER BY finished DESC LIMIT 21",
                           (since,)).fetchall()
        return [(row[0], row[1]) for row in reversed(rows)]

    def unfinished_ids(self) -> set[str]:
        with self.read() as con:
            return {row[0] for row in con.execute("SELECT id FROM jobs WHERE state IN ('queued', 'running')")}

    def mark_expired(self, results: list[str], now: float) -> None:
        """The done jobs whose result file (relative path) retention removed."""
        if results:
            with self.transaction() as con:
                con.executemany("UPDATE jobs SET expired = ? WHERE result = ? AND state = 'done'",
                                [(now, r) for r in results])

    def reusable(self, job: Job) -> bool:
        """Whether a request for this job joins it: unfinished, or done with its result still there."""
        if job.state in UNFINISHED:
            return True
        if job.expired is not None:
            return False
        if job.state == DONE:
            path = self.result_path(job)
            return path is not None and path.is_file()
        return False

    def input_dir(self, jid: str) -> Path:
        return self.inputs / jid

    def stage_inputs(self, jid: str, clip: bytes | Path, vertices: np.ndarray,
                     extra: dict[str, bytes] | None = None) -> Path:
        """The job's inputs written to a private folder, for `place_inputs` once the job is queued
        (a clip given as a file, an upload spooled to disk, is copied without reading it whole);
        `extra` files (name -> bytes) beside them for the kinds of job that need more."""
        staged = self.inputs / f".{jid}.{uuid.uuid4().hex[:8]}"
        staged.mkdir(parents=True)
        if isinstance(clip, Path):
            shutil.copyfile(clip, staged / "clip.bvh")
        else:
            (staged / "clip.bvh").write_bytes(clip)
        np.save(staged / "vertices.npy", vertices)
        for name, data in (extra or {}).items():
            (staged / name).write_bytes(data)
        return staged

    def place_inputs(self, staged: Path, jid: str) -> None:
        target = self.input_dir(jid)
        if target.exists():
            shutil.rmtree(target, ignore_errors=True)
        os.replace(staged, target)

    def result_path(self, job: Job) -> Path | None:
        return self.dir / job.result if job.result else None

    def remove_inputs(self, jid: str) -> None:
        shutil.rmtree(self.input_dir(jid), ignore_errors=True)


__all__ = ["Job", "JobError", "JobStore", "job_error", "canonical_options", "content_key", "new_job_id", "is_job_id",
           "FORMATS", "STATES", "QUEUED", "RUNNING", "DONE", "FAILED", "CANCELLED", "UNFINISHED", "FINISHED",
           "ERROR_KINDS", "RIG_REFUSED", "ANIMATION", "RIG", "RIGGED_ANIMATION", "JOB_KINDS", "INVALID_BVH", "REFUSED", "ANIMATION_ERROR", "WORKER_CRASHED", "TIMED_OUT",
           "INPUT_LOST"]
