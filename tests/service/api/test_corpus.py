"""The hostile-upload corpus (``service/testing/hostile_corpus.py``: 32 categories) posted to the API: no
5xx, every refusal a problem+json with a code, no accepted job ending in internal_error, the worker alive
after, and the API process's memory growth bounded. The suite posts 5 of each category's 15 variants
(the first, the last and three between); ``CORPUS_VARIANTS=15`` posts all 465 files."""

from __future__ import annotations

import collections
import os
import time
from pathlib import Path

import pytest

from service.testing.hostile_corpus import write
from service.testing.stack import FAST, auth, make_stack
from tests.service.helpers import post

pytestmark = pytest.mark.slow


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return 0.0


def test_the_hostile_corpus_gets_no_5xx_and_leaves_the_service_healthy(tmp_path):
    per_category = int(os.environ.get("CORPUS_VARIANTS", "5"))
    files = write(tmp_path / "corpus", per_category=per_category)
    assert len(files) == 32 * per_category and len({c for c, _ in files}) == 32
    stack = make_stack(tmp_path, max_active_jobs_per_key=1000, rate_limit_per_minute=100_000)
    try:
        before = _rss_mb()  # the API alone (the worker thread, and its model, start after the uploads)
        codes: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        accepted = []
        category_of: dict[str, str] = {}
        slowest: dict[str, float] = collections.defaultdict(float)
        for category, path in files:
            start = time.perf_counter()
            resp = post(
                stack.client,
                path.read_bytes(),
                {"prompt": "x", **FAST, "steps": 1},
                name=path.name.split("__")[1],
            )
            assert resp.status_code < 500, (category, path.name, resp.text)
            slowest[category] = max(slowest[category], time.perf_counter() - start)
            if resp.status_code == 202:
                accepted.append(resp.json()["id"])
                category_of[resp.json()["id"]] = category
                codes[category]["accepted"] += 1
            else:
                body = resp.json()
                assert resp.headers["content-type"].startswith("application/problem+json")
                assert (
                    body["code"] and "Traceback" not in body["detail"] and str(tmp_path) not in body["detail"]
                )
                codes[category][body["code"]] += 1
        growth = _rss_mb() - before
        # what once crashed or pinned the API is refused at upload, with its code
        for category, code in (
            ("glb_bad_stride", "parse_error"),
            ("glb_node_reuse", "parse_error"),
            ("glb_many_nodes", "too_many_parts"),
            ("obj_face_flood", "too_many_faces"),
            ("zip_declared_bomb", "file_too_large"),
            ("empty", "no_faces"),
            ("obj_many_slots", "too_many_materials"),
            ("glb_many_materials", "too_many_materials"),
            ("gltf_side_file", "parse_error"),
            ("obj_stacked_faces", "too_much_overdraw"),
            ("glb_stacked_primitives", "too_much_overdraw"),
        ):
            assert codes[category] == {code: per_category}, (category, codes[category])
            # each refusal, upload included: about 1 s here; the bound leaves room for a loaded runner
            assert slowest[category] < 3.0, (category, slowest[category])
        stack.start_worker()
        deadline = time.time() + 600
        finals = {}
        while len(finals) < len(accepted) and time.time() < deadline:
            for job_id in accepted:
                if job_id not in finals:
                    rec = stack.client.get(f"/v1/jobs/{job_id}", headers=auth("alice")).json()
                    if rec["status"] in ("succeeded", "failed", "canceled"):
                        finals[job_id] = rec
            time.sleep(0.2)
        assert len(finals) == len(accepted)
        internal = [r for r in finals.values() if (r.get("error") or {}).get("code") == "internal_error"]
        assert internal == [], internal[:3]
        # a PLY's texture passes the API's geometry-only read; the worker refuses it before decoding
        bombs = [r for i, r in finals.items() if category_of[i] == "ply_texture_bomb"]
        assert len(bombs) == per_category and {r["error"]["code"] for r in bombs} == {"image_too_large"}
        assert stack.worker.is_alive() and stack.client.get("/readyz").status_code == 200
        print(
            {c: dict(v) for c, v in codes.items()},
            f"accepted {len(accepted)}, API RSS growth {growth:.0f} MB, slowest answer per category (s):",
            {c: round(t, 2) for c, t in slowest.items()},
        )
        assert growth < 200, f"{growth:.0f} MB"
    finally:
        stack.close()
