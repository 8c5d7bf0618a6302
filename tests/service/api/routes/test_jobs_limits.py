"""What a key may ask of the service at submit: a job's memory must fit a worker's budget, a key's
kept records and stored bytes stay within its quotas, and a job's concept art comes as parts beside
its mesh, checked before it is queued (POST /v1/jobs)."""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

from PIL import Image

from engine.io.glb import mesh_glb_bytes
from service.testing.stack import FAST, auth, make_stack
from tests.service.helpers import assert_problem, post

GIB = 2**30


# 8 looks of an order-2 SH latent texture at 2048: about 13 GiB before any chunk is planned
HUGE_LATENT = {
    "latent_texture_size": 2048,
    "sh_order": 2,
    "variants": [{"name": f"look{i}", "prompt": "x"} for i in range(8)],
}


def _beat(stack, name: str, budget: int, resident: int) -> None:
    info = {
        "name": name,
        "role": "gpu",
        "models": {"sd2-depth": True, "tiny": True, "oracle": True},
        "memory": {"budget_bytes": budget, "resident_bytes": resident},
        "at": time.time(),
    }
    stack.app.state.store.beat(name, info, 30.0, None)


def _stored(stack) -> list:
    root = stack.settings.storage_url.removeprefix("file://")
    return [p for p in Path(root).rglob("*") if p.is_file() and "jobs" in p.parts]


def test_a_job_whose_memory_fits_no_worker_is_refused_at_submit_with_the_estimate(stack, glb):
    _beat(stack, "gpu-1", 11 * GIB, 3 * GIB)
    problem = assert_problem(post(stack.client, glb, {**FAST, **HUGE_LATENT}), 422, "over_memory_budget")
    assert "GiB" in problem["detail"] and "latent_texture_size" in problem["detail"]
    assert "8.0 GiB" in problem["detail"]  # what the worker's budget leaves: 11 less 3 resident
    assert _stored(stack) == []  # nothing kept of the refused upload
    # the same job at the default latent size fits
    fits = {k: v for k, v in HUGE_LATENT.items() if k != "latent_texture_size"}
    assert post(stack.client, glb, {**FAST, **fits}).status_code == 202
    # a worker with room enough (40 GiB) takes it: the check is against the roomiest live worker
    _beat(stack, "gpu-2", 40 * GIB, 3 * GIB)
    assert post(stack.client, glb, {**FAST, **HUGE_LATENT}).status_code == 202


def test_with_no_live_worker_the_servers_own_budget_counts(tmp_path, glb):
    s = make_stack(tmp_path, memory_budget="300MiB")  # no live worker: the server's own budget counts
    try:
        problem = assert_problem(
            post(s.client, glb, {**FAST, "prompt": "x", "texture_size": 4096}), 422, "over_memory_budget"
        )
        assert "texture_size" in problem["detail"]
        assert post(s.client, glb, {**FAST, "prompt": "x", "texture_size": 1024}).status_code == 202
    finally:
        s.close()


def test_a_key_keeps_at_most_its_quota_of_records(tmp_path, glb):
    s = make_stack(tmp_path, max_records_per_key=2)
    try:
        first = post(s.client, glb, {**FAST, "prompt": "a"}).json()
        assert post(s.client, glb, {**FAST, "prompt": "b"}).status_code == 202
        problem = assert_problem(post(s.client, glb, {**FAST, "prompt": "c"}), 429, "quota_exceeded")
        assert "MESHTEX_MAX_RECORDS_PER_KEY" in problem["detail"]
        assert (
            post(s.client, glb, {**FAST, "prompt": "x"}, who="bob").status_code == 202
        )  # a quota is per key
        assert s.client.delete(f"/v1/jobs/{first['id']}", headers=auth("alice")).status_code == 204
        assert post(s.client, glb, {**FAST, "prompt": "c"}).status_code == 202
    finally:
        s.close()


def test_a_key_keeps_at_most_its_quota_of_stored_bytes(tmp_path, glb):
    s = make_stack(tmp_path, max_stored_bytes_per_key=2 * len(glb) + 100)
    try:
        first = post(s.client, glb, {**FAST, "prompt": "a"}).json()
        assert post(s.client, glb, {**FAST, "prompt": "b"}).status_code == 202
        problem = assert_problem(post(s.client, glb, {**FAST, "prompt": "c"}), 429, "quota_exceeded")
        assert (
            f"{2 * len(glb)} bytes" in problem["detail"]
            and "MESHTEX_MAX_STORED_BYTES_PER_KEY" in problem["detail"]
        )
        # a canceled job keeps no upload, so its bytes no longer count
        assert s.client.post(f"/v1/jobs/{first['id']}/cancel", headers=auth("alice")).status_code == 200
        assert post(s.client, glb, {**FAST, "prompt": "c"}).status_code == 202
    finally:
        s.close()


