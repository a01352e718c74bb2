"""FastAPI dependencies: the per-app objects `create_app` puts on `app.state`, injected into routes
with `Depends` (tests swap them through `app.dependency_overrides`)."""

from __future__ import annotations

from fastapi import Request

from service.api.body_service import BodyService
from service.api.metrics import Metrics
from service.motion.library import ClipLibrary
from service.jobs import JobManager
from service.settings import Settings


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_bodies(request: Request) -> BodyService:
    return request.app.state.bodies


def get_jobs(request: Request) -> JobManager:
    return request.app.state.jobs


def get_library(request: Request) -> ClipLibrary:
    return request.app.state.library


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


__all__ = ["get_settings", "get_bodies", "get_jobs", "get_library", "get_metrics"]
