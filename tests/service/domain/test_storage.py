"""Storage on a local directory and on a real S3 protocol server (moto): the same contract, jobs that
keep nothing on local disk, Range and presigned downloads, deletion, and a store that goes down."""

from __future__ import annotations

import os
import tempfile
import time

import httpx
import pytest

from service.domain.storage import StorageError, StorageUnavailable, open_storage
from service.testing.s3server import s3_server
from service.testing.stack import FAST, auth, make_stack
from tests.service.helpers import assert_problem, post, wait_for

BUCKET = "meshtex-test"


@pytest.fixture(scope="module")
def s3():
    with s3_server(BUCKET) as server:
        yield server


@pytest.fixture(params=["file", "s3"])
def storage(request, tmp_path):
    if request.param == "file":
        return open_storage(f"file://{tmp_path / 'store'}")
    request.getfixturevalue("s3")
    return open_storage(f"s3://{BUCKET}/contract-{os.urandom(4).hex()}", block_size=5 << 20)


def test_every_store_keeps_the_same_contract(storage, tmp_path):
    storage.check()
    big = os.urandom(12 << 20)  # past one 5 MiB part: a multipart upload on S3
    with storage.writer("jobs/a/big.bin") as fh:
        for i in range(0, len(big), 1 << 20):
            fh.write(big[i : i + (1 << 20)])
    info = storage.info("jobs/a/big.bin")
    assert info.size == len(big) and info.etag
    with storage.reader("jobs/a/big.bin") as fh:
        fh.seek(7 << 20)
        assert fh.read(100) == big[7 << 20 : (7 << 20) + 100]
    # a writer whose block fails leaves nothing under its key, even after parts went up
    with pytest.raises(RuntimeError), storage.writer("jobs/a/half.bin") as fh:
        fh.write(big)
        raise RuntimeError("the client went away")
    assert not storage.exists("jobs/a/half.bin")
    src = tmp_path / "src.bin"
    src.write_bytes(b"hello")
    storage.put_file("jobs/b/in.bin", src)
    storage.get_file("jobs/b/in.bin", tmp_path / "back.bin")
    assert (tmp_path / "back.bin").read_bytes() == b"hello"
    storage.put_bytes("jobs/b/in.bin", b"changed")
    assert storage.info("jobs/b/in.bin").size == 7
    assert storage.children("jobs") == ["jobs/a", "jobs/b"]
    storage.delete_prefix("jobs/a")
    assert storage.children("jobs") == ["jobs/b"] and not storage.exists("jobs/a/big.bin")
    with pytest.raises(StorageError):
        storage.info("jobs/a/big.bin")
    for bad in ("../x", "/abs", "a//b", ""):
        with pytest.raises(StorageError):
            storage.exists(bad)


def _spools() -> set[str]:
    return {n for n in os.listdir(tempfile.gettempdir()) if n.startswith("meshtex-upload-")}


@pytest.fixture
def s3_stack(s3, tmp_path):
    stack = make_stack(tmp_path, storage_url=f"s3://{BUCKET}/jobs-{os.urandom(4).hex()}", storage_retry_s=0.2)
    yield stack
    stack.close()


def test_a_job_on_s3_keeps_nothing_on_local_disk_and_serves_ranges(s3_stack, glb, tmp_path):
    stack = s3_stack
    spools = _spools()
    stack.start_worker()
    done = wait_for(stack.client, post(stack.client, glb, {"prompt": "a donut", **FAST}).json()["id"])
    assert done["status"] == "succeeded", done
    assert not (tmp_path / "data").exists() and _spools() == spools
    storage = stack.app.state.storage
    assert storage.exists(f"jobs/{done['id']}/input/mesh.glb")
    url = done["artifacts"]["model.glb"]
    full = stack.client.get(url, headers=auth("alice"))
    assert full.status_code == 200 and full.headers["etag"] and full.content[:4] == b"glTF"
    part = stack.client.get(url, headers={**auth("alice"), "Range": "bytes=4-11"})
    assert part.status_code == 206 and part.content == full.content[4:12]
    assert part.headers["content-range"] == f"bytes 4-11/{len(full.content)}"
    tail = stack.client.get(url, headers={**auth("alice"), "Range": "bytes=-6"})
    assert tail.content == full.content[-6:]
    assert_problem(
        stack.client.get(url, headers={**auth("alice"), "Range": "bytes=99999999-"}),
        416,
        "range_not_satisfiable",
    )
    again = stack.client.get(url, headers={**auth("alice"), "If-None-Match": full.headers["etag"]})
    assert again.status_code == 304
    # deleting the job removes its objects
    assert stack.client.delete(f"/v1/jobs/{done['id']}", headers=auth("alice")).status_code == 204
    assert f"jobs/{done['id']}" not in storage.children("jobs")


