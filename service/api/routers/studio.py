"""The Studio and the API docs, served without any CDN: `/` lands on `/studio` (one three.js page
that makes, animates and downloads bodies through the public API) and `/docs` is Swagger UI. Their
third-party files (three.js, swagger-ui-dist) are copied from `node_modules` at build time
(`make studio`, tools/build_studio.py) into `service/api/studio/vendor/`; without them both pages
say what to run instead of rendering blank. None of these routes is in the OpenAPI document."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

STUDIO_DIR = Path(__file__).resolve().parents[1] / "studio"
VENDOR = "vendor"
STUDIO_FILES = ("three/three.module.min.js", "three/addons/controls/OrbitControls.js",
                "three/addons/loaders/GLTFLoader.js", "three/addons/utils/BufferGeometryUtils.js")
SWAGGER_FILES = ("swagger-ui/swagger-ui-bundle.js", "swagger-ui/swagger-ui.css", "swagger-ui/favicon-32x32.png")
ASSETS_URL = "/studio/assets"
OAUTH2_REDIRECT = "/docs/oauth2-redirect"

router = APIRouter(include_in_schema=False)


def missing_assets(files: tuple[str, ...]) -> list[str]:
    """The vendored files of `files` that were not built (looked up at each request: a build
    while the server runs takes effect at once)."""
    return [f for f in files if not (STUDIO_DIR / VENDOR / f).is_file()]


def not_built_page(page: str, missing: list[str]) -> HTMLResponse:
    """A readable page instead of a blank one when `make studio` has not run (status 503)."""
    items = "".join(f"<li><code>{VENDOR}/{f}</code></li>" for f in missing)
    return HTMLResponse(
        f"<!doctype html><html lang=en><meta charset=utf-8><title>{page}: assets not built</title>"
        f"<body style='font-family:sans-serif;max-width:40em;margin:3em auto'><h1>{page}: assets not built</h1>"
        "<p>The page's files are copied from <code>node_modules</code> at build time and are missing:</p>"
        f"<ul>{items}</ul><p>Run <code>make studio</code> (or <code>make run</code>, which builds them), "
        "then reload. The API itself works: its OpenAPI document is <a href='/openapi.json'>/openapi.json</a>."
        "</p></body></html>", status_code=503)


@router.get("/")
def root():
    return RedirectResponse("/studio", status_code=307)


@router.get("/studio")
def studio():
    missing = missing_assets(STUDIO_FILES)
    return not_built_page("Studio", missing) if missing else FileResponse(STUDIO_DIR / "index.html")


@router.get("/docs")
def docs():
    missing = missing_assets(SWAGGER_FILES)
    if missing:
        return not_built_page("API docs", missing)
    base = f"{ASSETS_URL}/{VENDOR}/swagger-ui"
    return get_swagger_ui_html(openapi_url="/openapi.json", title="Semantic Bodies - API docs",
                               swagger_js_url=f"{base}/swagger-ui-bundle.js", swagger_css_url=f"{base}/swagger-ui.css",
                               swagger_favicon_url=f"{base}/favicon-32x32.png", oauth2_redirect_url=OAUTH2_REDIRECT,
                               swagger_ui_parameters={"validatorUrl": None})  # the default validator is remote


@router.get(OAUTH2_REDIRECT)
def oauth2_redirect():
    return get_swagger_ui_oauth2_redirect_html()


def studio_assets() -> StaticFiles:
    """The page's own files and the vendored ones, to mount at `ASSETS_URL`."""
    return StaticFiles(directory=STUDIO_DIR)


__all__ = ["router", "studio_assets", "ASSETS_URL", "STUDIO_DIR", "STUDIO_FILES", "SWAGGER_FILES", "missing_assets"]
