"""POST /v1/jobs refuses, before anything is queued, what the engine would refuse: its presets filled
and its cross-field checks (:func:`engine.params.texture_params`), the backend's own rules
(:func:`engine.registry.check_backend`). No job runs here."""

from __future__ import annotations

import io
import json

import pytest

from engine.params import TextureFields, texture_params
from engine.registry import BACKENDS, quick_model
from service.domain.queue import rq_queue
from service.domain.schemas import ImagesJobParams, TextureJobParams
from service.testing.stack import FAST, auth

# the reference-painting backend (the oracle) runs one scheduler only
REFERENCE = next(s for s in BACKENDS.values() if s.reference and s.schedulers)
OTHER_SCHEDULER = "euler"


def submit(client, params: dict, data: bytes | None, kind: str = "texture"):
    parts = {"params": (None, json.dumps(params)), "kind": (None, kind)}
    if data is not None:
        parts["file"] = ("mesh.glb", io.BytesIO(data), "application/octet-stream")
    return client.post("/v1/jobs", files=parts, headers=auth("alice"))


def refused(resp, field: str) -> dict:
    """The problem of a 422 ``invalid_params`` whose errors name ``params.<field>``."""
    assert resp.status_code == 422, resp.text
    assert resp.headers["content-type"].startswith("application/problem+json")
    body = resp.json()
    assert body["code"] == "invalid_params" and body["status"] == 422
    assert [e["field"] for e in body["errors"]] == [f"params.{field}"], body
    return body


@pytest.mark.parametrize(
    ("params", "field", "says"),
    [
        ({"model": REFERENCE.name, "scheduler": OTHER_SCHEDULER}, "scheduler", REFERENCE.schedulers[0]),
        ({"model": quick_model(), "resolution": 100}, "resolution", "multiple of 16"),
        ({"model": "auto", "resolution": 100}, "resolution", "multiple of 64"),
    ],
)
def test_a_job_the_worker_would_refuse_is_a_422_and_nothing_is_queued(stack, glb, params, field, says):
    body = refused(submit(stack.client, {"prompt": "x", **FAST, **params}, glb), field)
    assert says in body["errors"][0]["message"]
    store = stack.app.state.store
    assert stack.client.get("/v1/jobs", headers=auth("alice")).json()["items"] == []
    assert store.r.keys(store.k_job("*")) == []  # no record
    assert rq_queue(store.r, stack.settings.queue_name).count == 0  # and nothing queued
    ok = submit(stack.client, {"prompt": "x", **FAST}, glb)  # the same job the engine takes is queued
    assert ok.status_code == 202, ok.text


def test_an_images_job_keeps_its_backend_rules_too(stack):
    body = refused(
        submit(stack.client, {"prompts": ["a"], "resolution": 100}, None, kind="images"), "resolution"
    )
    assert "multiple of 64" in body["errors"][0]["message"]


def test_the_api_model_is_the_engine_model_plus_what_the_service_knows():
    assert set(TextureJobParams.model_fields) - set(TextureFields.model_fields) == {"model"}
    assert issubclass(TextureJobParams, TextureFields)
    job = TextureJobParams(prompt="x", model=quick_model(), quality="draft")
    engine = texture_params(job, job.model)  # presets filled, as the worker builds them
    assert engine.quality == "draft" and engine.steps is not None and engine.resolution is not None
    assert TextureJobParams(prompt="x").quality is None  # unset stays unset: the worker's default
    with pytest.raises(ValueError, match="resolution"):
        ImagesJobParams(prompts=["a"], resolution=100)
