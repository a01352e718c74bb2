"""Run the API with uvicorn: `serve(host, port, workers, model_path)` (the `bodies serve` command).

Each worker process builds its own app with `app_factory` (the model path travels in the
`BODIES_MODEL` environment variable), so each loads the model once at startup.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

MODEL_ENV = "BODIES_MODEL"
DEFAULT_MODEL = "model_store/default"


def app_factory():
    """The app for one worker, with the model named by `BODIES_MODEL` (uvicorn `--factory`).

    BLAS is limited to one thread per worker: the server scales by processes, and two BLAS threads
    per worker on 2 cores made a body 3.6x slower (15.9 vs 4.4 ms, measured under load)."""
    from threadpoolctl import threadpool_limits

    from service.api.app import create_app

    threadpool_limits(1)

    return create_app(os.environ.get(MODEL_ENV, DEFAULT_MODEL))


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
    "formatters": {"json": {"()": "service.api.app.JsonFormatter"}},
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
    import uvicorn

    os.environ[MODEL_ENV] = str(Path(model_path).resolve())  # inherited by the worker processes
    uvicorn.run("service.api.server:app_factory", factory=True, host=host, port=port, workers=workers,
                access_log=False, log_config=LOG_CONFIG, proxy_headers=True, timeout_graceful_shutdown=10)
    return 0
