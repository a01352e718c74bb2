"""The REST API: `create_app(settings)` builds the FastAPI app from its parts (FastAPI's "bigger
applications" layout): the per-app objects on `app.state` (injected into routes by `deps`), the
routers, the request-context middleware, the problem handlers and the OpenAPI customisation.
The model loads once per process, in the background (`/readyz` says when every worker has)."""

from __future__ import annotations

from contextlib import asynccontextmanager
from functools import partial

from fastapi import FastAPI

from service.api import fast_bodies
from service.api.body_service import BodyService
from service.api.logs import configure_logging
from service.api.middleware import BodyGuard, RequestContext
from service.api.openapi import install_openapi
from service.api.problems import install_handlers
from service.api.quotas import RateGuard
from service.api.readiness import Siblings
from service.api.security import install_security
from service.api.routers import animations, batch, bodies as body_routes, clips, operations, rigs, studio
from service.motion.library import ClipLibrary
from service.jobs import JobManager, Retention, SharedRate, rate_database
from service.settings import Settings

API_VERSION = "1.0.0"
DESCRIPTION = ("Make a plausible human body from any subset of measurements (lengths and girths in centimetres, "
               "weight in kilograms), as JSON or as a rigged GLB. Every error is an RFC 9457 "
               "`application/problem+json` document. Body ids are deterministic: the same request gives the same "
               "id and byte-identical GLB on any replica.")
TAGS = [{"name": "bodies", "description": "Make and fetch bodies."},
        {"name": "model", "description": "What the loaded model offers."},
        {"name": "animations", "description": "Animate bodies with motion capture (jobs)."},
        {"name": "operations", "description": "Health, readiness and metrics."}]


@asynccontextmanager
async def lifespan(app: FastAPI):
    """Start loading the model and the animation workers; stop the workers at shutdown."""
    app.state.bodies.start_loading()
    app.state.jobs.start()
    yield
    app.state.jobs.close()


def job_manager(settings: Settings) -> JobManager:
    """The animation job manager the settings describe."""
    retention = Retention(settings.result_ttl, settings.data_max_bytes, settings.animation_timeout + 60.0)
    return JobManager(settings.data, workers=settings.animation_workers, max_queued=settings.animation_queue,
                      job_timeout_s=settings.animation_timeout, work=settings.animation_work,
                      retries=settings.animation_retries, per_client=settings.quota_jobs, retention=retention,
                      sweep_s=settings.sweep_interval, database=settings.job_store,
                      scheduler=settings.scheduler)


def rate_limit(settings: Settings) -> SharedRate | None:
    """The request-rate quota, counted where every process and replica sees it (None: off)."""
    if settings.quota_rate <= 0:
        return None
    return SharedRate(rate_database(settings.job_store, settings.data), settings.quota_rate, max(1.0, 2 * settings.quota_rate))


def create_app(settings: Settings | None = None, *, bodies: BodyService | None = None,
               jobs: JobManager | None = None, library: ClipLibrary | None = None, fast_path: bool = True) -> FastAPI:
    """The API app; what is not given is built from `settings` (default: `Settings()`, the environment).
    `fast_path=False` leaves every `POST /bodies` to its route (tests compare the two)."""
    configure_logging()
    settings = settings if settings is not None else Settings()
    app = FastAPI(title="Semantic Bodies", version=API_VERSION, description=DESCRIPTION, openapi_tags=TAGS,
                  summary="Rigged glTF human bodies from semantic body measurements (cm, kg).", lifespan=lifespan,
                  docs_url=None, redoc_url=None)  # the studio router serves /docs from local assets
    app.state.settings = settings
    app.state.siblings = Siblings(settings.run_dir, settings.workers)
    app.state.bodies = bodies if bodies is not None else BodyService(settings.model,
                                                                     on_loaded=app.state.siblings.mark_ready)
    app.state.metrics = app.state.bodies.metrics
    app.state.jobs = jobs if jobs is not None else job_manager(settings)
    app.state.library = library if library is not None else ClipLibrary(settings.clips_dir)
    # Outermost last: request context > CORS > key guard > rate quota > body guard > routes.
    fast = partial(fast_bodies.answer, app.state.bodies) if fast_path else None
    app.add_middleware(BodyGuard, body_timeout=settings.body_timeout, fast=fast)
    app.add_middleware(RateGuard, limit=rate_limit(settings))
    app.state.keys = install_security(app, settings)
    app.add_middleware(RequestContext, metrics=app.state.metrics)
    install_handlers(app)
    for module in (studio, animations, rigs, clips, operations, body_routes, batch):  # studio's `/` before operations'
        app.include_router(module.router)
    app.mount(studio.ASSETS_URL, studio.studio_assets(), name="studio-assets")
    install_openapi(app)
    return app


__all__ = ["create_app", "API_VERSION"]
