"""The REST microservice: `create_app` (FastAPI app factory) and `serve` (uvicorn runner)."""

from service.api.app import create_app

__all__ = ["create_app"]
