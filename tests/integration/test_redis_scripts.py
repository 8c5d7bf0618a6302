"""The store's Lua scripts and the readiness eviction check on a real redis-server (fakeredis runs Lua
through lupa; this checks the same scripts against the real thing)."""

from __future__ import annotations

import pytest

from service.api.routes.system import eviction_warning
from service.domain.store import JobStore, new_job_id, now

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # a real redis-server: not in the quick tier


@pytest.fixture
def client(redis_url):
    import redis

    r = redis.Redis.from_url(redis_url)
    r.flushdb()
    yield r
    r.flushdb()


def test_eviction_warning_on_a_real_redis(client):
    assert eviction_warning(client) is None  # redis-server's default is noeviction
    client.config_set("maxmemory-policy", "allkeys-lru")
    try:
        assert "allkeys-lru" in eviction_warning(client)
    finally:
        client.config_set("maxmemory-policy", "noeviction")


def test_delete_events_and_beats_on_a_real_redis(client):
    store = JobStore(client, events_max_len=10, ttl_s=600)
    job_id = new_job_id()
    store.create({"id": job_id, "kind": "texture", "owner": "a", "status": "queued", "created_at": now()})
    assert store.transition(job_id, ["queued"], "running", worker="w1", heartbeat_at=1.0)
    for i in range(15):
        assert store.add_event(job_id, "log", {"i": i})
    assert client.xlen(store.k_events(job_id)) == 10 and 0 < client.ttl(store.k_events(job_id)) <= 600
    store.beat("w1", {"name": "w1", "model_loaded": True}, 5, job_id)
    assert store.get(job_id)["heartbeat_at"] > now() - 5
    assert [w["name"] for w in store.live_workers()] == ["w1"]
    store.delete(job_id, "a")
    assert store.add_event(job_id, "progress", {}) is None and not client.exists(store.k_events(job_id))
    assert all(v == 0 for v in store.status_counts().values())
    store.drop_worker("w1")
    assert store.live_workers() == []
