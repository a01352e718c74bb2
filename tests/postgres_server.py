"""A throwaway PostgreSQL server for tests: Debian's `postgresql` package (initdb and pg_ctl in a
temporary folder, a private port, trust auth), run as the `postgres` user when the tests run as root."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from live_server import free_port

PG_ROOT = Path("/usr/lib/postgresql")
PG_BIN = next(iter(sorted(PG_ROOT.glob("*/bin"), reverse=True)), None) if PG_ROOT.is_dir() else None


def _as_postgres(cmd: list[str]) -> list[str]:
    return ["runuser", "-u", "postgres", "--", *cmd] if os.geteuid() == 0 else cmd


@contextmanager
def postgres() -> Iterator[str]:
    """A running server's URL (database `postgres`, user `bodies`); skips the test without the package."""
    if PG_BIN is None or not (PG_BIN / "initdb").exists():
        pytest.skip("PostgreSQL is not installed (make test installs Debian's postgresql)")
    pytest.importorskip("psycopg")
    base = Path(tempfile.mkdtemp(prefix="bodies-pg-"))  # not under pytest's root-only folder: postgres reads it
    data, port = base / "cluster", free_port()
    if os.geteuid() == 0:
        shutil.chown(base, "postgres")
    subprocess.run(_as_postgres([str(PG_BIN / "initdb"), "-D", str(data), "-U", "bodies", "--auth=trust", "-E",
                                 "UTF8"]), check=True, capture_output=True)
    subprocess.run(_as_postgres([str(PG_BIN / "pg_ctl"), "-D", str(data), "-w", "-l", str(base / "pg.log"), "-o",
                                 f"-p {port} -k {base} -h 127.0.0.1", "start"]), check=True, capture_output=True)
    try:
        yield f"postgresql://bodies@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run(_as_postgres([str(PG_BIN / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop"]),
                       capture_output=True)
        shutil.rmtree(base, ignore_errors=True)
