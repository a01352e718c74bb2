"""Readiness of a whole server: every uvicorn worker of it has loaded the model.

`bodies serve --workers N` runs N worker processes behind one port, each loading the model on its
own. A probe reaches whichever worker accepts the connection, so a worker's own state made
`/readyz` flap for about half a second at start (a 200 from the worker done loading, then a 503
from the other): a load balancer could send traffic to a replica that turned half of it away.
Each worker marks itself ready with a file named by its pid in a folder of the server's (made by
`serve`, handed down in the environment like the model path); `/readyz` answers 200 only when N
live workers of this server have marked themselves. A marker of a worker that died does not count
(its pid is gone or is no longer a child of the server's supervisor), so the replacement uvicorn
starts is waited for too.
"""

from __future__ import annotations

import os
from pathlib import Path

import psutil

__all__ = ["Siblings"]


def _child_of(pid: int, supervisor: int) -> bool:
    """Whether process `pid` is alive and a child of `supervisor`."""
    try:
        return psutil.Process(pid).ppid() == supervisor
    except psutil.Error:  # gone, or not ours to see
        return False


class Siblings:
    """The worker processes of one server (`workers` of them, marking themselves in `folder`);
    with no folder (an app made in-process, one worker) only this process counts."""

    def __init__(self, folder: Path | None, workers: int):
        self.folder, self.workers = folder, workers

    def mark_ready(self) -> None:
        """This worker has loaded the model."""
        if self.folder is not None:
            (self.folder / f"ready-{os.getpid()}").touch()

    def loading(self) -> int:
        """How many of the server's workers are not ready yet (0 when all are)."""
        if self.folder is None:
            return 0
        supervisor = os.getppid()
        ready = sum(_child_of(int(m.name.removeprefix("ready-")), supervisor) for m in self.folder.glob("ready-*"))
        return max(0, self.workers - ready)
