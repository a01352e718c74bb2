"""Handing the memory of uploads back to the OS (glibc's allocator; nothing elsewhere).

An upload passes through worker threads in 1 MiB blocks (Starlette reads its spooled file in the
thread pool, the BVH check runs there), and each thread allocates from an arena of its own. glibc
raises its mmap threshold to the size of each large block freed, and its trim threshold to twice
that, so after a large block was freed those blocks stayed in the threads' arenas, where
`malloc_trim` cannot hand back an arena's top: 8 parallel 15 MiB uploads left 49-62 MiB resident
(`bench/uploads.py`; `malloc_trim` called from gdb then freed nothing). A fixed threshold
(`fix_malloc_thresholds`, once per process) keeps the trim threshold at its 128 KiB default, and
`release_memory` after each upload returns the rest: 4-5 MiB left (either one alone: 60 and
47 MiB). The threshold (4 MiB) keeps blocks as large as a body's GLB on the heap: no mmap and
page faults per response."""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter
MMAP_THRESHOLD = 4 << 20

_LIBC = ctypes.CDLL(ctypes.util.find_library("c")) if sys.platform.startswith("linux") else None


def fix_malloc_thresholds() -> None:
    """A fixed mmap threshold (which also stops glibc from raising the trim threshold)."""
    if _LIBC is not None:
        _LIBC.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)


def release_memory() -> None:
    """Hand freed heap back to the OS after an upload (every arena's free pages)."""
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


__all__ = ["fix_malloc_thresholds", "release_memory"]
