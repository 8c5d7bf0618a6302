"""Webhook delivery off the GPU path: a queue in Redis, a sender with bounded concurrency per
destination host, retries with backoff.

Deliveries are queued on one list; each sender routes them onto one list per destination host
(``host:port``) and starts at most ``webhook_host_concurrency`` deliveries at once per host, so a slow
or tarpitting receiver holds only its own slots while every other host's deliveries go on. Progress
deliveries are never retried and never pile up: each job keeps only its latest one waiting (a newer one
replaces it), and a failed one is dropped, since the next progress (or the terminal event) supersedes
it. Deliveries to one host may arrive out of order; each carries the job's status and a timestamp.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from urllib.parse import urlsplit

from service.domain.jobview import job_public
from service.domain.settings import Settings
from service.domain.store import webhook_keys, webhook_route_keys
from service.domain.webhooks import Target, WebhookURLError, build_delivery, resolve_webhook

log = logging.getLogger("meshtex.webhooks")
BACKOFF_S = (1, 5, 30, 120, 600, 1800)
# deliveries in flight at once from one sender, over all hosts
MAX_IN_FLIGHT = 32
NOT_RETRIED = ("progress",)

# take the next delivery of a host's list; a host whose list is empty leaves the set (atomically, so a
# delivery routed meanwhile, which adds its host again after its push, is never stranded)
_TAKE = """
local v = redis.call('LPOP', KEYS[1])
if not v then redis.call('SREM', KEYS[2], ARGV[1]) end
return v
"""

# the latest progress delivery of a job, taken once: later tokens of the same job find nothing
_TAKE_PROGRESS = """
local v = redis.call('HGET', KEYS[1], ARGV[1])
if v then redis.call('HDEL', KEYS[1], ARGV[1]) end
return v
"""


def host_key(url: str) -> str:
    """``host:port`` of a webhook URL (the unit of concurrency); ``invalid`` for one that is not a URL
    (its delivery is dropped, with a warning, when it is sent)."""
    try:
        parts = urlsplit(url)
        port = parts.port or (443 if parts.scheme == "https" else 80)
        host = (parts.hostname or "").lower()
    except ValueError:
        return "invalid"
    return f"{host}:{port}" if host else "invalid"


def queue_delivery(redis, prefix: str, rec: dict, event: str) -> None:
    """Queue the job (as the API shows it) for its webhook; a sender posts it."""
    payload = job_public(rec).model_dump(mode="json")
    item = {
        "url": rec["webhook_url"],
        "event": event,
        "payload": payload,
        "attempt": 0,
        "owner": rec.get("owner"),
    }
    enqueue_delivery(redis, prefix, item, job_id=rec.get("id"))


def enqueue_delivery(redis, prefix: str, item: dict, *, job_id: str | None = None) -> None:
    """Queue one delivery. A progress delivery of ``job_id`` replaces the one of that job still waiting:
    the queue gets a token, and the sender sends whatever delivery is the job's latest when it comes."""
    pending = webhook_keys(prefix)[0]
    if item["event"] in NOT_RETRIED and job_id:
        progress = webhook_route_keys(prefix)[2]
        token = {"url": item["url"], "event": item["event"], "progress_of": job_id}
        pipe = redis.pipeline()
        pipe.hset(progress, job_id, json.dumps(item))
        pipe.rpush(pending, json.dumps(token))
        pipe.execute()
        return
    redis.rpush(pending, json.dumps(item))


