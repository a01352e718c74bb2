"""The studio and docs routes without a browser: local asset URLs only, and a readable page (not a
blank one) when the vendored assets were not built."""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.testclient import TestClient

from service.api.routers import studio


def _client() -> TestClient:
    app = FastAPI(docs_url=None, redoc_url=None)
    app.include_router(studio.router)
    app.mount(studio.ASSETS_URL, studio.studio_assets())
    return TestClient(app)


def test_root_lands_on_the_studio_and_the_docs_use_local_assets():
    client = _client()
    r = client.get("/", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/studio"
    if studio.missing_assets(studio.SWAGGER_FILES + studio.STUDIO_FILES):
        return  # not built here: the next test covers that page
    docs = client.get("/docs").text
    assert "/studio/assets/vendor/swagger-ui/swagger-ui-bundle.js" in docs and "cdn" not in docs
    assert "https://" not in client.get("/studio").text
    assert client.get("/studio/assets/vendor/three/three.module.min.js").status_code == 200


def test_unbuilt_assets_give_a_page_saying_what_to_run(tmp_path, monkeypatch):
    monkeypatch.setattr(studio, "STUDIO_DIR", tmp_path)
    client = _client()
    for path in ("/docs", "/studio"):
        r = client.get(path)
        assert r.status_code == 503 and "make studio" in r.text and "/openapi.json" in r.text
