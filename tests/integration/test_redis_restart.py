"""Redis restarted (with AOF) while a job runs: the API answers 503 with Retry-After while it is away
and 200 again within seconds; the worker waits, reconnects, and finishes the job (not lost, not rerun)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time

import httpx
import pytest

from engine.export import glb_bytes
from engine.samples import torus
from service.domain.settings import hash_key
from tests.integration.conftest import KEYS, ROOT, Proc, _wait, client, free_port
from tests.service.conftest import FAST

pytestmark = [pytest.mark.integration, pytest.mark.slow]


class AofRedis:
    def __init__(self, folder) -> None:
        self.binary = shutil.which("redis-server")
        self.port, self.folder, self.proc = free_port(), folder, None

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [
                self.binary,
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--dir",
                str(self.folder),
                "--appendonly",
                "yes",
                "--appendfsync",
                "always",
                "--save",
                "",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        import redis

        _wait(redis.Redis(port=self.port).ping, 20, "redis-server")

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=20)


def test_a_redis_restart_loses_no_job_and_the_api_comes_back(tmp_path):
    if shutil.which("redis-server") is None:
        if os.environ.get("CI"):
            pytest.fail("redis-server is not installed")
        pytest.skip("redis-server is not installed")
    redis = AofRedis(tmp_path)
    redis.start()
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "MESHTEX_REDIS_URL": f"redis://127.0.0.1:{redis.port}/0",
        "MESHTEX_STORAGE_URL": f"file://{tmp_path / 'data'}",
        "MESHTEX_API_KEYS": ",".join(f"{n}={hash_key(k)}" for n, k in KEYS.items()),
        "MESHTEX_WORKER_HEARTBEAT_S": "0.5",
        "MESHTEX_WORKER_TTL_S": "10",
        "MESHTEX_DEFAULT_MODEL": "tiny",
        "MESHTEX_DEVICE": "cpu",
    }
    port = free_port()
    api = Proc(["serve", "--port", str(port)], env, tmp_path / "api.log").start()
    worker = Proc(["worker", "--device", "cpu", "--name", "patient"], env, tmp_path / "worker.log").start()
    base = f"http://127.0.0.1:{port}"
    try:
        _wait(lambda: httpx.get(f"{base}/readyz").status_code == 200, 120, "a ready worker")
        c = client(base)
        mesh = torus(segments=16, rings=8, texture_size=32)
        data = glb_bytes(mesh, mesh.materials[0].image[..., :3])
        params = {"prompt": "x", **FAST, "steps": 60}
        job = c.post("/v1/jobs", files={"file": ("m.glb", data), "params": (None, json.dumps(params))}).json()
        _wait(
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
        _wait(lambda: c.get(f"/v1/jobs/{job['id']}").status_code == 200, 30, "the API back")
        assert time.monotonic() - t0 < 10
        _wait(
            lambda: c.get(f"/v1/jobs/{job['id']}").json()["status"] in ("succeeded", "failed"), 300, "the job"
        )
        final = c.get(f"/v1/jobs/{job['id']}").json()
        assert final["status"] == "succeeded" and final["attempts"] == 1, final
    finally:
        api.stop()
        worker.stop()
        redis.stop()
