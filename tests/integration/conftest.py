"""The integration tier: a real redis-server on a free port, the API under uvicorn and workers in their
own processes, all started and stopped by these fixtures (``service/testing/harness.py``)."""

from __future__ import annotations

import os

import httpx
import pytest

from service.domain.settings import hash_key
from service.testing.harness import Hold, Proc, RedisServer, redis_binary, service_env, start_api

KEYS = {"alice": "alice-integration-key", "bob": "bob-integration-key"}


def need_redis() -> None:
    """Fail on CI, skip elsewhere, where there is no redis-server."""
    if redis_binary() is None:
        if os.environ.get("CI"):
            pytest.fail("redis-server is not installed (scripts/bootstrap.sh --dev installs it)")
        pytest.skip("redis-server is not installed")


@pytest.fixture(scope="module")
def redis_url():
    need_redis()
    server = RedisServer().start()
    yield server.url
    server.kill()


@pytest.fixture(scope="module")
def env(redis_url, tmp_path_factory):
    return integration_env(redis_url, tmp_path_factory.mktemp("data"))


def integration_env(redis_url: str, data, **extra: str) -> dict[str, str]:
    """The tier's service environment (a module may add settings: ``extra``)."""
    return service_env(
        redis_url,
        f"file://{data}",
        MESHTEX_API_KEYS=",".join(f"{n}={hash_key(k)}" for n, k in KEYS.items()),
        MESHTEX_WORKER_HEARTBEAT_S="0.5",
        MESHTEX_WORKER_TTL_S="3",
        MESHTEX_REAP_STALE_S="3",  # a killed worker's job is requeued soon
        MESHTEX_SSE_PING_S="1",
        MESHTEX_HOLD_FILE=str(data.parent / "hold"),
        **extra,
    )


@pytest.fixture
def hold(env):
    """Holds the module's running jobs at a known point (released after the test)."""
    h = Hold(env["MESHTEX_HOLD_FILE"])
    yield h
    h.off()


@pytest.fixture(scope="module")
def api(env, tmp_path_factory):
    proc, base = start_api(env, tmp_path_factory.mktemp("logs") / "api.log")
    yield base
    proc.stop()


@pytest.fixture(scope="module")
def workers(env, tmp_path_factory):
    logs = tmp_path_factory.mktemp("worker-logs")
    started: list[Proc] = []

    class Workers:
        def start(self, name: str, **extra_env: str) -> Proc:
            p = Proc(
                ["worker", "--device", "cpu", "--name", name], {**env, **extra_env}, logs / f"{name}.log"
            )
            p.start()
            started.append(p)
            return p

        def stop_all(self) -> None:
            for p in started:
                p.stop()

    yield Workers()
    for p in started:
        p.stop()


def client(base: str, who: str = "alice") -> httpx.Client:
    return httpx.Client(base_url=base, headers={"Authorization": f"Bearer {KEYS[who]}"}, timeout=60)
