"""The REST microservice: `service.api.app.create_app` (FastAPI app factory) and
`service.api.server.serve` (uvicorn runner). Nothing is imported here, so importing one module of
the package (a router, `http`, `deps`) does not build the whole app."""
