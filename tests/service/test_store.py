"""The job store's status transitions: status, counts and every index set change in one Lua script (no
window where a job is in the wrong set), and worker-owned transitions check the owning worker."""

from __future__ import annotations

import fakeredis
import pytest

from service.store import JobStore, new_job_id, now


@pytest.fixture
def store():
    return JobStore(fakeredis.FakeStrictRedis())


def _job(store: JobStore, owner: str = "alice") -> str:
    job_id = new_job_id()
    store.create({"id": job_id, "kind": "texture", "owner": owner, "status": "queued", "created_at": now()})
    return job_id


def _sets(store: JobStore, job_id: str, owner: str = "alice") -> tuple[bool, bool, bool]:
    r = store.r
    return (
        bool(r.sismember(store.k_queued, job_id)),
        bool(r.sismember(store.k_running, job_id)),
        bool(r.sismember(store.k_active(owner), job_id)),
    )


def test_status_and_index_sets_move_together_in_one_script(store, monkeypatch):
    job_id = _job(store)
    assert _sets(store, job_id) == (True, False, True)

    def no_pipeline(*a, **k):  # the old second step: a failure here used to strand the job
        raise ConnectionError("pipeline unavailable")

    monkeypatch.setattr(store.r, "pipeline", no_pipeline)
    assert store.transition(job_id, ["queued"], "running", worker="w1")
    assert _sets(store, job_id) == (False, True, True)
    assert store.transition(job_id, ["running"], "succeeded", owner_worker="w1", finished_at=now())
    assert _sets(store, job_id) == (False, False, False)
    assert (
        store.r.hget(store.k_counts, "succeeded") == b"1" and store.r.hget(store.k_counts, "queued") == b"0"
    )


def test_a_worker_cannot_finish_a_job_it_no_longer_owns(store):
    job_id = _job(store)
    assert store.transition(job_id, ["queued"], "running", worker="w1")
    # the reaper gave the job to another worker
    assert store.transition(job_id, ["running"], "queued", worker="")
    assert store.transition(job_id, ["queued"], "running", worker="w2")
    assert not store.transition(job_id, ["running"], "succeeded", owner_worker="w1", finished_at=now())
    rec = store.get(job_id)
    assert rec["status"] == "running" and rec["worker"] == "w2" and "finished_at" not in rec
    assert store.transition(job_id, ["running"], "succeeded", owner_worker="w2", finished_at=now())
