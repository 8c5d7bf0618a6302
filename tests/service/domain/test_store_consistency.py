"""The job store under concurrency and at scale: live workers come from a set the heartbeat keeps (no
SCAN of the keyspace), a delete is one script (the counts never drift), and an event written after a
delete never recreates the job's stream."""

from __future__ import annotations

import json

import fakeredis
import pytest

from service.domain.store import JobStore, new_job_id, now


def _job(store: JobStore, owner: str = "alice") -> str:
    job_id = new_job_id()
    store.create({"id": job_id, "kind": "texture", "owner": owner, "status": "queued", "created_at": now()})
    return job_id


class _Spy:
    """Records each command a client sends (and refuses SCAN and KEYS)."""

    def __init__(self, client, monkeypatch, after=None) -> None:
        self.commands: list[str] = []
        inner = client.execute_command

        def execute(*args, **kwargs):
            name = str(args[0]).upper()
            if name in ("SCAN", "KEYS"):
                raise AssertionError(f"{name} walks the whole keyspace")
            self.commands.append(name)
            result = inner(*args, **kwargs)
            if after is not None:
                after(name)
            return result

        monkeypatch.setattr(client, "execute_command", execute)


def test_live_workers_read_the_worker_set_not_the_keyspace(monkeypatch):
    r = fakeredis.FakeStrictRedis()
    store = JobStore(r)
    pipe = r.pipeline(transaction=False)
    for i in range(20_000):  # unrelated keys, some of them looking like worker keys of another prefix
        pipe.set(f"other:worker:{i}" if i % 2 else f"meshtex:job:{i}", "x")
    pipe.execute()
    store.beat("w1", {"name": "w1", "model_loaded": True}, 20)
    store.beat("w2", {"name": "w2", "model_loaded": True}, 20)
    r.delete(store.k_worker("w2"))  # its key expired: a dead worker
    spy = _Spy(r, monkeypatch)
    assert [w["name"] for w in store.live_workers()] == ["w1"]
    assert len(spy.commands) <= 3  # the set, its members' keys, and dropping the dead one
    assert r.zrange(store.k_workers, 0, -1) == [b"w1"]  # the dead member was removed on read
    spy.commands.clear()
    assert [w["name"] for w in store.live_workers()] == ["w1"]
    assert spy.commands == ["ZRANGE", "MGET"]
    store.drop_worker("w1")
    assert store.live_workers() == [] and r.zcard(store.k_workers) == 0


def test_a_beat_refreshes_only_its_own_running_job():
    store = JobStore(fakeredis.FakeStrictRedis())
    mine, other = _job(store), _job(store)
    assert store.transition(mine, ["queued"], "running", worker="w1", heartbeat_at=1.0)
    assert store.transition(other, ["queued"], "running", worker="w2", heartbeat_at=1.0)
    store.beat("w1", {"name": "w1"}, 20, mine)
    store.beat("w1", {"name": "w1"}, 20, other)  # not w1's job: left alone
    assert store.get(mine)["heartbeat_at"] > now() - 5
    assert store.get(other)["heartbeat_at"] == 1.0
    assert json.loads(store.r.get(store.k_worker("w1")))["name"] == "w1"
    assert 0 < store.r.ttl(store.k_worker("w1")) <= 20


def test_a_job_that_finishes_while_it_is_deleted_leaves_the_counts_right(monkeypatch):
    server = fakeredis.FakeServer()
    store = JobStore(fakeredis.FakeStrictRedis(server=server))
    worker = JobStore(fakeredis.FakeStrictRedis(server=server))
    job_id = _job(store)
    assert worker.transition(job_id, ["queued"], "running", worker="w1")
    finished = []

    def finish_now(command: str) -> None:  # the worker ends the job right after delete's first read
        if not finished and not command.startswith("SCRIPT"):
            finished.append(worker.transition(job_id, ["running"], "succeeded", owner_worker="w1"))

    _Spy(store.r, monkeypatch, after=finish_now)
    store.delete(job_id, "alice")
    assert finished == [False]  # the delete was one step: nothing left to finish
    assert all(v == 0 for v in store.status_counts().values())
    for status in ("queued", "running", "succeeded"):
        assert store.r.zcard(store.k_by_status("alice", status)) == 0
        assert store.r.zcard(store.k_by_status(None, status)) == 0
    assert not store.r.exists(store.k_job(job_id), store.k_events(job_id))


def test_an_event_after_a_delete_does_not_recreate_the_stream():
    store = JobStore(fakeredis.FakeStrictRedis(), ttl_s=3600, events_max_len=10)
    job_id = _job(store)
    first = store.add_event(job_id, "status", {"status": "queued"})
    assert first and store.read_events(job_id)[0][1:] == ("status", {"status": "queued"})
    assert 0 < store.r.ttl(store.k_events(job_id)) <= 3600
    for i in range(15):
        store.add_event(job_id, "log", {"i": i})
    assert store.r.xlen(store.k_events(job_id)) == 10  # still capped exactly
    store.delete(job_id, "alice")
    assert store.add_event(job_id, "progress", {"stage": "bake"}) is None
    assert not store.r.exists(store.k_events(job_id))


@pytest.mark.parametrize("status", ["queued", "running"])
def test_delete_clears_every_index(status):
    store = JobStore(fakeredis.FakeStrictRedis())
    job_id = _job(store)
    if status == "running":
        assert store.transition(job_id, ["queued"], "running", worker="w1")
    store.delete(job_id, "alice")
    assert store.status_counts()[status] == 0
    assert store.running_ids() == [] and store.queued_ids() == [] and store.active_count("alice") == 0
    assert store.list("alice") == ([], None) and store.list(None, status=status) == ([], None)
