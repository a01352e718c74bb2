"""`openapi.yaml` is what the app serves at /openapi.json (regenerate: `python tools/export_openapi.py`)."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import httpx
import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))

import export_openapi  # noqa: E402
from service.api.app import create_app  # noqa: E402
from service.api.body_service import BodyService  # noqa: E402
from service.settings import Settings  # noqa: E402


def _served(app) -> dict:
    """GET /openapi.json from the app, in-process."""

    async def go():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as c:
            return await c.get("/openapi.json")

    r = asyncio.run(go())
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    return r.json()


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> dict:
    settings = Settings(data=tmp_path_factory.mktemp("data"))
    return _served(create_app(settings, bodies=BodyService(None)))  # no model: the document does not depend on one


def test_file_matches_served_document(served):
    on_disk = yaml.safe_load((REPO / "openapi.yaml").read_text())
    assert on_disk == served, "openapi.yaml is stale: run `python tools/export_openapi.py`"
    assert (REPO / "openapi.yaml").read_text() == export_openapi.render(), "openapi.yaml is not the exporter's output"


def resolved(document: dict, item: dict) -> dict:
    """`item`, or what its local `$ref` points to."""
    ref = item.get("$ref")
    if ref is None:
        return item
    node = document
    for part in ref.removeprefix("#/").split("/"):
        node = node[part]
    return node


def test_document_independent_of_model(served, small_model_dir, tmp_path):
    app = create_app(Settings(model=small_model_dir, data=tmp_path))
    app.state.bodies.load()
    assert app.state.bodies.model is not None
    assert _served(app) == served


def test_every_route_documented_with_examples(served):
    paths = served["paths"]
    assert set(paths) == {"/healthz", "/readyz", "/metrics", "/model", "/bodies", "/bodies:batch", "/bodies/{body_id}",
                          "/bodies/{body_id}.glb", "/bodies/{body_id}/animations", "/jobs/{job_id}",
                          "/animations/{anim_id}.glb", "/animations/{anim_id}.npz", "/clips", "/clips/{clip_id}.bvh",
                          "/rigs", "/rigs/{rig_id}.glb", "/rigs/{rig_id}/animations"}
    schemas = served["components"]["schemas"]

    def has_example(content: dict) -> bool:
        for media in content.values():
            if "example" in media or "examples" in media:
                return True
            ref = media.get("schema", {}).get("$ref", "")
            if ref and "examples" in schemas[ref.rsplit("/", 1)[-1]]:
                return True
        return False

    for path, item in paths.items():
        for method, op in item.items():
            ok = {c: r for c, r in op["responses"].items() if c.startswith("2") and c != "204"}  # 204: no body
            assert not ok and "204" in op["responses"] or any(has_example(r.get("content", {})) or "format" in str(r) for r in ok.values()), (method, path)
            for code, response in op["responses"].items():
                response = resolved(served, response)
                if int(code) >= 400:
                    assert list(response["content"]) == ["application/problem+json"], (method, path, code)
                    assert has_example(response["content"])
    body = paths["/bodies"]["post"]["requestBody"]["content"]["application/json"]
    assert body["examples"] and "examples" in schemas["BodyRequest"]
    description = schemas["BodyRequest"]["properties"]["measurements"]["description"]
    assert "cm" in description and "kg" in description
    assert set(paths["/bodies"]["post"]["responses"]) >= {"200", "201", "406", "413", "415", "422"}


def test_key_security_documented_on_every_operation_but_the_probes(served):
    schemes = served["components"]["securitySchemes"]
    assert {s["type"] for s in schemes.values()} == {"http"} and {s["scheme"] for s in schemes.values()} == {"bearer"}
    for path, item in served["paths"].items():
        for method, op in item.items():
            if path in ("/healthz", "/readyz"):
                assert op["security"] == [] and "401" not in op["responses"], (method, path)
                continue
            assert {"bearerAuth": []} in op["security"], (method, path)
            unauthorized = resolved(served, op["responses"]["401"])
            assert "WWW-Authenticate" in unauthorized["headers"], (method, path)
            assert unauthorized["content"]["application/problem+json"]["example"]["status"] == 401
    assert served["paths"]["/metrics"]["get"]["security"] == [{"metricsKey": []}, {"bearerAuth": []}]
