"""Queue mechanics on fakeredis: the reaper, webhook signing and delivery, graceful requeue, layering."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import ClassVar

import fakeredis
import pytest

from service.domain.queue import reap_lost_jobs, rq_queue
from service.domain.settings import Settings
from service.domain.store import JobStore, now
from service.domain.webhooks import build_delivery, check_webhook_url, sign, verify
from service.domain.webhooks_sender import WebhookSender
from tests.service.helpers import running_job


def test_reaper_requeues_a_job_whose_worker_died():
    r = fakeredis.FakeStrictRedis()
    store = JobStore(r)
    job_id = running_job(store, attempts=1)
    assert reap_lost_jobs(store, "meshtex", max_attempts=3) == [job_id]
    rec = store.get(job_id)
    assert rec["status"] == "queued" and rec["attempts"] == 1
    assert rq_queue(r, "meshtex").count == 1
    assert reap_lost_jobs(store, "meshtex", max_attempts=3) == []  # not running any more


def test_reaper_fails_a_job_lost_too_often_and_spares_live_workers():
    r = fakeredis.FakeStrictRedis()
    store = JobStore(r)
    job_id = running_job(store, attempts=3)
    reap_lost_jobs(store, "meshtex", max_attempts=3)
    rec = store.get(job_id)
    assert rec["status"] == "failed" and rec["error"]["code"] == "worker_lost"
    assert [e[1] for e in store.read_events(job_id)] == ["terminal"]
    r2 = fakeredis.FakeStrictRedis()
    store2 = JobStore(r2)
    alive = running_job(store2, attempts=1, worker="w1")
    r2.set(store2.k_worker("w1"), json.dumps({"name": "w1"}), ex=10)
    assert reap_lost_jobs(store2, "meshtex", max_attempts=3) == []
    assert store2.get(alive)["status"] == "running"


def test_status_changes_are_exclusive():
    store = JobStore(fakeredis.FakeStrictRedis())
    job_id = running_job(store, attempts=1)
    assert store.transition(job_id, ["running"], "canceled")
    assert not store.transition(job_id, ["running"], "succeeded")  # a late finisher loses
    assert store.get(job_id)["status"] == "canceled"
    assert store.status_counts() == {"queued": 0, "running": 0, "canceled": 1}


def test_standard_webhooks_signature_vector():
    # the test vector of the Standard Webhooks specification
    secret = "whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw"
    body = b'{"test": 2432232314}'
    assert sign(secret, "msg_p5jXN8AQM9LWM0D4loKWxJek", 1614265330, body) == (
        "v1,g0hM9SsE+OTPJTGt/tmIKtSyZlE3uFJELVlNIOLJ1OE="
    )
    headers, payload = build_delivery(secret, "terminal", {"id": "x"})
    assert verify(secret, headers, payload)
    assert not verify(secret, headers, payload + b" ")


def test_webhook_url_checks():
    for bad in (
        "http://localhost/x",
        "http://127.0.0.1/x",
        "http://[::1]/x",
        "http://192.168.1.2/x",
        "file:///etc",
    ):
        with pytest.raises(ValueError):
            check_webhook_url(bad, set())
    check_webhook_url("http://127.0.0.1:9999/hook", {"127.0.0.1"})  # allow-listed
    check_webhook_url("https://93.184.215.14/hook", set(), resolve=False)


class _Hook(BaseHTTPRequestHandler):
    received: ClassVar[list] = []
    status = 200

    def do_POST(self):
        body = self.rfile.read(int(self.headers["content-length"]))
        _Hook.received.append(({k.lower(): v for k, v in self.headers.items()}, body))
        self.send_response(_Hook.status)
        self.end_headers()

    def log_message(self, *args):
        pass


@pytest.fixture
def hook_server():
    server = HTTPServer(("127.0.0.1", 0), _Hook)
    _Hook.received = []
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_port}/hook"
    server.shutdown()


def test_webhook_delivery_is_signed_and_retried(hook_server):
    r = fakeredis.FakeStrictRedis()
    settings = Settings(
        webhook_secret="whsec_" + "c2VjcmV0LXNlY3JldC1zZWNyZXQtc2VjcmV0LXNlY3JldA==",
        webhook_allow_hosts="127.0.0.1",
    )
    sender = WebhookSender(r, settings)
    item = {
        "url": hook_server,
        "event": "terminal",
        "payload": {"id": "j1", "status": "succeeded"},
        "attempt": 0,
    }
    _Hook.status = 200
    assert sender.deliver(dict(item))
    headers, body = _Hook.received[-1]
    assert verify(settings.webhook_secret, headers, body)
    assert json.loads(body)["data"]["status"] == "succeeded" and json.loads(body)["type"] == "job.terminal"
    _Hook.status = 500
    assert not sender.deliver(dict(item))
    retry = r.zrange("meshtex:webhooks:retry", 0, -1, withscores=True)
    assert len(retry) == 1 and retry[0][1] > time.time()
    assert json.loads(retry[0][0])["attempt"] == 1


def test_rq_failure_of_an_old_attempt_leaves_the_record_alone():
    from types import SimpleNamespace

    from worker import context
    from worker.tasks import on_rq_failure

    r = fakeredis.FakeStrictRedis()
    store = JobStore(r)
    job_id = running_job(store, attempts=1)
    store.update(job_id, rq_id="current-attempt")
    ctx = SimpleNamespace(store=store)
    context.register(ctx)
    try:
        on_rq_failure(
            SimpleNamespace(args=[job_id], id="old-attempt"), r, RuntimeError, RuntimeError("x"), None
        )
        assert store.get(job_id)["status"] == "running"
        on_rq_failure(
            SimpleNamespace(args=[job_id], id="current-attempt"), r, RuntimeError, RuntimeError("x"), None
        )
        assert store.get(job_id)["status"] == "failed"
    finally:
        context.unregister()


def _queued_record(store: JobStore, job_id: str) -> str:
    """A queued record created 100 s ago, never enqueued."""
    store.create(
        {
            "id": job_id,
            "owner": "o",
            "kind": "texture",
            "status": "queued",
            "created_at": now() - 100,
            "params": {},
            "attempts": 0,
        }
    )
    return job_id


def test_a_queued_job_whose_queue_entry_vanished_is_queued_again():
    from service.domain.queue import enqueue_or_fail, requeue_orphans

    r = fakeredis.FakeStrictRedis()
    store = JobStore(r)
    job_id = _queued_record(store, "5b0f1c3e-0000-4000-8000-000000000002")
    assert requeue_orphans(store, "meshtex") == [job_id]  # never enqueued (say the API died in between)
    assert rq_queue(r, "meshtex").count == 1
    assert requeue_orphans(store, "meshtex") == []  # within the grace period, and in the queue
    rq_id = store.get(job_id)["rq_id"]
    r.delete(f"rq:job:{rq_id}")  # RQ's entry is gone (evicted, expired)
    store.update(job_id, enqueued_at=now() - 100)
    assert requeue_orphans(store, "meshtex") == [job_id]
    assert store.get(job_id)["rq_id"] != rq_id
    assert store.transition(job_id, ["queued"], "running", worker="w")
    assert store.queued_ids() == []
    assert enqueue_or_fail  # the same helper the API uses


def test_a_job_taken_by_a_worker_that_died_before_claiming_it_is_queued_again():
    """A worker SIGKILLed between taking the RQ job (RQ marks it started, or it sits in the intermediate
    list) and claiming the record leaves a queued record that no queue holds: it is queued again, and
    only once its worker is seen dead."""
    from rq.job import Job
    from rq.serializers import JSONSerializer

    from service.domain.queue import enqueue_or_fail, requeue_orphans

    r = fakeredis.FakeStrictRedis()
    store = JobStore(r)
    job_id = _queued_record(store, "5b0f1c3e-0000-4000-8000-000000000003")
    assert enqueue_or_fail(store, "meshtex", job_id)
    store.update(job_id, enqueued_at=now() - 100)
    q = rq_queue(r, "meshtex")
    rq_id = store.get(job_id)["rq_id"]
    # taken into the intermediate list (RQ's LMOVE), not yet started: the taker may be alive
    r.lmove(q.key, q.intermediate_queue_key, "RIGHT", "LEFT")
    assert requeue_orphans(store, "meshtex") == []
    assert requeue_orphans(store, "meshtex") == []  # seen there twice, within the grace
    # started by w1, which beats: it is claiming the record
    r.lrem(q.intermediate_queue_key, 0, rq_id)
    job = Job.fetch(rq_id, connection=r, serializer=JSONSerializer)
    job.worker_name = "w1"
    job.set_status("started")
    job.save()
    r.set(store.k_worker("w1"), json.dumps({"model_loaded": True}), ex=20)
    assert requeue_orphans(store, "meshtex") == []
    # w1 dies before claiming: its heartbeat lapses and the job goes back to the queue, once
    r.delete(store.k_worker("w1"))
    assert requeue_orphans(store, "meshtex") == [job_id]
    assert store.get(job_id)["rq_id"] != rq_id and q.count == 1
    assert requeue_orphans(store, "meshtex") == []


def test_a_job_left_in_the_intermediate_list_by_a_dead_worker_is_queued_again():
    """A worker killed right after RQ's LMOVE (before it started the job) leaves the RQ job in the
    queue's intermediate list, which RQ cleans only in a worker's maintenance, minutes later: once it
    has sat there past the grace, it is taken off the list and the record queued again, once."""
    from rq.intermediate_queue import IntermediateQueue

    from service.domain.queue import enqueue_or_fail, requeue_orphans

    r = fakeredis.FakeStrictRedis()
    store = JobStore(r)
    job_id = _queued_record(store, "5b0f1c3e-0000-4000-8000-000000000004")
    assert enqueue_or_fail(store, "meshtex", job_id)
    store.update(job_id, enqueued_at=now() - 100)
    q = rq_queue(r, "meshtex")
    rq_id = store.get(job_id)["rq_id"]
    r.lmove(q.key, q.intermediate_queue_key, "RIGHT", "LEFT")
    assert requeue_orphans(store, "meshtex") == []  # first seen there now: its taker may be alive
    first_seen = IntermediateQueue(q.key, connection=r).get_first_seen_key(rq_id)
    r.set(first_seen, now() - 31)  # and then 31 s go by with no worker starting it
    assert requeue_orphans(store, "meshtex") == [job_id]
    assert r.lrange(q.intermediate_queue_key, 0, -1) == [] and not r.exists(first_seen)
    assert store.get(job_id)["rq_id"] != rq_id and q.count == 1
    assert requeue_orphans(store, "meshtex") == []
