"""The webhook sender: one slow receiver does not hold up another host's deliveries, and progress
deliveries are never retried and never pile up (a newer one replaces the one waiting)."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import fakeredis
import pytest

from service.domain.settings import Settings
from service.domain.store import webhook_keys, webhook_route_keys
from service.domain.webhooks_sender import WebhookSender, enqueue_delivery, host_key
from service.testing.harness import wait_until


class _Receiver:
    """A local HTTP receiver that answers ``status`` after ``delay_s``, recording (time, body)."""

    def __init__(self, delay_s: float = 0.0, status: int = 200) -> None:
        self.delay_s, self.status = delay_s, status
        self.received: list[tuple[float, dict]] = []
        self.open, self.most_open = 0, 0
        lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["content-length"])))
                with lock:
                    outer.open += 1
                    outer.most_open = max(outer.most_open, outer.open)
                time.sleep(outer.delay_s)
                with lock:
                    outer.open -= 1
                    outer.received.append((time.monotonic(), body))
                self.send_response(outer.status)
                self.send_header("content-length", "0")
                self.end_headers()

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_port}/hook"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receivers():
    made: list[_Receiver] = []

    def make(**kwargs) -> _Receiver:
        made.append(_Receiver(**kwargs))
        return made[-1]

    yield make
    for rec in made:
        rec.close()


def _settings(**overrides) -> Settings:
    return Settings(webhook_allow_hosts="127.0.0.1", webhook_deadline_s=10, **overrides)


def _item(url: str, event: str, n: int, job: str = "j") -> dict:
    return {"url": url, "event": event, "payload": {"id": job, "n": n}, "attempt": 0, "owner": None}


@pytest.mark.slow  # >= 10 s: the full tier
def test_a_slow_receiver_does_not_delay_another_hosts_deliveries(receivers):
    slow, fast = receivers(delay_s=3.0), receivers()
    r = fakeredis.FakeStrictRedis()
    sender = WebhookSender(r, _settings(webhook_host_concurrency=1))
    for i in range(4):  # the tarpit's deliveries come first in the queue: 12 s of its time in all
        enqueue_delivery(r, "meshtex", _item(slow.url, "terminal", i, job=f"s{i}"))
    for i in range(3):
        enqueue_delivery(r, "meshtex", _item(fast.url, "terminal", i, job=f"f{i}"))
    start = time.monotonic()
    sender.start()
    try:
        wait_until(lambda: len(fast.received) == 3, 6.0, "the deliveries", interval=0.02)
        fast_done = max(t for t, _ in fast.received) - start
        # all three went while the tarpit held its first delivery (a FIFO sender needs 12 s first)
        assert len(slow.received) <= 1 and fast_done < 3.0, (fast_done, len(slow.received))
        wait_until(lambda: len(slow.received) == 4, 20.0, "the deliveries", interval=0.02)
        assert slow.most_open == 1  # the slow host got one delivery at a time (its concurrency)
        assert sorted(b["data"]["n"] for _, b in fast.received) == [0, 1, 2]
    finally:
        sender.stop()


def test_a_hosts_concurrency_is_bounded(receivers):
    slow = receivers(delay_s=1.0)
    r = fakeredis.FakeStrictRedis()
    sender = WebhookSender(r, _settings(webhook_host_concurrency=2))
    for i in range(4):
        enqueue_delivery(r, "meshtex", _item(slow.url, "terminal", i, job=f"s{i}"))
    sender.start()
    try:
        wait_until(lambda: len(slow.received) == 4, 12.0, "the deliveries", interval=0.02)
        assert slow.most_open == 2  # two at a time, never more
    finally:
        sender.stop()


def test_progress_deliveries_are_not_retried(receivers):
    failing = receivers(status=500)
    r = fakeredis.FakeStrictRedis()
    settings = _settings()
    sender = WebhookSender(r, settings)
    assert not sender.deliver(_item(failing.url, "progress", 1))
    assert len(failing.received) == 1
    assert r.zcard(webhook_keys("meshtex")[1]) == 0  # nothing scheduled to retry
    assert not sender.deliver(_item(failing.url, "terminal", 2))
    assert r.zcard(webhook_keys("meshtex")[1]) == 1  # a terminal one is retried


def test_a_newer_progress_replaces_the_one_waiting(receivers):
    fast = receivers()
    r = fakeredis.FakeStrictRedis()
    for n in range(5):  # five progress events of one job before the sender gets to them
        enqueue_delivery(r, "meshtex", _item(fast.url, "progress", n, job="j1"), job_id="j1")
    enqueue_delivery(r, "meshtex", _item(fast.url, "progress", 0, job="j2"), job_id="j2")
    enqueue_delivery(r, "meshtex", _item(fast.url, "terminal", 9, job="j1"), job_id="j1")
    sender = WebhookSender(r, _settings(webhook_host_concurrency=1))
    sender.start()
    try:
        wait_until(lambda: len(fast.received) == 3, 5.0, "the deliveries", interval=0.02)
        time.sleep(0.3)  # nothing more comes
        got = [(b["data"]["id"], b["type"], b["data"]["n"]) for _, b in fast.received]
        assert len(got) == 3, got
        assert ("j1", "job.progress", 4) in got and ("j2", "job.progress", 0) in got
        assert ("j1", "job.terminal", 9) in got
        hosts, _, progress = webhook_route_keys("meshtex")
        assert r.hlen(progress) == 0 and r.llen(webhook_keys("meshtex")[0]) == 0
        wait_until(lambda: r.scard(hosts) == 0, 2.0, "an emptied host to leave the set", interval=0.02)
    finally:
        sender.stop()


def test_host_key():
    assert host_key("https://Hooks.Example.com/x") == "hooks.example.com:443"
    assert host_key("http://127.0.0.1:8080/x") == "127.0.0.1:8080"
    assert host_key("not a url") == "invalid"
