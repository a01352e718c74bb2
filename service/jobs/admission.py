"""What the job manager refuses and how long a refused client should wait.

`retry_after` turns the queue's measured pace into a `Retry-After`: the store's recent finishes
(every manager's that shares it) give the rate jobs leave the queue, and the wait is the number
of jobs that must finish first over that rate.
"""

from __future__ import annotations

import math
import statistics

from service.jobs.store import Job

DRAIN_WINDOW_S = 600.0  # finishes older than this say nothing about the queue's pace now


class QueueFull(Exception):
    """The queue holds `limit` jobs already; retry after `retry_after` seconds."""

    def __init__(self, limit: int, retry_after: int):
        super().__init__(f"the animation queue is full ({limit} jobs waiting); retry in {retry_after} s")
        self.limit, self.retry_after = limit, retry_after


class QuotaExceeded(QueueFull):
    """The client has `limit` unfinished jobs already; retry after `retry_after` seconds."""

    def __init__(self, limit: int, retry_after: int):
        Exception.__init__(self, f"{limit} animation jobs of this client are unfinished; retry in {retry_after} s")
        self.limit, self.retry_after = limit, retry_after


class JobNotFound(KeyError):
    pass


class JobFinished(Exception):
    """The job has already finished (done or failed): it can no longer be cancelled."""

    def __init__(self, job: Job):
        super().__init__(f"job {job.id} has already finished ({job.state})")
        self.job = job


class ManagerClosed(RuntimeError):
    """The manager has been closed (the server is shutting down)."""


def drain_rate(runs: list[tuple[float, float]], workers: int) -> float:
    """Jobs finished per second from (started, finished) pairs, oldest first. Each gap between two
    finishes counts at most one median run time, so time the queue stood empty does not pass for
    slowness; before two finishes, `workers` slots over the last run time (5 s before any)."""
    run_s = statistics.median(f - s for s, f in runs) if runs else 5.0
    busy = sum(min(b[1] - a[1], run_s) for a, b in zip(runs, runs[1:]))
    return (len(runs) - 1) / busy if busy > 0 else workers / max(run_s, 1e-3)


def retry_after(ahead: int, runs: list[tuple[float, float]], workers: int) -> int:
    """Seconds until `ahead` more jobs have finished at the measured pace, to the nearest second
    (1 to 600): rounding up would double a 1.1 s wait."""
    return int(min(max(math.floor(max(ahead, 1) / drain_rate(runs, workers) + 0.5), 1), 600))


__all__ = ["QueueFull", "QuotaExceeded", "JobNotFound", "JobFinished", "ManagerClosed", "drain_rate", "retry_after",
           "DRAIN_WINDOW_S"]
