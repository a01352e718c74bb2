"""Request-rate limits shared by every API process and replica: one row per client in a database
they all reach, updated by one atomic statement per request.

The algorithm is GCRA (the token bucket written as one number): a client's row holds its
*theoretical arrival time* `tat`; a request at `now` is allowed when `max(tat, now) - now <= tau`
(`tau = (burst - 1) / rate`), and then `tat = max(tat, now) + 1 / rate`; a refused request leaves
it and waits `max(tat, now) - now - tau`. One `INSERT ... ON CONFLICT DO UPDATE ... RETURNING`
decides and records at once (the row is locked for the statement in both databases), so
concurrent processes never both take the last token. A row with `tat < now` is a full bucket,
the same as no row: those are deleted now and then.

Where: PostgreSQL, the job store's database (the table `rate_buckets` beside `jobs`, UNLOGGED and
committed without waiting for the WAL: an fsync per request cost 7.6 ms here); with SQLite,
`<data>/rates.sqlite3`, a file of its own next to the job store, so a request's write never waits
behind a job-store transaction, written without fsync (`synchronous=OFF`) and waiting at most
`BUSY_MS` for the lock. Limits are ephemeral: losing them in a crash only refills every bucket. Time is the wall clock (`time.time`), the
one clock processes and hosts share.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any, Callable

from service.jobs.db import SQLITE, Database, SqliteDatabase, open_database

RATES_FILE = "rates.sqlite3"
BUSY_MS = 200  # the longest a request waits for another process's write (then: the caller's error path)
PRUNE_S = 60.0
EPSILON = 1e-6  # float slack: `burst` requests at the same instant all pass

SCHEMA = "CREATE {}TABLE IF NOT EXISTS rate_buckets (client TEXT PRIMARY KEY, tat REAL NOT NULL, granted INTEGER NOT NULL)"
# ? parameters: now, now + interval (a new client), then (tat', now, tau, tat' + interval) twice,
# with tat' = max(tat, now) written as a CASE (both dialects)
_LATER = "CASE WHEN rate_buckets.tat > ? THEN rate_buckets.tat ELSE ? END"
TAKE = (f"INSERT INTO rate_buckets (client, tat, granted) VALUES (?, ?, 1) ON CONFLICT (client) DO UPDATE SET "
        f"granted = CASE WHEN {_LATER} - ? <= ? THEN 1 ELSE 0 END, "
        f"tat = CASE WHEN {_LATER} - ? <= ? THEN {_LATER} + ? ELSE rate_buckets.tat END "
        "RETURNING granted, tat")
PRUNE = "DELETE FROM rate_buckets WHERE tat < ?"


def rate_database(url: str | None, data_dir: Path) -> Database:
    """Where the limits are counted: the job store's PostgreSQL, or `<data_dir>/rates.sqlite3`."""
    if not url or url == SQLITE:
        return SqliteDatabase(Path(data_dir) / RATES_FILE)
    return open_database(url, data_dir)


class SharedRate:
    """`take(client)`: 0 when the client's request may go, else the seconds until one could.

    One connection per process, opened on first use and used under a lock (each statement is
    short); a broken connection is dropped and reopened by the next call, which raises the
    database's error to the caller meanwhile."""

    def __init__(self, database: Database, rate: float, burst: float, clock: Callable[[], float] = time.time):
        if rate <= 0 or burst < 1:
            raise ValueError(f"rate must be > 0 and burst >= 1, got {rate}, {burst}")
        self.database, self.rate, self.burst, self.clock = database, rate, burst, clock
        self.interval, self.tau = 1.0 / rate, (burst - 1.0) / rate
        self._con: Any = None
        self._lock = threading.Lock()
        self._pruned = 0.0

    def _connection(self) -> Any:
        if self._con is None:
            sqlite = isinstance(self.database, SqliteDatabase)
            self.database.create(SCHEMA.format("" if sqlite else "UNLOGGED "), (), ())
            con = self.database.connect()
            if sqlite:
                con.execute("PRAGMA synchronous=OFF")
                con.execute(f"PRAGMA busy_timeout={BUSY_MS}")
            else:
                con.execute("SET synchronous_commit = off")
            self._con = con
        return self._con

    def take(self, client: str) -> float:
        now = self.clock()
        with self._lock:
            try:
                con = self._connection()
                later = (now, now)
                granted, tat = con.execute(TAKE, (client, now + self.interval, *later, now, self.tau + EPSILON,
                                                  *later, now, self.tau + EPSILON, *later, self.interval)).fetchone()
                if now - self._pruned > PRUNE_S:
                    con.execute(PRUNE, (now,))
                    self._pruned = now
            except Exception:
                self.close()
                raise
        return 0.0 if granted else max(tat - now - self.tau, 0.0)

    def close(self) -> None:
        if self._con is not None:
            con, self._con = self._con, None
            con.close()


__all__ = ["SharedRate", "rate_database", "RATES_FILE"]
