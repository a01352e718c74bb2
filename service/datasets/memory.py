"""A process' own peak memory, for the shard records and the benchmarks.

Kept apart from the worker so that a process measuring itself (the population benchmark's
subprocess) does not pay for the worker's imports (about 70 MB resident) in the figure it reports.
"""

from __future__ import annotations

import sys


def peak_rss_mb() -> float:
    """This process' peak resident set size in MB. Linux: the address space's high-water mark
    (VmHWM), because getrusage's ru_maxrss survives exec: a worker started from a 1.1 GB parent
    reported 1,161 MB whatever it used itself."""
    try:
        with open("/proc/self/status", "rb") as status:
            for line in status:
                if line.startswith(b"VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    import resource

    scale = 1024.0 * 1024.0 if sys.platform == "darwin" else 1024.0  # bytes on macOS, kB elsewhere
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / scale


__all__ = ["peak_rss_mb"]
