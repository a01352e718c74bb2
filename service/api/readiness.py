"""Readiness of a whole server: every uvicorn worker of it has loaded the model.

`bodies serve --workers N` runs N worker processes behind one port, each loading the model on its
own. A probe reaches whichever worker accepts the connection, so a worker's own state made
`/readyz` flap for about half a second at start (a 200 from the worker done loading, then a 503
from the other): a load balancer could send traffic to a replica that turned half of it away.
Each worker marks itself ready with a file named by its pid, holding its start time, in a folder
of the server's (made by `serve`, handed down in the environment like the model path); `/readyz`
answers 200 only when every live worker of the supervisor has marked itself. The workers are
counted as they are, not as configured, so a worker that died and its replacement, and uvicorn's
signals that add or remove workers (TTIN, TTOU, HUP) are followed; a marker whose pid now names
another process (its start time differs) does not count.
"""

from __future__ import annotations

import os
from pathlib import Path

import psutil

from service.api.logs import log

__all__ = ["Siblings"]

_SPAWNED = "spawn_main"  # in the command line of a multiprocessing-spawned child: uvicorn's workers


def _started(process: psutil.Process) -> str:
    return repr(process.create_time())


def _is_worker(process: psutil.Process) -> bool:
    """A live uvicorn worker (a zombie, or a process gone meanwhile, is none)."""
    try:
        return process.status() != psutil.STATUS_ZOMBIE and _SPAWNED in " ".join(process.cmdline())
    except psutil.Error:
        return False


class Siblings:
    """The worker processes of one server marking themselves in `folder`; with no folder, or one
    worker (uvicorn then serves in its own process), only this process counts."""

    def __init__(self, folder: Path | None, workers: int):
        self.folder, self.workers = folder, workers

    def _marker(self, pid: int) -> Path:
        return self.folder / f"ready-{pid}"

    def mark_ready(self) -> None:
        """This worker has loaded the model (a marker that cannot be written is logged: the
        replica then stays unready, which a probe reports, rather than the worker failing)."""
        if self.folder is None:
            return
        try:
            self._marker(os.getpid()).write_text(_started(psutil.Process()))
        except OSError as exc:
            log.warning("cannot mark this worker ready", extra={"fields": {"event": "ready_marker_failed",
                                                                              "error": str(exc)}})

    def loading(self) -> int:
        """How many of the server's live workers have not loaded the model yet (0 when all have).
        Called once this worker has: its own marker is written again (a cleaner of old temporary
        files may have removed it)."""
        if self.folder is None or self.workers == 1:
            return 0
        self.mark_ready()
        try:
            workers = [p for p in psutil.Process(os.getppid()).children() if _is_worker(p)]
        except psutil.Error:  # the supervisor is gone: the server is stopping
            return 0
        return sum(not self._ready(p) for p in workers)

    def _ready(self, process: psutil.Process) -> bool:
        try:
            return self._marker(process.pid).read_text() == _started(process)
        except (OSError, psutil.Error):
            return False
