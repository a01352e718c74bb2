"""Retention: animation results and uploads expire, and the data folder stays under its budget.

`sweep(store, retention)` removes result files last used more than `ttl_s` ago (a result shared
by a new job is touched, so it counts from its last use), then the oldest remaining ones while
they take more than `max_bytes`; the done jobs of removed files are marked `expired` (the API
answers 410 for them). It also removes inputs no unfinished job needs, staging folders and
spooled uploads left by a crash, and half-written results older than any job may run. The
manager runs it every `sweep_s` on its dispatcher thread; it is idempotent, so several API
processes sweeping one data folder do no harm.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from service.jobs.store import FORMATS, JobStore

log = logging.getLogger("service.jobs")
STALE_S = 3600.0  # staging folders and spooled uploads older than this belong to no live request


@dataclass(frozen=True)
class Retention:
    ttl_s: float = 7 * 86400.0
    max_bytes: int = 0  # 0: no budget
    partial_s: float = 660.0  # half-written results older than this (the job timeout + a margin) are crash leftovers


@dataclass(frozen=True)
class Swept:
    results: int
    result_bytes: int
    inputs: int
    leftovers: int


def _results(store: JobStore) -> list[tuple[float, int, Path]]:
    """(last use, bytes, path) of every result file, oldest first."""
    out = []
    for fmt in FORMATS:
        for path in store.results.glob(f"*.{fmt}"):
            try:
                st = path.stat()
            except FileNotFoundError:
                continue
            out.append((st.st_mtime, st.st_size, path))
    return sorted(out)


def _expired_results(files: list[tuple[float, int, Path]], retention: Retention, now: float) -> list[tuple[int, Path]]:
    """The files past their TTL, then the oldest others while the rest is over the budget."""
    old = [(size, path) for mtime, size, path in files if mtime < now - retention.ttl_s]
    young = [(size, path) for mtime, size, path in files if mtime >= now - retention.ttl_s]
    total = sum(size for size, _ in young)
    while retention.max_bytes and young and total > retention.max_bytes:
        size, path = young.pop(0)
        old.append((size, path))
        total -= size
    return old


def _older_than(path: Path, before: float) -> bool:
    try:
        return path.stat().st_mtime < before
    except FileNotFoundError:
        return False


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _leftovers(store: JobStore, retention: Retention, now: float) -> tuple[int, int]:
    """(unneeded inputs, crash leftovers) removed."""
    needed = store.unfinished_ids()
    inputs = leftovers = 0
    for path in store.inputs.glob("*"):
        staging = path.name.startswith(".")
        if staging and _older_than(path, now - STALE_S):
            _remove(path)
            leftovers += 1
        elif not staging and path.name not in needed and _older_than(path, now - 60.0):
            _remove(path)
            inputs += 1
    for path, before in [(p, now - STALE_S) for p in store.uploads.glob("*")] + \
                        [(p, now - retention.partial_s) for p in store.partial.glob("*.part")]:
        if _older_than(path, before):
            _remove(path)
            leftovers += 1
    return inputs, leftovers


def sweep(store: JobStore, retention: Retention, now: float | None = None) -> Swept:
    """One retention pass over the store's folder (see the module docstring)."""
    if not store.exists():
        return Swept(0, 0, 0, 0)
    now = time.time() if now is None else now
    gone = _expired_results(_results(store), retention, now)
    for _size, path in gone:
        path.unlink(missing_ok=True)
    store.mark_expired([path.relative_to(store.dir).as_posix() for _size, path in gone], now)
    inputs, leftovers = _leftovers(store, retention, now)
    swept = Swept(len(gone), sum(size for size, _ in gone), inputs, leftovers)
    if gone or inputs or leftovers:
        log.info("retention sweep", extra={"fields": {"event": "retention_sweep", **swept.__dict__}})
    return swept


__all__ = ["Retention", "Swept", "sweep", "STALE_S"]
