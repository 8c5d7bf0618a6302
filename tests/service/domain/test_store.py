"""The job store's status transitions: status, counts and every index set change in one Lua script (no
window where a job is in the wrong set), and worker-owned transitions check the owning worker."""

from __future__ import annotations

import fakeredis
import pytest

from service.domain.store import JobStore, new_job_id, now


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


class _Counting:
    """A Redis client that counts round trips (a pipeline's execute is one)."""

    def __init__(self, inner) -> None:
        self.inner, self.trips = inner, 0

    def pipeline(self, *a, **k):
        outer, pipe = self, self.inner.pipeline(*a, **k)

        class Pipe:
            def __getattr__(self, name):
                attr = getattr(pipe, name)
                if name != "execute":
                    return attr

                def execute(*a, **k):
                    outer.trips += 1
                    return attr(*a, **k)

                return execute

        return Pipe()

    def __getattr__(self, name):
        attr = getattr(self.inner, name)
        if not callable(attr):
            return attr

        def call(*a, **k):
            self.trips += 1
            return attr(*a, **k)

        return call


def test_a_filtered_page_costs_o_page_round_trips_even_after_mass_expiry(store):
    ids = [_job(store) for _ in range(300)]
    for job_id in ids[:280]:
        store.transition(job_id, ["queued"], "canceled", finished_at=now())
    for job_id in ids[:200]:
        store.r.delete(store.k_job(job_id))  # their records expired; their index entries did not
    counting = _Counting(store.r)
    store.r = counting
    items, cursor = store.list("alice", status="queued", limit=10)
    assert len(items) == 10 and all(r["status"] == "queued" for r in items) and cursor
    assert counting.trips <= 3, counting.trips
    counting.trips = 0
    first_page = items
    items, _ = store.list("alice", limit=20)  # unfiltered, through 200 expired entries
    assert len(items) == 20 and counting.trips <= 12, counting.trips
    counting.trips = 0
    store.list("alice", limit=20)  # the expired entries were pruned the first time
    assert counting.trips <= 3, counting.trips
    rest, _ = store.list("alice", status="queued", cursor=cursor, limit=10)
    assert len(rest) == 10 and not {r["id"] for r in rest} & {r["id"] for r in first_page}


def test_the_bell_wakes_a_waiting_stream_from_another_thread_and_only_its_job():
    import asyncio
    import threading

    from service.domain.store import BELL

    async def main() -> tuple[bool, bool]:
        async with BELL.listening("job-a") as a, BELL.listening("job-b") as b:
            threading.Timer(0.05, BELL.ring, args=("job-a",)).start()  # a worker thread writes
            await asyncio.wait_for(a.wait(), 2.0)
            return a.is_set(), b.is_set()

    assert asyncio.run(main()) == (True, False)
    assert BELL.waiting() == 0  # nothing left registered
