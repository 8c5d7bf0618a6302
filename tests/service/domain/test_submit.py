"""Accepting a job on fakeredis: the record and its queue entry, Idempotency-Key replays and conflicts,
the active-job cap, and a queue that refuses."""

from __future__ import annotations

import fakeredis
import pytest

from service.domain.queue import end_job, rq_queue
from service.domain.schemas import ImagesJobParams, TextureJobParams
from service.domain.store import JobStore, new_job_id
from service.domain.submit import (
    IdempotencyKeyReused,
    IdempotentJobGone,
    QueueUnavailable,
    StoredInput,
    Submission,
    TooManyActiveJobs,
    submit,
)


@pytest.fixture
def store() -> JobStore:
    return JobStore(fakeredis.FakeRedis(), prefix="meshtex")


def _texture(prompt: str = "a donut", sha: str = "ab" * 32) -> Submission:
    return Submission(
        kind="texture",
        params=TextureJobParams(prompt=prompt),
        input=StoredInput("m.obj", "jobs/x/input/m.obj", sha),
        webhook_url="https://hooks.example.com/x",
        webhook_events=("terminal",),
    )


def _submit(store: JobStore, sub: Submission, key: str | None = None, max_active: int = 10):
    return submit(
        store,
        queue_name="meshtex",
        owner="alice",
        job_id=new_job_id(),
        submission=sub,
        max_active=max_active,
        idempotency_key=key,
    )


def test_a_submission_becomes_a_queued_record_on_the_rq_queue(store):
    accepted = _submit(store, _texture())
    rec = accepted.record
    assert not accepted.replayed and rec["status"] == "queued" and rec["owner"] == "alice"
    assert rec["params"]["prompt"] == "a donut" and rec["params"]["guidance_scale"] == 7.5
    assert rec["input_key"] == "jobs/x/input/m.obj" and rec["webhook_events"] == ["terminal"]
    assert rq_queue(store.r, "meshtex").job_ids == [rec["rq_id"]]
    images = _submit(store, Submission(kind="images", params=ImagesJobParams(prompts=["a", "b"])))
    assert images.record["kind"] == "images" and not images.record.get("input_key")


def test_the_same_key_and_payload_replays_the_first_job_and_another_payload_is_refused(store):
    first = _submit(store, _texture(), key="k1")
    again = _submit(store, _texture(), key="k1")
    assert again.replayed and again.record["id"] == first.record["id"]
    assert len(rq_queue(store.r, "meshtex").job_ids) == 1  # nothing queued twice
    with pytest.raises(IdempotencyKeyReused):
        _submit(store, _texture(prompt="a bagel"), key="k1")
    with pytest.raises(IdempotencyKeyReused):
        _submit(store, _texture(sha="cd" * 32), key="k1")  # another file
    store.delete(first.record["id"], "alice")
    with pytest.raises(IdempotentJobGone):
        _submit(store, _texture(), key="k1")


def test_the_active_job_cap_counts_queued_and_running_jobs(store):
    for _ in range(2):
        _submit(store, _texture(), max_active=2)
    with pytest.raises(TooManyActiveJobs):
        _submit(store, _texture(), max_active=2)


def test_a_queue_that_refuses_fails_the_record_and_a_retry_with_the_key_makes_a_new_job(store, monkeypatch):
    import service.domain.queue as queue

    real = queue.enqueue
    monkeypatch.setattr(queue, "enqueue", lambda *a, **k: (_ for _ in ()).throw(ConnectionError("down")))
    with pytest.raises(QueueUnavailable):
        _submit(store, _texture(), key="k1")
    (job_id,) = [j.decode() for j in store.r.zrange(store.k_all, 0, -1)]
    rec = store.get(job_id)
    assert rec["status"] == "failed" and rec["error"]["code"] == "enqueue_failed"
    monkeypatch.setattr(queue, "enqueue", real)  # the queue is back: the same key is a new try
    again = _submit(store, _texture(), key="k1")
    assert not again.replayed and again.record["id"] != job_id and again.record["status"] == "queued"


def test_a_job_ends_once_with_one_terminal_event_and_one_terminal_webhook(store):
    job_id = _submit(store, _texture()).record["id"]
    assert store.transition(job_id, ["queued"], "running", worker="w1")
    assert end_job(store, job_id, ["running"], "succeeded", owner_worker="w1", artifacts=["model.glb"])
    assert not end_job(store, job_id, ["running"], "failed", {"code": "x", "message": "late"})
    rec = store.get(job_id)
    assert rec["status"] == "succeeded" and rec["finished_at"] and rec["artifacts"] == ["model.glb"]
    kinds = [f[b"type"].decode() for _id, f in store.r.xrange(store.k_events(job_id))]
    assert kinds.count("terminal") == 1
    assert store.r.llen("meshtex:webhooks") == 1
