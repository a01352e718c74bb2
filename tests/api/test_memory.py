"""glibc hands the memory of parallel uploads back (`service.api.memory`): in a fresh process, 8
threads each hold a 15 MiB upload in 1 MiB blocks, after a 16 MiB block was freed (which raises
glibc's dynamic thresholds). Without the fixed threshold their arenas keep the freed blocks even
after `malloc_trim`; with it, they are returned."""

from __future__ import annotations

import subprocess
import sys

import pytest

from live_server import REPO

PROBE = """
import sys, threading
from pathlib import Path
from service.api.memory import fix_malloc_thresholds, release_memory

def rss_mib():
    line = next(l for l in Path("/proc/self/status").read_text().splitlines() if l.startswith("VmRSS"))
    return int(line.split()[1]) / 1024

if sys.argv[1] == "fixed":
    fix_malloc_thresholds()
big = b"x" * (16 << 20)
del big
base = rss_mib()
barrier = threading.Barrier(8)

def upload():
    held = [bytes(bytearray(1 << 20)) for _ in range(15)]
    barrier.wait()
    del held

threads = [threading.Thread(target=upload) for _ in range(8)]
for t in threads:
    t.start()
for t in threads:
    t.join()
release_memory()
print(rss_mib() - base)
"""


def left_mib(mode: str) -> float:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], cwd=REPO, capture_output=True, text=True, check=True,
                         env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    return float(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_fixed_threshold_returns_parallel_uploads_memory():
    assert left_mib("fixed") < 8, "8 x 15 MiB freed: handed back"
    assert left_mib("dynamic") > 64, "the glibc behaviour the fix is for (if this fails, the fix may be moot)"
