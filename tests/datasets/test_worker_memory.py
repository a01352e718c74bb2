"""The peak RSS a dataset worker reports is its own, not that of the process that started it."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

CHILD = ("import resource; from service.datasets.memory import peak_rss_mb; "
         "print(peak_rss_mb(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)")


def test_a_worker_started_from_a_large_parent_reports_its_own_peak():
    ballast = np.ones(400 * 2**20 // 8)  # 400 MB resident in this (the parent) process
    try:
        out = subprocess.run([sys.executable, "-c", CHILD], check=True, capture_output=True, text=True).stdout
    finally:
        del ballast
    own, inherited = map(float, out.split())
    assert own < 300, f"the child reports {own:.0f} MB: its parent's peak, not its own"
    if sys.platform.startswith("linux"):
        assert inherited > 400  # why ru_maxrss is not used: it survives exec
