"""The HTTP API over fakeredis: submit, read, list, events, cancel, delete, artifacts, errors, auth."""

from __future__ import annotations

import io
import json
import time

import pytest

from engine.io.samples import torus
from service.testing.stack import FAST, auth
from tests.conftest import texture_artifacts
from tests.service.helpers import assert_problem, post, wait_for, wait_gone
from tests.sse import parse_sse


def test_submit_queues_a_job_with_location(stack, glb):
    resp = post(stack.client, glb, {"prompt": "a donut", **FAST})
    assert resp.status_code == 202, resp.text
    job = resp.json()
    assert resp.headers["location"] == f"/v1/jobs/{job['id']}"
    assert job["status"] == "queued" and job["queue_position"] == 0
    assert job["params"]["prompt"] == "a donut" and job["params"]["guidance_scale"] == 7.5  # defaults filled
    again = stack.client.get(job["links"]["self"], headers=auth("alice")).json()
    assert again["id"] == job["id"]
    second = post(stack.client, glb, {"prompt": "another", **FAST}).json()
    assert second["queue_position"] == 1
    listed = stack.client.get("/v1/jobs", headers=auth("alice")).json()
    assert [j["id"] for j in listed["items"]] == [second["id"], job["id"]]  # newest first


def test_a_texture_far_finer_than_its_views_is_accepted_with_a_warning(stack, glb):
    plain = post(stack.client, glb, {"prompt": "a donut"}).json()
    assert plain["warnings"] == []
    resp = post(stack.client, glb, {"prompt": "a donut", "texture_size": 4096})
    assert resp.status_code == 202, resp.text
    (warning,) = resp.json()["warnings"]
    assert warning["code"] == "texture_size_beyond_views" and warning["suggested_texture_size"] == 2048
    assert warning["bake_and_export_seconds"] > warning["suggested_bake_and_export_seconds"]
    assert warning["bake_bytes"] > 0 and "2048" in warning["message"]
    # it stays on the job for every later reader (the dashboard, the CLI's status)
    again = stack.client.get(resp.json()["links"]["self"], headers=auth("alice")).json()
    assert again["warnings"] == resp.json()["warnings"]


def test_list_filters_and_pages(stack, glb):
    ids = [post(stack.client, glb, {"prompt": f"p{i}", **FAST}).json()["id"] for i in range(3)]
    stack.client.post(f"/v1/jobs/{ids[0]}/cancel", headers=auth("alice"))
    page1 = stack.client.get("/v1/jobs?limit=2", headers=auth("alice")).json()
    assert [j["id"] for j in page1["items"]] == [ids[2], ids[1]] and page1["next_cursor"]
    page2 = stack.client.get(f"/v1/jobs?limit=2&cursor={page1['next_cursor']}", headers=auth("alice")).json()
    assert [j["id"] for j in page2["items"]] == [ids[0]] and page2["next_cursor"] is None
    canceled = stack.client.get("/v1/jobs?status=canceled", headers=auth("alice")).json()
    assert [j["id"] for j in canceled["items"]] == [ids[0]]
    assert_problem(stack.client.get("/v1/jobs?status=done", headers=auth("alice")), 422, "invalid_request")
    assert_problem(stack.client.get("/v1/jobs?cursor=garbage", headers=auth("alice")), 422, "invalid_cursor")


