"""The reaper and the sweeper when Redis misbehaves: an outage that expires every worker key does not
requeue a job whose own heartbeat is fresh, and a Redis that lost its data does not get every stored
object swept."""

from __future__ import annotations

import os

import fakeredis
import pytest

from service.domain.queue import reap_lost_jobs, rq_queue, sweep_orphans
from service.domain.settings import Settings
from service.domain.storage import open_storage
from service.domain.store import JobStore, new_job_id, now

BUCKET = "meshtex-mtime"


@pytest.fixture(scope="module")
def s3():
    from service.testing.s3server import s3_server

    with s3_server(BUCKET) as server:
        yield server


def _running(store: JobStore, heartbeat_at: float | None) -> str:
    job_id = new_job_id()
    store.create(
        {"id": job_id, "owner": "o", "kind": "texture", "status": "queued", "created_at": now() - 300}
    )
    fields = {"worker": "w1", "attempts": 1, "started_at": now() - 300}
    if heartbeat_at is not None:
        fields["heartbeat_at"] = heartbeat_at
    assert store.transition(job_id, ["queued"], "running", **fields)
    return job_id


def test_a_running_job_with_a_fresh_heartbeat_is_not_requeued_when_its_worker_key_is_gone():
    r = fakeredis.FakeStrictRedis()
    store = JobStore(r)
    # Redis was away longer than worker_ttl_s: w1's key expired, but w1 beat its job just now
    fresh = _running(store, heartbeat_at=now() - 5)
    assert not r.exists(store.k_worker("w1"))
    assert reap_lost_jobs(store, "meshtex", max_attempts=3) == []
    assert store.get(fresh)["status"] == "running" and rq_queue(r, "meshtex").count == 0


def test_a_running_job_with_a_stale_heartbeat_and_no_worker_is_requeued():
    r = fakeredis.FakeStrictRedis()
    store = JobStore(r)
    stale = _running(store, heartbeat_at=now() - 200)
    assert reap_lost_jobs(store, "meshtex", max_attempts=3, stale_s=120) == [stale]
    assert store.get(stale)["status"] == "queued" and rq_queue(r, "meshtex").count == 1


def test_the_stale_margin_is_a_setting_and_started_at_counts_without_a_beat(monkeypatch):
    r = fakeredis.FakeStrictRedis()
    store = JobStore(r)
    job_id = _running(store, heartbeat_at=now() - 30)
    assert reap_lost_jobs(store, "meshtex", max_attempts=3, stale_s=60) == []
    assert reap_lost_jobs(store, "meshtex", max_attempts=3, stale_s=20) == [job_id]
    never_beat = _running(store, heartbeat_at=None)  # started 300 s ago, no beat since
    assert reap_lost_jobs(store, "meshtex", max_attempts=3) == [never_beat]
    monkeypatch.setenv("MESHTEX_REAP_STALE_S", "45")
    assert Settings().reap_stale_s == 45.0 and Settings.model_fields["reap_stale_s"].default == 120.0


def _store_with_objects(tmp_path, n: int):
    storage = open_storage(f"file://{tmp_path / 'objects'}")
    ids = [new_job_id() for _ in range(n)]
    for job_id in ids:
        storage.put_bytes(f"jobs/{job_id}/input/mesh.glb", b"glb")
        storage.put_bytes(f"jobs/{job_id}/out/model.glb", b"glb")
    return storage, ids


def test_a_flushed_redis_does_not_get_every_object_swept(tmp_path):
    r = fakeredis.FakeStrictRedis()
    store = JobStore(r)
    storage, ids = _store_with_objects(tmp_path, 2)
    for job_id in ids:
        store.create({"id": job_id, "owner": "o", "kind": "texture", "status": "queued", "created_at": now()})
    assert sweep_orphans(store, storage) == 0
    r.flushall()  # Redis lost its data: no record owns anything now
    assert sweep_orphans(store, storage) == 0  # the objects are young: kept
    assert storage.children("jobs") == sorted(f"jobs/{i}" for i in ids)
    assert sweep_orphans(store, storage, min_age_s=0) == 2  # no margin: the old behaviour


def test_old_orphans_are_swept_and_a_young_file_keeps_its_job(tmp_path):
    store = JobStore(fakeredis.FakeStrictRedis())
    storage, (old, mixed) = _store_with_objects(tmp_path, 2)
    week_ago = now() - 7 * 24 * 3600
    root = tmp_path / "objects" / "jobs"
    for path in (root / old).rglob("*"):
        os.utime(path, (week_ago, week_ago))
    os.utime(root / mixed / "input" / "mesh.glb", (week_ago, week_ago))  # its output is new
    assert sweep_orphans(store, storage, min_age_s=24 * 3600) == 1
    assert storage.children("jobs") == [f"jobs/{mixed}"]


def test_the_sweep_margin_defaults_to_days():
    assert Settings().sweep_min_age_s >= 24 * 3600


@pytest.mark.parametrize("kind", ["file", "s3"])
def test_newest_mtime_is_the_newest_object_of_a_prefix(kind, tmp_path, request):
    if kind == "s3":
        s3 = request.getfixturevalue("s3")
        assert s3
        storage = open_storage(f"s3://{BUCKET}/mtime-{os.urandom(4).hex()}", block_size=5 << 20)
    else:
        storage = open_storage(f"file://{tmp_path / 'store'}")
    assert storage.newest_mtime("jobs/none") is None
    before = now() - 5
    storage.put_bytes("jobs/a/input/mesh.glb", b"x")
    storage.put_bytes("jobs/a/out/model.glb", b"y")
    newest = storage.newest_mtime("jobs/a")
    assert newest is not None and before <= newest <= now() + 5


def test_a_caller_that_passes_no_margin_gets_the_process_setting(tmp_path, monkeypatch):
    from service.domain.settings import get_settings

    store = JobStore(fakeredis.FakeStrictRedis())
    storage, _ = _store_with_objects(tmp_path, 1)
    monkeypatch.setenv("MESHTEX_SWEEP_MIN_AGE_S", "0")
    get_settings.cache_clear()
    try:
        assert sweep_orphans(store, storage) == 1  # MESHTEX_SWEEP_MIN_AGE_S=0: young objects go
    finally:
        get_settings.cache_clear()
