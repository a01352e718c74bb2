"""Animation jobs: a SQLite job store (`store`), worker processes (`pool`, `worker`), admission
(`admission`: full queue, per-client quota, Retry-After), retention (`retention`), request-rate
limits shared by every process (`rates`) and the `JobManager` that queues, dispatches, retries,
cancels and recovers them (`manager`)."""

from service.jobs.admission import JobFinished, JobNotFound, ManagerClosed, QueueFull, QuotaExceeded
from service.jobs.manager import JobManager
from service.jobs.rates import SharedRate, rate_database
from service.jobs.retention import Retention
from service.jobs.store import Job, JobError, JobStore
from service.jobs.worker import CLIP_LIMITS

__all__ = ["JobManager", "JobStore", "Job", "JobError", "QueueFull", "QuotaExceeded", "JobNotFound", "JobFinished",
           "ManagerClosed", "Retention", "CLIP_LIMITS", "SharedRate", "rate_database"]
