"""The service's own routes: health, readiness, and the published spec in step with the app."""

from __future__ import annotations

from pathlib import Path


def test_health_readiness_and_openapi_in_sync(stack):
    from service.api.openapi import openapi_yaml

    assert stack.client.get("/healthz").json()["status"] == "ok"
    ready = stack.client.get("/readyz")
    assert ready.status_code == 503 and "0 live" in ready.json()["checks"]["workers"]  # no worker yet
    on_disk = (Path(__file__).resolve().parents[4] / "openapi.yaml").read_text()
    assert on_disk == openapi_yaml(), "openapi.yaml is stale: run `meshtex openapi > openapi.yaml`"


def test_models_list_the_registry_with_capabilities(stack):
    from engine.registry import BACKENDS
    from service.testing.stack import auth

    items = stack.client.get("/v1/models", headers=auth("alice")).json()["items"]
    assert [m["name"] for m in items] == list(BACKENDS)
    for m in items:
        spec = BACKENDS[m["name"]]
        assert m["description"] == spec.description and m["capabilities"] == sorted(spec.capabilities)
        assert m["available"] is False and m["detail"] == "no live worker"
