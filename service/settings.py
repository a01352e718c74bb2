"""Every `BODIES_*` setting of the service, read from the environment in this one place.

`Settings()` reads the environment (and nothing else reads it); the command line and the API
build one and pass what each part needs as plain arguments, so worker processes get their
settings as an argument, never through the environment. The README's settings table lists the
same fields (a test checks it).
"""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_WORK = "service.assembly.animate:animate_body"


def _cores() -> int:
    """CPUs this process may run on (the container's share, not the host's)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


class Settings(BaseSettings):
    """The service's configuration: each field is the environment variable `BODIES_<FIELD>`."""

    model_config = SettingsConfigDict(env_prefix="BODIES_", frozen=True, extra="ignore")

    cache: Path = Field(default_factory=lambda: Path.home() / ".cache" / "semantic-bodies",
                        description="where `bodies assets` keeps the MakeHuman wheel and its parsed cache")
    model: Path = Field(Path("model_store/default"), description="the trained model folder the API serves")
    data: Path = Field(Path("data"), description="job store, animation inputs and results (SQLite + files)")
    clips: Path | None = Field(None, description="the clip library folder")
    animation_workers: int = Field(default_factory=_cores, ge=1,
                                   description="animation worker processes per API process")
    animation_queue: int = Field(64, ge=1, description="queued animation jobs at most; more are answered 429")
    animation_timeout: float = Field(600.0, gt=0, description="seconds one animation job may run before it fails")
    scheduler: str | None = Field(None, description="Dask scheduler address (tcp://host:8786): `bodies dataset run` and "
                                  "the API's animation jobs run on that cluster (the data folder must be shared); "
                                  "unset: local processes")
    animation_work: str = Field(DEFAULT_WORK, description="`module:function` that computes an animation (tests swap it)")
    job_store: str = Field("sqlite", description="the job state's database: `sqlite` (`$BODIES_DATA/jobs.sqlite3`, one "
                           "host) or a `postgresql://` URL (replicas on several hosts)")
    animation_retries: int = Field(1, ge=0, description="times a job whose worker process crashed is run again before it fails")
    api_keys: str = Field("", description="comma-separated API keys; when any key is set (here or in the keys file) "
                          "every route but `/healthz`, `/readyz`, the studio page with its assets and the API docs "
                          "needs `Authorization: Bearer KEY`")
    api_keys_file: Path | None = Field(None, description="file of `name:sha256-hex-of-key` lines (hashed keys, `#` comments)")
    metrics_key: str | None = Field(None, description="the key `/metrics` needs (instead of an API key) when set")
    cors_origins: str = Field("", description="comma-separated origins browsers may call the API from (`*`: any); "
                              "empty: no CORS headers")
    quota_jobs: int = Field(8, ge=0, description="unfinished animation jobs per key (or client address without keys); 0: no limit")
    quota_rate: float = Field(50.0, ge=0, description="requests per second per key (or client address), bursts of "
                              "twice that (at least one), counted across every process and replica "
                              "(`$BODIES_DATA/rates.sqlite3`, or the PostgreSQL job store); 0: no limit")
    result_ttl: float = Field(7 * 86400.0, gt=0, description="seconds animation results and uploads are kept")
    data_max_bytes: int = Field(0, ge=0, description="bytes the result files may take in all (oldest removed first); 0: no limit")
    sweep_interval: float = Field(300.0, gt=0, description="seconds between two retention sweeps")
    header_timeout: float = Field(10.0, gt=0, description="seconds a client may take to send a request's headers")
    body_timeout: float = Field(60.0, gt=0, description="seconds a client may take to send a request's body")
    keep_alive: float = Field(5.0, gt=0, description="seconds an idle keep-alive connection stays open")
    max_connections: int = Field(1000, ge=1, description="open connections per API process; more are answered 503")
    workers: int = Field(1, ge=1, description="uvicorn worker processes of this server (set by `bodies serve`): "
                         "`/readyz` answers 200 once all of them have loaded the model")
    run_dir: Path | None = Field(None, description="the folder where this server's workers mark themselves ready "
                                 "(made and set by `bodies serve`)")

    @field_validator("animation_work")
    @classmethod
    def _work_reference(cls, value: str) -> str:
        module, sep, name = value.partition(":")
        if not (module and sep and name):
            raise ValueError(f"must be 'module:function', got {value!r}")
        return value

    @field_validator("api_keys", "cors_origins")
    @classmethod
    def _no_blank_items(cls, value: str) -> str:
        if value.strip() and any(not item.strip() for item in value.split(",")):
            raise ValueError("a comma-separated list without empty items")
        return value

    @property
    def clips_dir(self) -> Path:
        """The clip library folder: `clips` if set, else `<data>/clips`."""
        return self.clips if self.clips is not None else self.data / "clips"


def export_model_path(model: str | Path) -> None:
    """Hand the model folder to uvicorn's worker processes, which build their app from `Settings()`
    (uvicorn's `--factory` takes no arguments, so the environment is the only way in)."""
    os.environ["BODIES_MODEL"] = str(Path(model).resolve())


def export_workers(workers: int, run_dir: Path) -> None:
    """Hand the worker count and the server's folder to its worker processes, as the model path."""
    os.environ["BODIES_WORKERS"] = str(workers)
    os.environ["BODIES_RUN_DIR"] = str(run_dir)


def single_thread_llvmpipe() -> None:
    """Mesa's CPU rasteriser (llvmpipe) on the calling thread unless the environment says
    otherwise: a dataset worker is one process per core, and llvmpipe's own thread per CPU only
    contends with the other workers (read by Mesa when the first GL context is made)."""
    os.environ.setdefault("LP_NUM_THREADS", "0")


__all__ = ["Settings", "DEFAULT_WORK", "export_model_path", "export_workers", "single_thread_llvmpipe"]
