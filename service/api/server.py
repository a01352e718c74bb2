"""Run the API with uvicorn: `serve(host, port, workers, model_path)` (the `bodies serve` command).

Each worker process builds its own app with `app_factory` from `Settings()`; the model path reaches
the workers through `export_model_path` (uvicorn's factory takes no arguments), so each worker
loads the model once at startup; the worker count and a folder of the server's, through
`export_workers`, let `/readyz` wait for all of them (`service.api.readiness`).
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import uvicorn
from fastapi import FastAPI
from threadpoolctl import threadpool_limits

from service.api.app import create_app
from service.api.edge import PROTOCOL
from service.api.memory import fix_malloc_thresholds
from service.settings import Settings, export_model_path, export_workers

FACTORY = "service.api.server:app_factory"


def app_factory() -> FastAPI:
    """The app for one worker, configured by `Settings()` (uvicorn `--factory`).

    BLAS is limited to one thread per worker: the server scales by processes, and two BLAS threads
    per worker on 2 cores made a body 3.6x slower (15.9 vs 4.4 ms, measured under load). glibc's
    thresholds are fixed so that uploads' memory is handed back (`memory`)."""
    threadpool_limits(1)
    fix_malloc_thresholds()
    return create_app(Settings())


def check_model(model_path: str | Path) -> str | None:
    """Why the folder cannot be served, or None."""
    path = Path(model_path)
    if not path.is_dir():
        return f"model folder {path} does not exist (train one: `bodies train --out {path}`)"
    if not (path / "manifest.json").is_file():
        return f"model folder {path} has no manifest.json (train one: `bodies train --out {path}`)"
    return None


LOG_CONFIG = {  # uvicorn's own messages as JSON lines on stderr too (requests are logged by the app)
    "version": 1,
    "disable_existing_loggers": False,
    "formatters": {"json": {"()": "service.api.logs.JsonFormatter"}},
    "handlers": {"stderr": {"class": "logging.StreamHandler", "formatter": "json", "stream": "ext://sys.stderr"}},
    "loggers": {
        "uvicorn": {"handlers": ["stderr"], "level": "INFO", "propagate": False},
        "uvicorn.error": {"level": "INFO"},
        "uvicorn.access": {"handlers": [], "level": "WARNING", "propagate": False},
    },
}


def serve(host: str, port: int, workers: int, model_path: str | Path) -> int:
    """Serve until interrupted; non-zero with a message on stderr if the model cannot be served."""
    problem = check_model(model_path)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    if workers < 1:
        print(f"error: --workers must be at least 1, got {workers}", file=sys.stderr)
        return 2
    export_model_path(model_path)  # read back by each worker's Settings()
    run_dir = _run_dir()
    if run_dir is not None:
        export_workers(workers, run_dir)
    # The edge protocol adds the header timeout and the connection cap (`edge`); the body timeout
    # and size limits are the app's.
    try:
        uvicorn.run(FACTORY, factory=True, host=host, port=port, workers=workers, access_log=False,
                    log_config=LOG_CONFIG, proxy_headers=True, timeout_graceful_shutdown=10, http=PROTOCOL,
                    timeout_keep_alive=Settings().keep_alive)
    finally:
        if run_dir is not None:
            shutil.rmtree(run_dir, ignore_errors=True)
    return 0


def _run_dir() -> Path | None:
    """A folder for this server's workers to mark themselves ready in (`readiness`); None, with a
    warning, where no temporary folder can be made (a read-only file system without a writable
    TMPDIR): each worker then answers /readyz for itself."""
    try:
        return Path(tempfile.mkdtemp(prefix="bodies-serve-"))
    except OSError as exc:
        print(f"warning: no folder for the workers' readiness ({exc}); /readyz answers for one worker each",
              file=sys.stderr)
        return None


__all__ = ["app_factory", "serve", "check_model", "LOG_CONFIG", "FACTORY"]
