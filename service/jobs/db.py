"""The job store's database behind one small interface: SQLite (the embedded default, one file
in the data folder) or PostgreSQL through psycopg (job state shared by replicas on several hosts).

The store writes its SQL once, in SQLite's dialect (`?` parameters, `IS ?` for a comparison that
matches NULL); `PostgresDatabase` translates it (`%s`, `IS NOT DISTINCT FROM %s`). Both give rows
readable by column name and by position. A write transaction is exclusive in both: SQLite's
`BEGIN IMMEDIATE`, PostgreSQL's lock on the jobs table (the store's transactions are short: a
claim, an insert, a state change), so the store's read-check-write steps need no retry logic.
`open_database(url, data_dir)` picks one: `sqlite` (or empty) or a `postgresql://` URL; workers
get the same URL and open their own connection.
"""

from __future__ import annotations

import re
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

SQLITE = "sqlite"
_PARAM = re.compile(r"\bIS \?|\?")


class Database:
    """What the store needs of a database: connections, exclusive transactions, its schema."""

    url: str

    def connect(self) -> Any:
        raise NotImplementedError

    def exists(self) -> bool:
        raise NotImplementedError

    def begin_exclusive(self, con: Any) -> None:
        raise NotImplementedError

    def create(self, schema: str, columns: tuple[tuple[str, str], ...], after: tuple[str, ...]) -> None:
        """The schema (idempotent), the `columns` an older store lacks, then the `after` statements."""
        raise NotImplementedError

    @contextmanager
    def read(self) -> Iterator[Any]:
        con = self.connect()
        try:
            yield con
        finally:
            con.close()

    @contextmanager
    def transaction(self) -> Iterator[Any]:
        con = self.connect()
        try:
            self.begin_exclusive(con)
            try:
                yield con
            except BaseException:
                con.execute("ROLLBACK")
                raise
            con.execute("COMMIT")
        finally:
            con.close()


class SqliteDatabase(Database):
    """`<data dir>/jobs.sqlite3`, WAL mode: shared by the API processes of one host."""

    def __init__(self, path: Path):
        self.path, self.url = path, str(path.resolve())

    def connect(self) -> sqlite3.Connection:
        """An autocommit connection (transactions are explicit) that waits up to 30 s for the lock."""
        con = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
        con.row_factory = sqlite3.Row
        con.execute("PRAGMA synchronous=NORMAL")
        return con

    def exists(self) -> bool:
        return self.path.is_file()

    def begin_exclusive(self, con: sqlite3.Connection) -> None:
        con.execute("BEGIN IMMEDIATE")

    def create(self, schema: str, columns: tuple[tuple[str, str], ...], after: tuple[str, ...]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        con = self.connect()
        try:
            con.execute("PRAGMA journal_mode=WAL")
            con.executescript(schema)
            have = {row[1] for row in con.execute("PRAGMA table_info(jobs)")}
            for name, kind in columns:
                if name not in have:
                    con.execute(f"ALTER TABLE jobs ADD COLUMN {name} {kind}")
            for statement in after:
                con.execute(statement)
        finally:
            con.close()


class _Row(tuple):
    """A row readable by position and by column name (as sqlite3.Row is)."""

    names: dict[str, int]

    def __getitem__(self, key):  # type: ignore[override]
        return tuple.__getitem__(self, self.names[key] if isinstance(key, str) else key)


def _row_factory(cursor):
    names = {column.name: i for i, column in enumerate(cursor.description or ())}

    def make(values):
        row = _Row(values)
        row.names = names
        return row

    return make


class _PgConnection:
    """A psycopg connection taking the store's SQLite-dialect statements."""

    def __init__(self, con):
        self._con = con

    def execute(self, sql: str, params: tuple | list = ()):
        return self._con.execute(_translate(sql), tuple(params))

    def executemany(self, sql: str, rows: list) -> None:
        with self._con.cursor() as cur:
            cur.executemany(_translate(sql), rows)

    def close(self) -> None:
        self._con.close()


def _translate(sql: str) -> str:
    return _PARAM.sub(lambda m: "IS NOT DISTINCT FROM %s" if m.group(0) != "?" else "%s", sql.replace("%", "%%"))


class PostgresDatabase(Database):
    """A PostgreSQL database (psycopg 3, autocommit connections, explicit transactions)."""

    def __init__(self, url: str):
        self.url = url

    def connect(self) -> _PgConnection:
        import psycopg  # the `postgres` extra: only deployments that name a PostgreSQL URL need it

        # UTF-8 on the wire whatever the database's encoding: in a SQL_ASCII database (one created
        # without a locale) psycopg would otherwise return text as bytes, and the job claim's
        # `WHERE id = <bytes>` fails (`text = bytea`).
        return _PgConnection(psycopg.connect(self.url, autocommit=True, row_factory=_row_factory,
                                             client_encoding="utf-8"))

    def exists(self) -> bool:
        return True  # the table is created on first use; other replicas' jobs are visible at once

    def begin_exclusive(self, con: _PgConnection) -> None:
        con.execute("BEGIN")
        con.execute("LOCK TABLE jobs IN SHARE ROW EXCLUSIVE MODE")

    def create(self, schema: str, columns: tuple[tuple[str, str], ...], after: tuple[str, ...]) -> None:
        con = self.connect()
        try:
            con.execute("SELECT pg_advisory_lock(4242)")  # replicas starting together create it once
            try:
                for statement in [*filter(str.strip, schema.split(";")),
                                  *(f"ALTER TABLE jobs ADD COLUMN IF NOT EXISTS {n} {k}" for n, k in columns), *after]:
                    con.execute(statement.replace(" REAL", " DOUBLE PRECISION"))  # PostgreSQL's REAL is 4 bytes
            finally:
                con.execute("SELECT pg_advisory_unlock(4242)")
        finally:
            con.close()


def open_database(url: str | None, data_dir: Path) -> Database:
    """`sqlite` (or nothing): `<data_dir>/jobs.sqlite3`; `postgresql://...`: that database."""
    if not url or url == SQLITE:
        return SqliteDatabase(Path(data_dir) / "jobs.sqlite3")
    if url.startswith(("postgresql://", "postgres://")):
        return PostgresDatabase(url)
    if url.startswith("/"):
        return SqliteDatabase(Path(url))  # a worker's copy of an SQLite store's path
    raise ValueError(f"job store must be 'sqlite' or a postgresql:// URL, got {url!r}")


__all__ = ["Database", "SqliteDatabase", "PostgresDatabase", "open_database", "SQLITE"]