def test_a_finished_jobs_outputs_count_in_its_keys_stored_bytes(live, glb):
    from service.testing.harness import wait_job

    job = post(live.client, glb, {**FAST, "prompt": "x", "outputs": ["glb"]}).json()
    done = wait_job(live.client, job["id"], ("succeeded", "failed"), headers=auth("alice"), timeout=120)
    assert done["status"] == "succeeded"
    store = live.app.state.store
    held = int(store.r.hget(store.k_usage("alice"), job["id"]).split()[1])
    out = Path(live.settings.storage_url.removeprefix("file://")) / "jobs" / job["id"] / "out"
    written = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    assert written > 0 and held == len(glb) + written  # the upload and every output
    # the worker's heartbeat says what its jobs may take: the budget and what is resident
    worker = next(w for w in store.live_workers() if w.get("role") != "prep")
    # (a CPU worker counts nothing resident: only CUDA's held bytes are the model's alone)
    assert worker["memory"] == {"budget_bytes": 3 * GIB, "resident_bytes": 0}


def _cup_and_front(glctx):
    from engine.io.samples import concept_art as render
    from engine.io.samples import cup

    shape = cup(segments=24)
    return mesh_glb_bytes(shape, shape.materials[0].image[..., :3]), render(glctx, shape, (0, 0))


def post_with_references(
    client, mesh: bytes, params: dict, parts: list[tuple[str, bytes]], mesh_name: str = "cup.glb"
):
    files = [
        ("params", (None, json.dumps(params))),
        ("file", (mesh_name, io.BytesIO(mesh), "model/gltf-binary")),
    ]
    files += [("reference", (name, io.BytesIO(data), "image/png")) for name, data in parts]
    return client.post("/v1/jobs", files=files, headers=auth("alice"))


def test_a_job_with_concept_art_posts_its_images_beside_the_mesh(live, glctx):
    from service.testing.harness import wait_job

    mesh, front = _cup_and_front(glctx)
    params = {
        **FAST,
        "prompt": "a cup",
        "fill_views": 0,
        "references": [{"view": "front", "image": "front.png"}],
    }
    # a mesh named as the references' folder would be (its format is sniffed): stored apart from them
    resp = post_with_references(live.client, mesh, params, [("front.png", front)], mesh_name="references")
    assert resp.status_code == 202, resp.text
    done = wait_job(
        live.client, resp.json()["id"], ("succeeded", "failed"), headers=auth("alice"), timeout=120
    )
    assert done["status"] == "succeeded", done.get("error")
    [ref] = done["metrics"]["references"]
    assert ref["view"] == "front" and ref["image"] == "front.png" and ref["iou"] > 0.95
    assert "references.png" in done["artifacts"], sorted(done["artifacts"])


def test_reference_parts_are_checked_before_the_job_is_queued(stack, glctx):
    mesh, front = _cup_and_front(glctx)
    one = {**FAST, "prompt": "a cup", "references": [{"view": "front", "image": "front.png"}]}
    plain = io.BytesIO()
    Image.new("RGB", (64, 64), (200, 40, 40)).save(plain, "PNG")
    huge = io.BytesIO()
    Image.new("RGB", (5000, 16), (200, 40, 40)).save(huge, "PNG")
    for params, parts, status, code in (
        (one, [], 422, "reference_missing"),
        ({**FAST, "prompt": "x"}, [("front.png", front)], 422, "reference_unnamed"),
        (one, [("front.png", front), ("front.png", front)], 422, "reference_duplicate"),
        (one, [("front.png", b"not an image")], 422, "reference_unreadable"),
        (one, [("front.png", plain.getvalue())], 422, "reference_empty"),
        (one, [("front.png", huge.getvalue())], 413, "image_too_large"),
    ):
        assert_problem(post_with_references(stack.client, mesh, params, parts), status, code)
    assert _stored(stack) == []  # nothing kept of a refused upload


def test_art_of_another_object_fails_the_job_with_the_overlap_to_look_at(live, glctx):
    from engine.io.samples import concept_art as render
    from engine.io.samples import torus
    from service.testing.harness import wait_job

    mesh, _ = _cup_and_front(glctx)
    donut = render(glctx, torus(segments=24, rings=12), (0, 0))
    params = {
        **FAST,
        "prompt": "a cup",
        "fill_views": 0,
        "references": [{"view": "front", "image": "donut.png"}],
    }
    job = post_with_references(live.client, mesh, params, [("donut.png", donut)]).json()
    done = wait_job(live.client, job["id"], ("succeeded", "failed"), headers=auth("alice"), timeout=120)
    assert done["status"] == "failed" and done["error"]["code"] == "reference_misaligned"
    assert "reference_min_iou" in done["error"]["message"]
    picture = live.client.get(done["artifacts"]["reference_overlap.png"], headers=auth("alice"))
    assert picture.status_code == 200 and picture.content[:8] == b"\x89PNG\r\n\x1a\n"
