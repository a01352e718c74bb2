"""Animation jobs: a SQLite job store (`store`), worker processes (`pool`, `worker`) and the
`JobManager` that queues, dispatches, cancels and recovers them (`manager`)."""

from service.jobs.manager import JobFinished, JobManager, JobNotFound, ManagerClosed, QueueFull
from service.jobs.store import Job, JobError, JobStore
from service.jobs.worker import CLIP_LIMITS

__all__ = ["JobManager", "JobStore", "Job", "JobError", "QueueFull", "JobNotFound", "JobFinished", "ManagerClosed",
           "CLIP_LIMITS"]
