"""Readiness and metrics stay cheap to ask: /readyz answers from a short cache (no storage probe per
call), reports a Redis that may evict keys, and neither it nor /metrics walks the keyspace."""

from __future__ import annotations

import time

import pytest

from service.api.routes.system import eviction_warning
from service.testing.stack import make_stack


@pytest.fixture
def ready_stack(tmp_path):
    s = make_stack(tmp_path, ready_cache_s=3.0)
    s.app.state.store.beat("w1", {"name": "w1", "model_loaded": True}, 30)  # a live worker, as if
    yield s
    s.close()


def _count_checks(stack, monkeypatch) -> list[int]:
    calls = [0]
    real = stack.app.state.storage.check

    def check():
        calls[0] += 1
        real()

    monkeypatch.setattr(stack.app.state.storage, "check", check)
    return calls


def test_readiness_is_cached_for_its_window(ready_stack, monkeypatch):
    calls = _count_checks(ready_stack, monkeypatch)
    first = ready_stack.client.get("/readyz")
    assert first.status_code == 200 and first.json()["checks"]["storage"] == "ok"
    for _ in range(5):
        assert ready_stack.client.get("/readyz").json() == first.json()
    assert calls[0] == 1  # the storage probe ran once for six calls
    time.sleep(3.2)
    assert ready_stack.client.get("/readyz").status_code == 200
    assert calls[0] == 2  # the window passed: probed again


def test_not_ready_is_kept_for_a_second_at_most(tmp_path, monkeypatch):
    s = make_stack(tmp_path, ready_cache_s=60)
    try:
        start = time.monotonic()
        assert s.client.get("/readyz").status_code == 503  # no worker yet
        s.app.state.store.beat("w1", {"name": "w1", "model_loaded": True}, 30)
        cached = s.client.get("/readyz").status_code
        if time.monotonic() - start < 0.9:  # within the second (a slow machine may be past it)
            assert cached == 503
        time.sleep(1.1)
        assert s.client.get("/readyz").status_code == 200
    finally:
        s.close()


def test_readyz_and_metrics_do_not_scan_the_keyspace(ready_stack, monkeypatch):
    r = ready_stack.app.state.redis

    def no_scan(*a, **k):
        raise AssertionError("SCAN walks the whole keyspace")

    monkeypatch.setattr(r, "scan_iter", no_scan)
    monkeypatch.setattr(r, "scan", no_scan)
    assert ready_stack.client.get("/readyz").status_code == 200
    body = ready_stack.client.get("/metrics").text
    assert "meshtex_workers 1.0" in body


class _Policy:
    """A Redis client stub whose CONFIG GET answers ``policy`` (or is refused)."""

    def __init__(self, policy: str | None) -> None:
        self.policy = policy

    def config_get(self, pattern):
        if self.policy is None:
            from redis.exceptions import ResponseError

            raise ResponseError("unknown command 'CONFIG'")  # managed Redis: CONFIG is renamed away
        return {"maxmemory-policy": self.policy}


def test_eviction_warning_names_a_policy_that_evicts():
    assert eviction_warning(_Policy("noeviction")) is None
    assert eviction_warning(_Policy(None)) is None  # CONFIG refused: no warning
    warning = eviction_warning(_Policy("allkeys-lru"))
    assert warning.startswith("warning:") and "allkeys-lru" in warning and "noeviction" in warning


def test_readyz_warns_about_eviction_but_stays_ready(ready_stack, monkeypatch):
    r = ready_stack.app.state.redis
    monkeypatch.setattr(r, "config_get", lambda pattern: {"maxmemory-policy": "volatile-lru"}, raising=False)
    resp = ready_stack.client.get("/readyz")
    assert resp.status_code == 200
    assert "volatile-lru" in resp.json()["checks"]["redis_eviction"]
