"""The worker processes: each `WorkerProcess` is one child process, fed one job at a time over a pipe.

A process of its own per slot (rather than a shared pool) means a crash (a segfault, `os._exit`,
the OOM killer) or a kill (cancel, timeout) takes down exactly one job; the slot then starts a
fresh process for its next job. Only `multiprocessing`'s public API is used: the manager sees a
process's exit code and can kill it without reaching into an executor.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import signal
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess

from service.jobs.worker import InitFailed, Task, WorkCancelled, WorkDone, WorkFailed, serve

JOIN_S = 5.0
LIVE_OWNERS: set[str] = set()  # owner tokens of the job managers running in this process
HOST = socket.gethostname()


@dataclass(frozen=True)
class Crashed:
    """The process ended without an answer; `how` says how, for the job's error."""

    how: str


Outcome = WorkDone | WorkFailed | WorkCancelled | InitFailed | Crashed


def exit_description(code: int | None) -> str:
    if code is None:
        return "exited unexpectedly"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        hint = " (killed: out of memory?)" if -code == signal.SIGKILL else ""
        return f"was killed by {name}{hint}"
    return f"exited unexpectedly with status {code}"


def _start_method() -> str:
    """forkserver where there is one: children start from a clean process, not a copy of the
    server with its threads and sockets."""
    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"


class WorkerProcess:
    """One worker process for one slot, running one job at a time; `on_event` is called (from a
    watcher thread) when the running job answers or the process ends."""

    def __init__(self, work: Callable | str, on_event: Callable[[], None], name: str = "animation-worker"):
        self._work, self._on_event, self._name = work, on_event, name
        self._context = multiprocessing.get_context(_start_method())
        self._process: BaseProcess | None = None
        self._conn: Connection | None = None

    def run(self, task: Task) -> None:
        """Hand `task` to the process, starting one first when there is none alive."""
        if self._process is None or not self._process.is_alive():
            self._start()
        if self._conn is None or self._process is None:
            raise RuntimeError("the worker process did not start")
        self._conn.send(task)
        threading.Thread(target=self._watch, args=(self._conn, self._process.sentinel), daemon=True,
                         name=f"{self._name}-watch").start()

    def outcome(self) -> Outcome | None:
        """The running job's outcome once there is one (None while it runs, or with no process:
        stopped at shutdown, its job stays unfinished); never blocks."""
        conn, process = self._conn, self._process
        if conn is None or process is None:
            return None
        alive = process.is_alive()  # before reading: an answer sent before the end is still in the pipe
        try:
            if conn.poll():
                answer = conn.recv()
                if isinstance(answer, InitFailed):
                    self.stop()
                return answer
        except (EOFError, OSError, pickle.UnpicklingError):
            pass  # the process died, perhaps halfway through answering
        else:
            if alive:
                return None
        process.join(JOIN_S)
        how = exit_description(process.exitcode)
        self.stop()
        return Crashed(how)

    def kill(self) -> None:
        """Stop the running job now; `outcome` then reports the process as ended."""
        if self._process is not None and self._process.is_alive():
            self._process.kill()

    def stop(self) -> None:
        """End the process (if any) and let go of it; the next `run` starts a fresh one."""
        process, conn = self._process, self._conn
        self._process = self._conn = None
        if process is not None:
            if process.is_alive():
                process.kill()
            process.join(JOIN_S)
            if process.exitcode is not None:
                process.close()
        if conn is not None:
            conn.close()

    def _start(self) -> None:
        self.stop()
        parent, child = self._context.Pipe()
        process = self._context.Process(target=serve, args=(child, self._work), name=self._name, daemon=True)
        try:
            process.start()
        except BaseException:
            parent.close()
            raise
        finally:
            child.close()  # the child has its own copy: the parent's would hide its end-of-file
        self._process, self._conn = process, parent

    def _watch(self, conn: Connection, sentinel: int) -> None:
        try:
            wait([conn, sentinel])
        except (OSError, ValueError):  # closed under us by `stop`: nobody is waiting for this job
            return
        self._on_event()


def owner_alive(owner: str | None) -> bool:
    """Whether the manager that claimed a job still runs (unknown hosts count as alive)."""
    if not owner:
        return False
    host, _, rest = owner.partition(":")
    pid_text, _, _token = rest.partition(":")
    if host != HOST:
        return True
    try:
        pid = int(pid_text)
    except ValueError:
        return False
    if pid == os.getpid():
        return owner in LIVE_OWNERS
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True



__all__ = ["WorkerProcess", "Crashed", "Outcome", "exit_description", "owner_alive", "LIVE_OWNERS", "HOST"]
