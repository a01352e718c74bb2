"""FastAPI dependencies: the per-app objects `create_app` puts on `app.state`, injected into routes
with `Depends` (tests swap them through `app.dependency_overrides`).

They are `async def` although they never await: FastAPI runs a plain `def` dependency in its
threadpool, a thread hop per dependency per request (the cached-GLB 304 path ran 30 % slower)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.api.body_service import BodyService
from service.api.metrics import Metrics
from service.motion.library import ClipLibrary
from service.jobs import JobManager
from service.settings import Settings


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_bodies(request: Request) -> BodyService:
    return request.app.state.bodies


async def get_jobs(request: Request) -> JobManager:
    return request.app.state.jobs


async def get_library(request: Request) -> ClipLibrary:
    return request.app.state.library


async def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


# The parameter types routes declare: `bodies: Bodies` injects the app's body service.
Bodies = Annotated[BodyService, Depends(get_bodies)]
Library = Annotated[ClipLibrary, Depends(get_library)]

__all__ = ["get_settings", "get_bodies", "get_jobs", "get_library", "get_metrics", "Bodies", "Library"]