def test_a_job_runs_to_success_with_events_and_artifacts(live, glb):
    client = live.client
    job = post(client, glb, {"prompt": "a donut", **FAST}).json()
    done = wait_for(client, job["id"])
    assert done["status"] == "succeeded", done
    assert done["progress"]["fraction"] == 1.0 and done["started_at"] and done["finished_at"]
    assert set(done["artifacts"]) == texture_artifacts()
    assert done["metrics"]["coverage"] > 0
    glb_resp = client.get(done["artifacts"]["model.glb"], headers=auth("alice"))
    assert glb_resp.status_code == 200 and glb_resp.headers["content-type"] == "model/gltf-binary"
    assert glb_resp.content[:4] == b"glTF"
    etag = glb_resp.headers["etag"]
    assert (
        client.get(
            done["artifacts"]["model.glb"], headers={**auth("alice"), "If-None-Match": etag}
        ).status_code
        == 304
    )
    part = client.get(done["artifacts"]["texture.png"], headers={**auth("alice"), "Range": "bytes=0-7"})
    assert part.status_code == 206 and part.content == b"\x89PNG\r\n\x1a\n"
    manifest = client.get(done["artifacts"]["manifest.json"], headers=auth("alice")).json()
    assert manifest["params"]["steps"] == 3
    # no quality named, the tiny model: the server's default is draft; given values win over it
    assert manifest["params"]["quality"] == "draft" and done["metrics"]["quality"] == "draft"
    assert manifest["params"]["latent_texture_size"] == 128 and done["params"]["latent_texture_size"] is None
    # the event stream, whole, then resumed after an event: no gaps, no duplicates
    events = read_sse(client, done["links"]["events"])
    kinds = [e["event"] for e in events]
    assert kinds[0] == "status" and kinds[-1] == "terminal" and "stage" in kinds and "progress" in kinds
    assert events[-1]["data"]["status"] == "succeeded" and events[-1]["data"]["id"] == job["id"]
    middle = events[len(events) // 2]["id"]
    resumed = read_sse(client, done["links"]["events"], last_event_id=middle)
    assert [e["id"] for e in resumed] == [e["id"] for e in events[len(events) // 2 + 1 :]]
    metrics = client.get("/metrics").text
    assert 'meshtex_jobs{status="succeeded"}' in metrics and "meshtex_stage_seconds_total" in metrics
    models = {
        m["name"]: m["available"] for m in client.get("/v1/models", headers=auth("alice")).json()["items"]
    }
    assert models["tiny"] is True


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_a_job_with_fill_views_shows_the_fill_stage_in_events_eta_metrics_and_manifest(live, glb):
    client = live.client
    params = {"prompt": "a donut", **FAST, "views": 2, "fill_views": 2, "fill_candidates": 16}
    done = wait_for(client, post(client, glb, params).json()["id"])
    assert done["status"] == "succeeded", done
    events = read_sse(client, done["links"]["events"])
    stages = [e["data"]["stage"] for e in events if e["event"] == "stage"]
    assert (
        stages.index("fill") == stages.index("invert") + 1
        and stages.index("bake") == stages.index("fill") + 1
    )
    fill = [e["data"] for e in events if e["event"] == "progress" and e["data"]["stage"] == "fill"]
    assert fill and all(p["eta_s"] is not None for p in fill) and fill[-1]["step"] == fill[-1]["total"]
    before_fill = [e["data"] for e in events if e["event"] == "progress" and e["data"]["stage"] == "invert"]
    assert before_fill[-1]["fraction"] < fill[-1]["fraction"] < 1.0
    metrics = done["metrics"]
    assert metrics["visible_coverage_after_fill"] > metrics["visible_coverage"]
    assert "fill" in metrics["seconds"] and metrics["fill"]["cap"] == 2
    manifest = client.get(done["artifacts"]["manifest.json"], headers=auth("alice")).json()
    views = manifest["fill"]["views"]
    assert 1 <= len(views) <= 2 and all(v["texels_added"] > 0 and len(v["direction"]) == 3 for v in views)


def read_sse(client, url: str, last_event_id: str | None = None) -> list[dict]:
    headers = {**auth("alice"), **({"Last-Event-ID": last_event_id} if last_event_id else {})}
    with client.stream("GET", url, headers=headers) as resp:
        assert resp.headers["content-type"].startswith("text/event-stream")
        return list(parse_sse(resp.iter_lines()))


def test_cancel_queued_never_runs_and_cancel_running_stops(live, glb):
    client = live.client
    with live.hold.holding("diffuse"):  # the running job waits in its diffusion until it is canceled
        running = post(client, glb, {"prompt": "slow", **FAST}).json()
        queued = post(client, glb, {"prompt": "waiting", **FAST}).json()
        wait_for(client, running["id"], statuses=("running",), stage="diffuse")
        stopped_queued = client.post(f"/v1/jobs/{queued['id']}/cancel", headers=auth("alice")).json()
        assert stopped_queued["status"] == "canceled"
        asked = client.post(f"/v1/jobs/{running['id']}/cancel", headers=auth("alice"))
        assert asked.status_code == 202 and asked.json()["cancel_requested"] is True, asked.text
        assert asked.json()["status"] == "running"  # it ends at its next step, held here
        final = wait_for(client, running["id"])
    assert final["status"] == "canceled" and final["error"]["code"] == "canceled"
    time.sleep(0.5)
    after = client.get(f"/v1/jobs/{queued['id']}", headers=auth("alice")).json()
    assert after["status"] == "canceled" and after["started_at"] is None and after["artifacts"] == {}
    # a canceled job keeps no upload: it would only fill the store (the API drops a queued job's at
    # once; the worker a running job's, after it has ended the record)
    assert not (live.settings.storage_root / "jobs" / queued["id"] / "input").exists()
    wait_gone(live.settings.storage_root / "jobs" / running["id"] / "input")
    # cancelling a finished job is a no-op, and says so with a 200
    again = client.post(f"/v1/jobs/{queued['id']}/cancel", headers=auth("alice"))
    assert again.status_code == 200 and again.json()["status"] == "canceled"


def test_a_failing_job_ends_failed_with_a_code(live):
    # a mesh without UVs with uv=keep: valid upload, fails in the engine with a stable code
    obj = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"
    job = post(live.client, obj, {"prompt": "x", **FAST, "uv": "keep"}, name="t.obj").json()
    final = wait_for(live.client, job["id"])
    assert final["status"] == "failed" and final["error"]["code"] == "no_uv"
    # its upload went (the worker drops it once the record has ended: wait_gone)
    wait_gone(live.settings.storage_root / "jobs" / job["id"] / "input")


def test_delete_removes_record_and_artifacts(stack, glb):
    job = post(stack.client, glb, {"prompt": "x", **FAST}).json()
    folder = stack.settings.storage_root / "jobs" / job["id"]
    assert folder.is_dir()
    assert stack.client.delete(f"/v1/jobs/{job['id']}", headers=auth("alice")).status_code == 204
    assert_problem(stack.client.get(f"/v1/jobs/{job['id']}", headers=auth("alice")), 404, "job_not_found")
    assert not folder.exists()


@pytest.mark.parametrize(
    ("data", "params", "status", "code"),
    [
        (b"", {"prompt": "x"}, 422, "no_faces"),
        (b"\x00\x01garbage" * 50, {"prompt": "x"}, 415, "unsupported_media_type"),
        (b"glTF\x02\x00\x00\x00\xff\xff\x00\x00truncated", {"prompt": "x"}, 422, "parse_error"),
        (b"v 0 0 0\nv 1 1 1\nv 2 2 2\nf 1 2 3\n", {"prompt": "x"}, 422, "zero_area"),
        (None, {"prompt": "x"}, 422, "invalid_request"),
        ("glb", {"prompt": "x", "steps": "many"}, 422, "invalid_params"),
        ("glb", {"prompt": "x", "steps": 0}, 422, "invalid_params"),
        ("glb", {"prompt": "x", "guidance_scale": 51}, 422, "invalid_params"),
        ("glb", {"prompt": "x", "colour": "red"}, 422, "invalid_params"),
        ("glb", {"prompt": ""}, 422, "invalid_params"),
        ("glb", None, 422, "invalid_request"),
    ],
)
def test_bad_input_is_a_4xx_problem(stack, glb, data, params, status, code):
    body = assert_problem(post(stack.client, glb if data == "glb" else data, params), status, code)
    if code == "invalid_params":  # each error names the parameter, as the dashboard shows it
        named = (set(params) - {"prompt"}) or {"prompt"}
        assert body["errors"] and {e["field"] for e in body["errors"]} == {f"params.{n}" for n in named}
    assert stack.client.get("/healthz").status_code == 200


def test_a_draco_compressed_glb_is_refused_with_its_extension_named(stack):
    from tests.engine.meshfiles import glb_with

    ext = "KHR_draco_mesh_compression"
    data = glb_with({"extensionsUsed": [ext], "extensionsRequired": [ext]}, torus(segments=8, rings=4))
    body = assert_problem(post(stack.client, data, {"prompt": "x"}), 422, "unsupported_extension")
    assert ext in body["detail"]


def test_oversized_upload_is_413_and_nothing_is_kept(tmp_path, glb):
    from service.testing.stack import make_stack

    s = make_stack(tmp_path, max_upload_bytes=2048)
    try:
        assert_problem(post(s.client, glb, {"prompt": "x"}), 413, "file_too_large")
        jobs = s.settings.storage_root / "jobs"
        assert not jobs.exists() or not any(jobs.iterdir())
    finally:
        s.close()


def test_bad_ids_and_artifact_names(stack, glb):
    assert_problem(stack.client.get("/v1/jobs/not-a-uuid", headers=auth("alice")), 422, "invalid_job_id")
    job = post(stack.client, glb, {"prompt": "x", **FAST}).json()
    for name in ("secret.txt", "model.glb", ".env", "..model.glb"):
        resp = stack.client.get(f"/v1/jobs/{job['id']}/artifacts/{name}", headers=auth("alice"))
        assert resp.status_code == 404 and resp.json()["code"] == "artifact_not_found"
    for path in ("../../../etc/passwd", "..%2F..%2Fetc%2Fpasswd", "%2Fetc%2Fpasswd"):
        resp = stack.client.get(f"/v1/jobs/{job['id']}/artifacts/{path}", headers=auth("alice"))
        assert resp.status_code == 404 and resp.headers["content-type"].startswith("application/problem+json")
    assert (
        stack.client.get(
            f"/v1/jobs/{job['id']}/events", headers={**auth("alice"), "Last-Event-ID": "x"}
        ).status_code
        == 422
    )


def test_idempotency_key_replays_or_refuses(stack, glb):
    first = post(stack.client, glb, {"prompt": "x", **FAST}, headers={"Idempotency-Key": "k1"})
    again = post(stack.client, glb, {"prompt": "x", **FAST}, headers={"Idempotency-Key": "k1"})
    assert first.status_code == again.status_code == 202
    assert again.json()["id"] == first.json()["id"] and again.headers["idempotent-replayed"] == "true"
    assert len(stack.client.get("/v1/jobs", headers=auth("alice")).json()["items"]) == 1
    other = post(stack.client, glb, {"prompt": "y", **FAST}, headers={"Idempotency-Key": "k1"})
    assert_problem(other, 422, "idempotency_key_reused")


def test_keys_own_their_jobs(stack, glb):
    assert_problem(stack.client.get("/v1/jobs"), 401, "unauthorized")
    assert_problem(stack.client.get("/v1/jobs", headers={"X-API-Key": "wrong"}), 401, "unauthorized")
    job = post(stack.client, glb, {"prompt": "x", **FAST}).json()
    assert_problem(stack.client.get(f"/v1/jobs/{job['id']}", headers=auth("bob")), 404, "job_not_found")
    assert stack.client.get("/v1/jobs", headers=auth("bob")).json()["items"] == []
    assert_problem(
        stack.client.post(f"/v1/jobs/{job['id']}/cancel", headers=auth("bob")), 404, "job_not_found"
    )
    assert stack.client.get(f"/v1/jobs/{job['id']}", headers=auth("root")).status_code == 200  # admin
    assert (
        stack.client.get(f"/v1/jobs/{job['id']}", headers={"X-API-Key": "alice-key-123"}).status_code == 200
    )


def test_active_job_cap_and_rate_limit(tmp_path, glb):
    from service.testing.stack import make_stack

    s = make_stack(tmp_path, max_active_jobs_per_key=2, rate_limit_per_minute=4)
    try:
        for _ in range(2):
            assert post(s.client, glb, {"prompt": "x", **FAST}).status_code == 202
        assert_problem(post(s.client, glb, {"prompt": "x", **FAST}), 429, "too_many_active_jobs")
        assert post(s.client, glb, {"prompt": "x", **FAST}, who="bob").status_code == 202  # per key
        post(s.client, glb, {"prompt": "x", **FAST})
        limited = post(s.client, glb, {"prompt": "x", **FAST})
        assert_problem(limited, 429, "rate_limited")
        assert int(limited.headers["retry-after"]) >= 1
    finally:
        s.close()


def test_webhook_urls_to_internal_addresses_are_refused(stack, glb):
    for url in (
        "http://127.0.0.1:9/hook",
        "http://10.0.0.5/hook",
        "http://169.254.169.254/latest",
        "ftp://x.org/",
    ):
        body = assert_problem(
            post(stack.client, glb, {"prompt": "x", **FAST}, webhook_url=url), 422, "webhook_url_forbidden"
        )
        assert body["errors"][0]["field"] == "webhook_url"


def test_a_body_that_is_not_multipart_is_400(stack):
    resp = stack.client.post(
        "/v1/jobs", content=b'{"prompt": "x"}', headers={**auth("alice"), "Content-Type": "application/json"}
    )
    assert_problem(resp, 400, "bad_upload")


def test_shutdown_requeues_the_running_job_and_a_new_worker_finishes_it(tmp_path, glb):
    from service.testing.stack import make_stack
    from worker import context

    s = make_stack(tmp_path)
    try:
        s.start_worker()
        s.hold.on("diffuse")
        job = post(s.client, glb, {"prompt": "slow", **FAST}).json()
        wait_for(s.client, job["id"], statuses=("running",), stage="diffuse")
        (ctx,) = [
            c
            for c in context.contexts()
            if c.store.r.connection_pool is not None
            and c.name in {w["name"] for w in s.app.state.store.live_workers()}
        ]
        ctx.shutdown_deadline = time.time() - 1  # the grace period is over
        s.stop.set()
        s.worker.join(timeout=60)
        requeued = s.client.get(f"/v1/jobs/{job['id']}", headers=auth("alice")).json()
        assert requeued["status"] == "queued" and requeued["attempts"] == 0
        s.hold.off()
        s.stop = None
        s.start_worker()
        final = wait_for(s.client, job["id"], timeout=300)
        assert final["status"] == "succeeded" and final["attempts"] == 1
    finally:
        s.close()


def test_job_timeout_fails_the_job_with_a_code(tmp_path, glb):
    from service.testing.stack import make_stack

    s = make_stack(tmp_path, job_timeout_s=1)
    try:
        s.start_worker()
        s.hold.on("diffuse")  # held past its time limit
        job = post(s.client, glb, {"prompt": "slow", **FAST}).json()
        final = wait_for(s.client, job["id"], timeout=120)
        assert final["status"] == "failed" and final["error"]["code"] == "job_timeout"
    finally:
        s.close()


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_webhook_arrives_signed_when_the_job_ends(tmp_path, glb):
    import threading
    from http.server import BaseHTTPRequestHandler, HTTPServer

    from service.domain.webhooks import verify
    from service.testing.stack import make_stack

    received = []

    class Hook(BaseHTTPRequestHandler):
        def do_POST(self):
            body = self.rfile.read(int(self.headers["content-length"]))
            received.append(({k.lower(): v for k, v in self.headers.items()}, body))
            self.send_response(204)
            self.end_headers()

        def log_message(self, *args):
            pass

    server = HTTPServer(("127.0.0.1", 0), Hook)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    secret = "whsec_dGVzdC1zZWNyZXQtZm9yLXdlYmhvb2tz"
    s = make_stack(tmp_path, webhook_allow_hosts="127.0.0.1", webhook_secret=secret)
    try:
        s.start_worker()
        url = f"http://127.0.0.1:{server.server_port}/hook"
        job = post(
            s.client, glb, {"prompt": "x", **FAST}, webhook_url=url, webhook_events="status,terminal"
        ).json()
        wait_for(s.client, job["id"])
        deadline = time.time() + 30
        while time.time() < deadline and not any(b'"job.terminal"' in b for _, b in received):
            time.sleep(0.1)
        kinds = [json.loads(b)["type"] for _, b in received]
        assert "job.status" in kinds and "job.terminal" in kinds
        headers, body = next((h, b) for h, b in received if b'"job.terminal"' in b)
        assert verify(secret, headers, body)
        assert json.loads(body)["data"]["status"] == "succeeded"
    finally:
        s.close()
        server.shutdown()


def test_images_jobs_with_a_center_crop_or_an_uploaded_mask(live):
    from PIL import Image

    client = live.client
    params = {
        "prompts": ["a jungle", "gears"],
        "model": "tiny",
        "steps": 3,
        "resolution": 128,
        "center_crop": 64,
    }
    job = post(client, None, params, kind="images").json()
    done = wait_for(client, job["id"])
    assert done["status"] == "succeeded" and set(done["artifacts"]) == {"grid.png", "manifest.json"}
    grid = Image.open(io.BytesIO(client.get(done["artifacts"]["grid.png"], headers=auth("alice")).content))
    assert grid.width > 2 * 128
    manifest = client.get(done["artifacts"]["manifest.json"], headers=auth("alice")).json()
    # Alg. 1 runs on the text-to-image model: 4 latent channels in, no depth
    assert manifest["model"]["backend"] == "tiny-t2i" and manifest["warnings"] == []
    mask = io.BytesIO()
    Image.new("L", (128, 128), 255).save(mask, format="PNG")
    masked = post(
        client, mask.getvalue(), {**params, "center_crop": None}, name="mask.png", kind="images"
    ).json()
    assert wait_for(client, masked["id"])["status"] == "succeeded"
    bad = post(client, b"not an image at all", params, name="mask.png", kind="images")
    assert_problem(bad, 415, "unsupported_media_type")
    assert_problem(post(client, None, {"prompts": []}, kind="images"), 422, "invalid_params")


def test_the_fast_job_view_equals_the_validated_model(live, glb):
    from service.api.deps import to_public
    from service.domain.jobview import public_dict

    job = post(live.client, glb, {"prompt": "x", **FAST}).json()
    done = wait_for(live.client, job["id"])
    rec = live.app.state.store.get(job["id"])
    assert json.loads(json.dumps(public_dict(rec, None))) == to_public(rec).model_dump(mode="json")
    assert done == to_public(rec).model_dump(mode="json")


def test_review_edge_cases_are_4xx_not_500(stack, glb):
    for url in ("http://example.com:99999/x", "http://[::1/x", "http://100.100.100.200/latest"):
        resp = post(stack.client, glb, {"prompt": "x", **FAST}, webhook_url=url)
        assert_problem(resp, 422, "webhook_url_forbidden")
    assert_problem(stack.client.get("/v1/jobs?cursor=nan:x", headers=auth("alice")), 422, "invalid_cursor")
    fake = "1.5:5b0f1c3e-0000-4000-8000-000000000001"
    assert stack.client.get(f"/v1/jobs?cursor={fake}", headers=auth("alice")).status_code == 200
    many = {f"f{i}": (None, "x") for i in range(20)}
    assert_problem(stack.client.post("/v1/jobs", files=many, headers=auth("alice")), 400, "bad_upload")
    two = {"params": (None, json.dumps({"prompt": "x"})), "file": ("a.glb", glb), "other": ("b.glb", glb)}
    assert_problem(stack.client.post("/v1/jobs", files=two, headers=auth("alice")), 400, "bad_upload")
    # a zip whose member fails its CRC check
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        zf.writestr("m.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    data = bytearray(buf.getvalue())
    data[data.index(b"v 0 0 0")] ^= 0x01
    assert_problem(post(stack.client, bytes(data), {"prompt": "x"}, name="b.zip"), 422, "parse_error")
    # a shared square wider than the image shares all of it
    crop = {"prompts": ["a"], "model": "tiny", "resolution": 128, "center_crop": 256}
    assert post(stack.client, None, crop, kind="images").status_code == 202
    # a mesh is no part of an images job, and an images job's mask has its own part
    mesh_part = post(stack.client, b"v 0 0 0\n", crop, name="m.obj", part="file", kind="images")
    assert_problem(mesh_part, 422, "invalid_request")


def test_pages_go_on_when_the_cursor_job_is_gone(stack, glb):
    ids = [post(stack.client, glb, {"prompt": f"p{i}", **FAST}).json()["id"] for i in range(4)]
    for job_id in ids:
        stack.client.post(f"/v1/jobs/{job_id}/cancel", headers=auth("alice"))
    page1 = stack.client.get("/v1/jobs?limit=2", headers=auth("alice")).json()
    assert [j["id"] for j in page1["items"]] == [ids[3], ids[2]]
    stack.client.delete(f"/v1/jobs/{ids[2]}", headers=auth("alice"))
    page2 = stack.client.get(f"/v1/jobs?limit=2&cursor={page1['next_cursor']}", headers=auth("alice")).json()
    assert [j["id"] for j in page2["items"]] == [ids[1], ids[0]]


def test_idempotent_replay_keeps_no_second_upload(stack, glb):
    headers = {"Idempotency-Key": "same"}
    first = post(stack.client, glb, {"prompt": "x", **FAST}, headers=headers).json()
    post(stack.client, glb, {"prompt": "x", **FAST}, headers=headers)
    jobs = stack.settings.storage_root / "jobs"
    assert sorted(p.name for p in jobs.iterdir()) == [first["id"]]


def test_deleting_a_running_job_stops_it_and_leaves_nothing(live, glb):
    client = live.client
    with live.hold.holding("diffuse"):
        job = post(client, glb, {"prompt": "slow", **FAST}).json()
        wait_for(client, job["id"], statuses=("running",), stage="diffuse")
        assert client.delete(f"/v1/jobs/{job['id']}", headers=auth("alice")).status_code == 204
        time.sleep(1.0)
    store = live.app.state.store
    assert not store.r.exists(store.k_job(job["id"]))  # no record brought back by a progress write
    assert not (live.settings.storage_root / "jobs" / job["id"]).exists()
    assert_problem(client.get(f"/v1/jobs/{job['id']}", headers=auth("root")), 404, "job_not_found")
    # the worker is free again
    assert (
        wait_for(client, post(client, glb, {"prompt": "next", **FAST}).json()["id"])["status"] == "succeeded"
    )


def test_each_job_gets_the_scheduler_it_asked_for(live, glb):
    job = post(live.client, glb, {"prompt": "x", **FAST, "scheduler": "euler", "background": "fixed"}).json()
    done = wait_for(live.client, job["id"])
    assert done["status"] == "succeeded", done
    manifest = live.client.get(done["artifacts"]["manifest.json"], headers=auth("alice")).json()
    assert manifest["params"]["scheduler"] == "euler"
    # a scheduler the backend does not run is refused at submit (test_jobs_params.py)
    oracle = post(live.client, glb, {"prompt": "x", **FAST, "model": "oracle", "scheduler": "euler"})
    assert assert_problem(oracle, 422, "invalid_params")["errors"][0]["field"] == "params.scheduler"


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_a_glb_scene_job_returns_the_scene_with_new_base_colours(live, tmp_path):
    from engine.io.scene import glb_parts
    from tests.engine.scenes import write_scene_glb

    data = write_scene_glb(tmp_path / "scene.glb").read_bytes()
    job = post(live.client, data, {"prompt": "a toy truck", **FAST, "uv": "keep"}, name="scene.glb").json()
    done = wait_for(live.client, job["id"])
    assert done["status"] == "succeeded", done
    assert [m["name"] for m in done["metrics"]["materials"]] == ["paint", "rubber"]
    assert all(m["textured"] for m in done["metrics"]["materials"])
    out = live.client.get(done["artifacts"]["model.glb"], headers=auth("alice")).content
    doc_in, doc_out = json.loads(glb_parts(data)[0]), json.loads(glb_parts(out)[0])
    assert doc_out["nodes"] == doc_in["nodes"] and doc_out["meshes"] == doc_in["meshes"]
    # the two new base colours replace the old ones, which nothing uses any more (so they are gone)
    names = [image.get("name") for image in doc_out["images"]]
    assert {"texture_paint.png", "texture_rubber.png"} <= set(names) and len(names) == len(doc_in["images"])


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_outputs_choose_the_formats_and_the_job_lists_only_what_was_written(live, tmp_path):
    from tests.engine.scenes import write_scene_glb

    data = write_scene_glb(tmp_path / "scene.glb", wheel_uv=False).read_bytes()
    params = {"prompt": "a toy truck", **FAST, "outputs": ["glb", "usdz"]}
    done = wait_for(live.client, post(live.client, data, params, name="scene.glb").json()["id"])
    assert done["status"] == "succeeded", done
    assert set(done["artifacts"]) == texture_artifacts(["glb", "usdz"])
    usdz = live.client.get(done["artifacts"]["model.usdz"], headers=auth("alice"))
    assert usdz.status_code == 200 and usdz.headers["content-type"] == "model/vnd.usdz+zip"
    assert usdz.content[:2] == b"PK"  # a usdz is a zip package
    assert [p["uv"] for p in done["metrics"]["primitives"]] == ["keep", "unwrap"]
    missing = live.client.get(f"/v1/jobs/{done['id']}/artifacts/model.zip", headers=auth("alice"))
    assert_problem(missing, 404, "artifact_not_found")
    for bad in (["glb", "glb"], [], ["fbx"]):
        resp = post(live.client, data, {"prompt": "x", **FAST, "outputs": bad}, name="scene.glb")
        assert_problem(resp, 422, "invalid_params")


def test_an_accepted_job_keeps_its_upload_when_its_answer_fails(stack, glb, monkeypatch):
    from redis.exceptions import ConnectionError as RedisConnectionError

    import service.api.routes.jobs as jobs

    def down(*a, **k):
        raise RedisConnectionError("blip")

    monkeypatch.setattr(jobs, "to_public", down)
    key = {"Idempotency-Key": "blip-1"}
    assert_problem(post(stack.client, glb, {"prompt": "x", **FAST}, headers=key), 503, "redis_unavailable")
    monkeypatch.undo()
    again = post(stack.client, glb, {"prompt": "x", **FAST}, headers=key)
    assert again.status_code == 202 and again.headers["idempotent-replayed"] == "true"
    job = again.json()
    assert stack.app.state.storage.exists(
        f"jobs/{job['id']}/input/{job['input_name']}"
    )  # the worker finds it


def test_a_resolution_the_model_cannot_take_is_refused_at_submit(stack, glb):
    problem = assert_problem(
        post(stack.client, glb, {"prompt": "x", **FAST, "resolution": 100}), 422, "invalid_params"
    )
    assert "multiple of" in problem["errors"][0]["message"]


def test_a_webhook_without_a_signing_secret_is_refused(stack, glb):
    """No unsigned deliveries: without MESHTEX_WEBHOOK_SECRET(S) a webhook_url is a 422 that says how."""
    resp = post(stack.client, glb, {"prompt": "x", **FAST}, webhook_url="https://93.184.215.14/hook")
    body = assert_problem(resp, 422, "webhook_unsigned")
    assert "MESHTEX_WEBHOOK_SECRET" in body["detail"] and body["errors"][0]["field"] == "webhook_url"


def test_the_cli_prints_a_new_webhook_secret(capsys):
    from cli.main import main
    from service.domain.webhooks import check_secret

    assert main(["webhook-secret"]) == 0
    secret = capsys.readouterr().out.strip()
    check_secret(secret, "printed")  # a valid whsec_ secret, accepted by the settings


def _with_images(doc: dict, blob: bytes, value, key: str = ""):
    """A material's JSON with each texture info's index replaced by its image's bytes."""
    if not isinstance(value, dict):
        return value
    if key.endswith("Texture") and "index" in value:
        view = doc["bufferViews"][doc["images"][doc["textures"][value["index"]]["source"]]["bufferView"]]
        start = view.get("byteOffset", 0)
        return {**value, "index": bytes(blob[start : start + view["byteLength"]])}
    return {k: _with_images(doc, blob, v, k) for k, v in value.items()}


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_a_job_with_variants_returns_every_look_and_an_eta_for_them_all(live, tmp_path):
    from engine.io.scene import glb_parts
    from tests.engine.scenes import write_scene_glb

    data = write_scene_glb(tmp_path / "scene.glb").read_bytes()
    looks = [{"name": "red", "prompt": "a red toy"}, {"name": "chrome", "prompt": "a chrome toy", "seed": 7}]
    params = {**FAST, "variants": looks, "materials": ["paint"], "outputs": ["glb", "png"]}
    job = post(live.client, data, params, name="scene.glb").json()
    assert job["params"]["variants"][1] == {**looks[1], "negative_prompt": None}
    done = wait_for(live.client, job["id"])
    assert done["status"] == "succeeded", done
    assert [v["name"] for v in done["metrics"]["variants"]] == ["red", "chrome"]
    assert {"texture_red.png", "texture_chrome.png"} <= set(done["artifacts"])
    png = live.client.get(done["artifacts"]["texture_chrome.png"], headers=auth("alice"))
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    out = live.client.get(done["artifacts"]["model.glb"], headers=auth("alice")).content
    (json_in, blob_in), (json_out, blob_out) = glb_parts(data), glb_parts(out)
    doc_in, doc_out = json.loads(json_in), json.loads(json_out)
    assert [v["name"] for v in doc_out["extensions"]["KHR_materials_variants"]["variants"]] == [
        "red",
        "chrome",
    ]
    # rubber was not chosen: kept as it was, every value and image (its textures renumbered)
    assert _with_images(doc_out, blob_out, doc_out["materials"][1]) == _with_images(
        doc_in, blob_in, doc_in["materials"][1]
    )
    assert "texture_gold.png" not in done["artifacts"]
    missing = live.client.get(done["links"]["self"] + "/artifacts/texture_gold.png", headers=auth("alice"))
    assert_problem(missing, 404, "artifact_not_found")


def test_bad_variants_and_materials_are_422_with_what_the_file_has(tmp_path):
    from service.testing.stack import make_stack
    from tests.engine.scenes import write_scene_glb

    data = write_scene_glb(tmp_path / "scene.glb").read_bytes()
    stack = make_stack(tmp_path, max_variants=3)
    try:
        client = stack.client
        resp = post(client, data, {"prompt": "x", "materials": ["chrome", 0]}, name="scene.glb")
        body = assert_problem(resp, 422, "unknown_material")
        assert body["materials"] == [{"index": 0, "name": "paint"}, {"index": 1, "name": "rubber"}]
        assert "'chrome'" in body["detail"] and "rubber" in body["detail"]
        assert_problem(
            post(client, data, {"prompt": "x", "materials": [5]}, name="scene.glb"), 422, "unknown_material"
        )
        body = assert_problem(
            post(client, data, {"prompt": "x", "materials": []}, name="scene.glb"), 422, "invalid_params"
        )
        assert body["errors"][0]["field"] == "params.materials"
        looks = [{"name": f"v{i}", "prompt": "x"} for i in range(3)]
        body = assert_problem(
            post(client, data, {"prompt": "x", "variants": looks}, name="scene.glb"), 422, "too_many_variants"
        )
        assert "MESHTEX_MAX_VARIANTS" in body["detail"]
        twice = [{"name": "wood", "prompt": "x"}, {"name": "Wood", "prompt": "y"}]
        body = assert_problem(
            post(client, data, {"variants": twice}, name="scene.glb"), 422, "duplicate_variant_names"
        )
        assert "distinct" in body["errors"][0]["message"]
        assert_problem(
            post(client, data, {"variants": [{"name": "a/b", "prompt": "x"}]}, name="scene.glb"),
            422,
            "invalid_params",
        )
        assert client.get("/v1/jobs", headers=auth("alice")).json()["items"] == []  # nothing was queued
    finally:
        stack.close()


def test_an_images_masks_cost_is_bounded_in_the_validation_child(stack):
    """A progressive JPEG that repeats its last scan (a pass over every pixel each) is refused on
    its bytes; the API process decodes no mask itself."""
    from service.testing.hostile_corpus import scan_bomb

    params = {"prompts": ["a", "b"], "model": "tiny", "steps": 2, "resolution": 128}
    start = time.perf_counter()
    body = assert_problem(
        post(stack.client, scan_bomb(500, size=512), params, name="m.jpg", kind="images"),
        413,
        "image_too_large",
    )
    assert "scans" in body["detail"] and time.perf_counter() - start < 5.0
    assert stack.client.get("/v1/jobs", headers=auth("alice")).json()["items"] == []


def test_params_may_come_as_a_json_file_part(stack, glb):
    """Swagger UI's "Try it out" and requests' files= send the params as a file part (Swagger names it
    "blob"): it is read as the JSON text it is."""
    params = json.dumps({"prompt": "a ring", **FAST}).encode()
    for filename in ("blob", "params.json"):
        parts = {"params": (filename, io.BytesIO(params), "application/json"), "file": ("m.glb", glb)}
        resp = stack.client.post("/v1/jobs", files=parts, headers=auth("alice"))
        assert resp.status_code == 202, resp.text
        assert resp.json()["params"]["prompt"] == "a ring"
    # Swagger UI sends its unused file field as an empty part: dropped
    with_empty = {"params": (None, params), "file": ("m.glb", glb), "mask": ("blob", b"", "image/png")}
    assert stack.client.post("/v1/jobs", files=with_empty, headers=auth("alice")).status_code == 202
    two_files = {"file": ("a.glb", glb), "mask": ("b.png", b"x")}
    assert_problem(stack.client.post("/v1/jobs", files=two_files, headers=auth("alice")), 400, "bad_upload")


def _beat(stack, name: str, models: dict[str, bool]) -> None:
    info = {"name": name, "role": "model", "models": models, "model_loaded": True, "at": time.time()}
    stack.app.state.store.beat(name, info, 30.0, None)


def test_a_model_no_live_worker_runs_is_refused_at_submit(stack, glb, tmp_path):
    job = {"prompt": "x", **FAST, "model": "sd2-depth"}
    assert post(stack.client, glb, job).status_code == 202  # no live worker yet: it waits for one
    _beat(stack, "cpu-1", {"sd2-depth": False, "tiny": True, "oracle": True})
    problem = assert_problem(post(stack.client, glb, job), 422, "model_unavailable")
    assert "sd2-depth" in problem["detail"] and problem["errors"][0]["field"] == "params.model"
    assert post(stack.client, glb, {**job, "model": "tiny"}).status_code == 202
    models = {m["name"]: m for m in stack.client.get("/v1/models", headers=auth("alice")).json()["items"]}
    assert models["sd2-depth"]["detail"] == "not on any worker"
    assert "random weights" in models["tiny"]["description"] and "test" in models["oracle"]["description"]
    _beat(stack, "gpu-1", {"sd2-depth": True, "tiny": True, "oracle": True})
    assert post(stack.client, glb, job).status_code == 202


def test_a_server_may_queue_jobs_for_models_yet_to_come(tmp_path, glb):
    from service.testing.stack import make_stack

    s = make_stack(tmp_path, accept_unserved_models=True)
    try:
        _beat(s, "cpu-1", {"sd2-depth": False, "tiny": True, "oracle": True})
        assert post(s.client, glb, {"prompt": "x", **FAST, "model": "sd2-depth"}).status_code == 202
    finally:
        s.close()


def test_the_service_log_has_a_line_per_job_start_stage_and_end(live, caplog):
    caplog.set_level("INFO", logger="meshtex")
    obj = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"
    job = post(live.client, obj, {"prompt": "x", **FAST, "uv": "keep"}, name="t.obj").json()
    assert wait_for(live.client, job["id"])["status"] == "failed"
    lines = [r.getMessage() for r in caplog.records if job["id"] in r.getMessage()]
    assert any("accepted: key alice, texture, input t.obj" in line for line in lines), lines
    assert any("started: key alice" in line for line in lines), lines
    assert any(f"job {job['id']}: stage " in line for line in lines), lines
    assert any("failed in" in line and "code no_uv" in line for line in lines), lines


def test_a_params_error_reads_as_a_sentence(stack, glb):
    problem = assert_problem(post(stack.client, glb, {"steps": 3}), 422, "invalid_params")
    assert [e["message"] for e in problem["errors"]] == ["a prompt or variants are needed"]