class WebhookSender:
    """Routes queued deliveries per destination host, POSTs them signed from a bounded set of threads
    (``webhook_host_concurrency`` per host, ``MAX_IN_FLIGHT`` in all), schedules retries; stops when
    asked."""

    def __init__(self, redis, settings: Settings) -> None:
        self.redis, self.settings = redis, settings
        self._stop = threading.Event()
        self._wake = threading.Event()  # a delivery finished (a slot is free) or the sender stops
        self._thread = threading.Thread(target=self._run, name="meshtex-webhooks", daemon=True)
        self._lock = threading.Lock()
        self._busy: dict[str, int] = {}  # host -> deliveries in flight from this sender
        self._in_flight: set[threading.Thread] = set()
        self._take = redis.register_script(_TAKE)
        self._take_progress = redis.register_script(_TAKE_PROGRESS)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        deadline = time.monotonic() + 5
        self._thread.join(timeout=5)
        with self._lock:
            threads = list(self._in_flight)
        for thread in threads:
            thread.join(timeout=max(0.0, deadline - time.monotonic()))

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()  # before the pass: a slot freed during it wakes the next one at once
            try:
                self.promote_retries()
                routed = self.route()
                started = self.dispatch()
                if not routed and not started:
                    self._wake.wait(0.1)
            except Exception:  # pragma: no cover - keep the thread alive
                log.exception("webhook loop error")
                self._stop.wait(1.0)

    def promote_retries(self) -> None:
        """Deliveries whose retry is due go back to the queue."""
        pending, retry = webhook_keys(self.settings.key_prefix)
        for raw in self.redis.zrangebyscore(retry, "-inf", time.time(), start=0, num=50):
            if self.redis.zrem(retry, raw):
                self.redis.rpush(pending, raw)

    def route(self, limit: int = 200) -> int:
        """Move queued deliveries onto their host's list (no network: never waits on a receiver)."""
        pending, _ = webhook_keys(self.settings.key_prefix)
        hosts, host_list, _ = webhook_route_keys(self.settings.key_prefix)
        moved = 0
        while moved < limit:
            raw = self.redis.lpop(pending)
            if raw is None:
                break
            try:
                host = host_key(json.loads(raw)["url"])
            except (ValueError, KeyError, TypeError):
                log.warning("a malformed webhook delivery was dropped")
                continue
            pipe = self.redis.pipeline()
            pipe.rpush(host_list + host, raw)
            pipe.sadd(hosts, host)
            pipe.execute()
            moved += 1
        return moved

    def dispatch(self) -> int:
        """Start deliveries for every host with free slots; returns how many started."""
        hosts, host_list, progress = webhook_route_keys(self.settings.key_prefix)
        started = 0
        for raw_host in self.redis.smembers(hosts):
            host = raw_host.decode() if isinstance(raw_host, bytes) else raw_host
            while True:
                with self._lock:
                    if (
                        self._busy.get(host, 0) >= self.settings.webhook_host_concurrency
                        or len(self._in_flight) >= MAX_IN_FLIGHT
                    ):
                        break
                raw = self._take(keys=[host_list + host, hosts], args=[host])
                if raw is None:
                    break
                item = json.loads(raw)
                if "progress_of" in item:  # the job's latest progress delivery, if none went yet
                    raw = self._take_progress(keys=[progress], args=[item["progress_of"]])
                    if raw is None:
                        continue
                    item = json.loads(raw)
                self._start(host, item)
                started += 1
        return started

    def _start(self, host: str, item: dict) -> None:
        def send() -> None:
            try:
                self.deliver(item)
            except Exception:  # pragma: no cover - one delivery's failure is logged, never fatal
                log.exception("webhook delivery to %s failed", host)
            finally:
                with self._lock:
                    self._busy[host] -= 1
                    if not self._busy[host]:
                        del self._busy[host]
                    self._in_flight.discard(thread)
                self._wake.set()

        thread = threading.Thread(target=send, name=f"meshtex-webhook-{host}", daemon=True)
        with self._lock:
            self._busy[host] = self._busy.get(host, 0) + 1
            self._in_flight.add(thread)
        thread.start()

    def deliver(self, item: dict) -> bool:
        """POST one delivery, signed with its job owner's secret, to the addresses its host resolves to
        now (checked, then connected to: a DNS answer that changes between the check and the connection
        cannot redirect it); the response is read up to a byte cap within one total deadline. A failed
        delivery is retried with backoff, except a progress one (a later one supersedes it)."""
        _, retry = webhook_keys(self.settings.key_prefix)
        try:
            target = resolve_webhook(item["url"], self.settings.webhook_hosts)
        except WebhookURLError as exc:
            log.warning("webhook to %s dropped: %s", item["url"], exc)
            return False
        headers, body = build_delivery(
            self.settings.secret_for(item.get("owner")), item["event"], item["payload"]
        )
        status, reason = post_pinned(
            target,
            headers,
            body,
            deadline_s=self.settings.webhook_deadline_s,
            max_response_bytes=self.settings.webhook_max_response_bytes,
        )
        if status is not None and 200 <= status < 300:
            return True
        if item["event"] in NOT_RETRIED:
            log.info("progress webhook to %s failed (%s); not retried", item["url"], reason)
            return False
        item["attempt"] += 1
        if item["attempt"] >= self.settings.webhook_max_attempts:
            log.warning("webhook to %s failed %d times (%s); giving up", item["url"], item["attempt"], reason)
            return False
        delay = BACKOFF_S[min(item["attempt"] - 1, len(BACKOFF_S) - 1)]
        self.redis.zadd(retry, {json.dumps(item): time.time() + delay})
        return False


def post_pinned(
    target: Target, headers: dict, body: bytes, *, deadline_s: float, max_response_bytes: int
) -> tuple[int | None, str]:
    """(status or None, reason). Connects to each checked address in turn, keeping the URL's host for
    the Host header and TLS (SNI and the certificate check); never follows redirects."""
    from urllib.parse import urlsplit, urlunsplit

    import httpx

    parts = urlsplit(target.url)
    addresses = target.addresses or (None,)
    reason = "no address"
    deadline = time.monotonic() + deadline_s
    for address in addresses:
        left = deadline - time.monotonic()
        if left <= 0:
            return None, "deadline"
        url, extensions, send_headers = target.url, {}, dict(headers)
        if address is not None:
            ip = f"[{address}]" if ":" in address else address
            url = urlunsplit((parts.scheme, f"{ip}:{target.port}", parts.path or "/", parts.query, ""))
            default = 443 if target.scheme == "https" else 80
            send_headers["host"] = target.host if target.port == default else f"{target.host}:{target.port}"
            extensions["sni_hostname"] = target.host
        client = httpx.Client(timeout=httpx.Timeout(left), follow_redirects=False)
        timer = threading.Timer(left, client.close)  # one deadline for the whole exchange
        timer.start()
        try:
            request = client.build_request(
                "POST", url, content=body, headers=send_headers, extensions=extensions
            )
            resp = client.send(request, stream=True)
            try:
                read = 0
                for chunk in resp.iter_raw():
                    read += len(chunk)
                    if read > max_response_bytes or time.monotonic() > deadline:
                        break
                return resp.status_code, f"HTTP {resp.status_code}"
            finally:
                resp.close()
        except (httpx.HTTPError, RuntimeError, OSError) as exc:
            reason = type(exc).__name__
        finally:
            timer.cancel()
            client.close()
    return None, reason