def test_artifacts_can_be_a_redirect_to_a_presigned_url(s3, glb, tmp_path):
    stack = make_stack(tmp_path, storage_url=f"s3://{BUCKET}/redirect", artifact_redirect=True)
    try:
        stack.start_worker()
        done = wait_for(stack.client, post(stack.client, glb, {"prompt": "x", **FAST}).json()["id"])
        resp = stack.client.get(
            done["artifacts"]["texture.png"], headers=auth("alice"), follow_redirects=False
        )
        assert resp.status_code == 307
        location = resp.headers["location"]
        assert location.startswith(s3.endpoint) and "Signature" in location
        direct = httpx.get(location)
        assert direct.status_code == 200 and direct.content[:8] == b"\x89PNG\r\n\x1a\n"
    finally:
        stack.close()


def test_orphaned_objects_are_swept_and_live_ones_kept(s3_stack, glb):
    from service.domain.queue import sweep_orphans

    stack = s3_stack
    storage, store = stack.app.state.storage, stack.app.state.store
    job = post(stack.client, glb, {"prompt": "kept", **FAST}).json()
    storage.put_bytes("jobs/gone-job/input/mesh.glb", b"x")  # a record that expired
    store.mark_upload("in-flight")
    storage.put_bytes("jobs/in-flight/input/mesh.glb", b"x")
    assert sweep_orphans(store, storage, min_age_s=0) == 1  # fresh objects: no margin here
    assert storage.children("jobs") == sorted([f"jobs/{job['id']}", "jobs/in-flight"])


@pytest.mark.slow  # >= 10 s: the full tier
def test_a_store_that_goes_down_gives_503_and_loses_no_job(s3, s3_stack, glb):
    stack = s3_stack
    job = post(stack.client, glb, {"prompt": "patient", **FAST}).json()
    s3.stop()
    try:
        ready = stack.client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["checks"]["storage"].startswith("unavailable")
        resp = post(stack.client, glb, {"prompt": "refused", **FAST})
        body = assert_problem(resp, 503, "storage_unavailable")
        assert resp.headers["retry-after"] and s3.endpoint not in body["detail"]
        stack.start_worker(wait=False)
        deadline = time.time() + 120  # the worker meets the outage and puts the job back
        while time.time() < deadline:
            rec = stack.client.get(f"/v1/jobs/{job['id']}", headers=auth("alice")).json()
            if rec["attempts"] >= 1 and rec["status"] == "queued":
                break
            time.sleep(0.1)
        assert rec["status"] == "queued" and rec["attempts"] >= 1, rec
    finally:
        s3.start()
    done = wait_for(stack.client, job["id"], timeout=180)
    assert done["status"] == "succeeded", done
    assert done["attempts"] >= 2


def test_a_store_that_cannot_be_reached_is_a_clear_error(monkeypatch):
    from service.testing.harness import free_port

    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{free_port()}")  # nothing listens there
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "k")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "s")
    with pytest.raises(StorageUnavailable, match="s3://meshtex-test/x"):
        open_storage(f"s3://{BUCKET}/x").check()
    with pytest.raises(StorageError, match="file://DIR or s3://BUCKET"):
        open_storage("ftp://somewhere")


def test_an_api_on_a_missing_bucket_starts_but_is_not_ready_and_says_why(s3, tmp_path, caplog):
    with pytest.raises(StorageUnavailable, match="no-such-bucket"):
        open_storage("s3://no-such-bucket/x").check()
    stack = make_stack(tmp_path, storage_url="s3://no-such-bucket/jobs")
    try:
        ready = stack.client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["checks"]["storage"].startswith("unavailable")
        assert any("MESHTEX_STORAGE_URL" in r.getMessage() for r in caplog.records)
    finally:
        stack.close()


def test_with_redirects_the_dashboards_csp_allows_the_stores_origin(s3, tmp_path):
    stack = make_stack(tmp_path, storage_url=f"s3://{BUCKET}/csp", artifact_redirect=True)
    try:
        csp = stack.client.get("/").headers["content-security-policy"]
        origin = s3.endpoint.rstrip("/")
        connect = next(d for d in csp.split(";") if d.strip().startswith("connect-src"))
        img = next(d for d in csp.split(";") if d.strip().startswith("img-src"))
        assert origin in connect.split() and origin in img.split(), csp
    finally:
        stack.close()
    plain = make_stack(tmp_path / "plain", storage_url=f"s3://{BUCKET}/csp")
    try:
        assert s3.endpoint.rstrip("/") not in plain.client.get("/").headers["content-security-policy"]
    finally:
        plain.close()
