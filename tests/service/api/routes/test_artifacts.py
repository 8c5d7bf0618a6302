"""GET /v1/jobs/{id}/artifacts/{name}: ETag and If-None-Match (weak comparison), Range (bytes only;
other units ignored) and If-Range."""

from __future__ import annotations

import re

import pytest

from service.testing.stack import FAST, auth
from tests.service.helpers import post

TRIANGLE = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
BODY = bytes(range(256)) * 4  # 1024 bytes


@pytest.fixture
def artifact(stack) -> tuple[str, str]:
    """A queued job given one stored artifact, texture.png: (its URL, its ETag)."""
    job = post(stack.client, TRIANGLE, {"prompt": "x", **FAST}, name="m.obj")
    assert job.status_code == 202, job.text
    job_id = job.json()["id"]
    stack.app.state.storage.put_bytes(f"jobs/{job_id}/out/texture.png", BODY)
    assert stack.app.state.store.update(job_id, artifacts=["texture.png"])
    url = f"/v1/jobs/{job_id}/artifacts/texture.png"
    whole = stack.client.get(url, headers=auth("alice"))
    assert whole.status_code == 200 and whole.content == BODY
    etag = whole.headers["etag"]
    assert re.fullmatch(r'"[^"]+"', etag)
    return url, etag


def get(stack, url: str, **headers: str):
    return stack.client.get(url, headers={**auth("alice"), **headers})


def test_if_none_match_compares_weakly(stack, artifact):
    url, etag = artifact
    for header in (etag, f"W/{etag}", f'"other", W/{etag}', "*", f' {etag} , "x"'):
        resp = get(stack, url, **{"If-None-Match": header})
        assert resp.status_code == 304, header
        assert resp.headers["etag"] == etag and resp.content == b""
    for header in ('"other"', 'W/"other"', etag[:-2] + '"'):
        assert get(stack, url, **{"If-None-Match": header}).status_code == 200, header


def test_an_unknown_range_unit_is_ignored(stack, artifact):
    url, _ = artifact
    for header in ("items=0-1", "none", "pages=1-2, bytes=0-1"):
        resp = get(stack, url, Range=header)
        assert resp.status_code == 200, header
        assert resp.content == BODY and "content-range" not in resp.headers


def test_byte_ranges_still_answer_206_or_416(stack, artifact):
    url, etag = artifact
    for header, want in (("bytes=0-7", BODY[:8]), ("Bytes=-4", BODY[-4:]), ("bytes=1020-", BODY[1020:])):
        resp = get(stack, url, Range=header)
        assert resp.status_code == 206 and resp.content == want, header
        assert resp.headers["content-range"].startswith("bytes ")
    for header in ("bytes=2000-", "bytes=5-2", "bytes=", "bytes=x-y"):
        resp = get(stack, url, Range=header)
        assert resp.status_code == 416, header
        assert resp.headers["content-range"] == f"bytes */{len(BODY)}"
    # If-Range with another (or a weak) tag: the whole body, not the range
    assert get(stack, url, Range="bytes=0-7", **{"If-Range": '"stale"'}).status_code == 200
    assert get(stack, url, Range="bytes=0-7", **{"If-Range": f"W/{etag}"}).status_code == 200
    assert get(stack, url, Range="bytes=0-7", **{"If-Range": etag}).status_code == 206


def test_head_answers_the_size_etag_and_type_without_a_body(stack, artifact):
    url, etag = artifact
    resp = stack.client.head(url, headers=auth("alice"))
    assert resp.status_code == 200 and resp.content == b""
    assert resp.headers["content-length"] == str(len(BODY))
    assert resp.headers["etag"] == etag and resp.headers["content-type"] == "image/png"
    assert stack.client.head(url, headers={**auth("alice"), "If-None-Match": etag}).status_code == 304
    assert (
        stack.client.head(url.replace("texture.png", "model.glb"), headers=auth("alice")).status_code == 404
    )
