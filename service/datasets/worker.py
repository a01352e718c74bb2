"""One shard's work: bodies, retargeted windows, skinning, projection, renders, encoding.

`compute_shard(plan, shard, out_dir)` is the whole task a local process or a Dask worker runs. It
is a pure function of (plan, shard) up to the bytes it writes: draws come from `sampling`, BLAS
runs on one thread (the summation order cannot depend on the worker), and the shard is written
to a temporary name, fsynced and renamed, so a killed worker leaves no partial shard under the
final name and a retried task writes the same bytes again.
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
import uuid
from collections import defaultdict
from pathlib import Path

from threadpoolctl import threadpool_limits

from service.datasets.frames import Context, SequenceFrames, sequence_frames
from service.datasets.memory import peak_rss_mb
from service.datasets.sampling import Plan
from service.datasets.encode import TarWriter
from service.datasets.samples import encode_samples

TMP_PREFIX = ".tmp-"
_ONE_AT_A_TIME = threading.Lock()  # a Dask worker with several threads still renders one shard at a time


_FADVISE = hasattr(os, "posix_fadvise")  # not on macOS


class _HashingFile:
    """A write-only file that hashes what passes through it (no second read of the shard) and
    hands the pieces to the kernel about 1 MB at a time, one `os.writev` each: 10 ms a 19 MB
    geometry shard against 18 for a write per piece. Pieces under `_SMALL` bytes (tar headers,
    padding, JSON, zip records, the small arrays: a dozen a frame) are copied into one run, so a
    geometry frame reaches the hash and the kernel as two pieces, not fourteen. A larger piece is
    passed by reference and must not change until `flush`."""

    _BATCH_BYTES, _BATCH_PIECES, _SMALL = 1 << 20, 512, 16384  # the piece count stays under IOV_MAX (1,024)

    def __init__(self, fd: int):
        self.fd, self.sha, self.size = fd, hashlib.sha256(), 0
        self.pending: list = []
        self.pending_bytes = self.written = 0
        self.run = bytearray()

    def write(self, data) -> int:
        if not isinstance(data, bytes):
            data = memoryview(data).cast("B")
        size = len(data)
        self.size += size
        if size < self._SMALL:
            self.run += data
            if len(self.run) >= self._SMALL:
                self._end_run()
        else:
            self._end_run()
            self._piece(data)
        return size

    def _end_run(self) -> None:
        if self.run:
            run, self.run = self.run, bytearray()
            self._piece(run)

    def _piece(self, piece) -> None:
        self.sha.update(piece)
        self.pending.append(piece)
        self.pending_bytes += len(piece)
        if self.pending_bytes >= self._BATCH_BYTES or len(self.pending) >= self._BATCH_PIECES:
            self._write_pending()

    def flush(self) -> None:
        self._end_run()
        self._write_pending()

    def _write_pending(self) -> None:
        views = [memoryview(v) for v in self.pending]
        self.pending = []
        start = self.written
        while views:
            written = os.writev(self.fd, views)
            while views and written >= len(views[0]):  # a short write resumes mid-piece
                written -= len(views[0])
                views.pop(0)
            if views:
                views[0] = views[0][written:]
        self.written += self.pending_bytes
        self.pending_bytes = 0
        if self.written > start and _FADVISE:
            # Start the disk write of this batch now (Linux: DONTNEED queues dirty pages for
            # writeback without waiting), so the fsync ending the shard waits for the last batch only.
            os.posix_fadvise(self.fd, start, self.written - start, os.POSIX_FADV_DONTNEED)


_CONTEXTS: dict[str, Context] = {}  # per process: the plan it last worked on


def _context(plan: Plan) -> Context:
    key = plan.key
    if key not in _CONTEXTS:
        _CONTEXTS.clear()
        _CONTEXTS[key] = Context.load(plan)
    return _CONTEXTS[key]


def _by_sequence(plan: Plan, shard: int) -> dict[int, list[int]]:
    window = plan.spec.motions.window
    groups: dict[int, list[int]] = defaultdict(list)
    for i in plan.shard_samples(shard):
        groups[i // window].append(i % window)
    return groups


def compute_shard(plan: Plan, shard: int, out_dir: str) -> dict:
    """Compute and write shard `shard` of `plan` into `out_dir`; its manifest record."""
    timings: dict[str, float] = defaultdict(float)
    out = Path(out_dir)
    final = out / plan.shard_name(shard)
    tmp = out / f"{TMP_PREFIX}{final.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
    count = 0
    with _ONE_AT_A_TIME, threadpool_limits(1), open(tmp, "wb", buffering=0) as raw:
        try:
            ctx = _context(plan)
            sink = _HashingFile(raw.fileno())
            tar = TarWriter(sink)
            for sequence, frames in _by_sequence(plan, shard).items():
                block: SequenceFrames = sequence_frames(ctx, plan, sequence, frames, timings)
                samples = encode_samples(ctx, plan, block)
                for _ in frames:
                    t0 = time.perf_counter()
                    members = next(samples)
                    t1 = time.perf_counter()
                    for name, data in members:
                        tar.add(name, data)
                    timings["write"] += time.perf_counter() - t1
                    timings["encode"] += t1 - t0
                    count += 1
            tar.close()
            t1 = time.perf_counter()
            sink.flush()
            os.fsync(raw.fileno())
            timings["write"] += time.perf_counter() - t1
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    os.replace(tmp, final)
    return {"name": final.name, "index": shard, "sha256": sink.sha.hexdigest(), "bytes": sink.size,
            "samples": count, "first": plan.shard_samples(shard).start, "timings": dict(timings),
            "worker_pid": os.getpid(), "peak_rss_mb": peak_rss_mb()}


__all__ = ["compute_shard", "TMP_PREFIX"]
