"""Redis restarted (with AOF) while a job runs: the API answers 503 with Retry-After while it is away
and 200 again within seconds; the worker waits, reconnects, and finishes the job (not lost, not rerun)."""

from __future__ import annotations

import json
import time

import pytest

from engine.io.glb import mesh_glb_bytes
from engine.io.samples import torus
from service.domain.settings import hash_key
from service.testing.harness import Hold, Proc, RedisServer, free_port, service_env, wait_http, wait_until
from service.testing.stack import FAST
from tests.integration.conftest import KEYS, client, need_redis

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_a_redis_restart_loses_no_job_and_the_api_comes_back(tmp_path):
    need_redis()
    redis = RedisServer(aof_dir=tmp_path).start()
    env = service_env(
        redis.url,
        f"file://{tmp_path / 'data'}",
        MESHTEX_API_KEYS=",".join(f"{n}={hash_key(k)}" for n, k in KEYS.items()),
        MESHTEX_WORKER_HEARTBEAT_S="0.5",
        MESHTEX_WORKER_TTL_S="10",
        MESHTEX_HOLD_FILE=str(tmp_path / "hold"),
    )
    hold = Hold(env["MESHTEX_HOLD_FILE"])
    port = free_port()
    api = Proc(["serve", "--port", str(port)], env, tmp_path / "api.log").start()
    worker = Proc(["worker", "--device", "cpu", "--name", "patient"], env, tmp_path / "worker.log").start()
    base = f"http://127.0.0.1:{port}"
    try:
        wait_http(base, "/readyz", 120)
        c = client(base)
        mesh = torus(segments=16, rings=8, texture_size=32)
        data = mesh_glb_bytes(mesh, mesh.materials[0].image[..., :3])
        params = {"prompt": "x", **FAST}
        hold.on("diffuse")  # the job is mid-diffusion all the while Redis is away
        job = c.post("/v1/jobs", files={"file": ("m.glb", data), "params": (None, json.dumps(params))}).json()
        wait_until(
            lambda: c.get(f"/v1/jobs/{job['id']}").json()["progress"].get("stage") == "diffuse",
            120,
            "diffuse",
        )
        redis.stop()
        down = c.get(f"/v1/jobs/{job['id']}")
        assert (
            down.status_code == 503
            and down.json()["code"] == "redis_unavailable"
            and down.headers["retry-after"]
        )
        time.sleep(3.0)
        redis.start()
        t0 = time.monotonic()
        wait_until(lambda: c.get(f"/v1/jobs/{job['id']}").status_code == 200, 30, "the API back")
        assert time.monotonic() - t0 < 10
        hold.off()
        wait_until(
            lambda: c.get(f"/v1/jobs/{job['id']}").json()["status"] in ("succeeded", "failed"), 300, "the job"
        )
        final = c.get(f"/v1/jobs/{job['id']}").json()
        assert final["status"] == "succeeded" and final["attempts"] == 1, final
    finally:
        api.stop()
        worker.stop()
        redis.stop()
