"""Webhook delivery off the GPU path: a queue in Redis, a sender thread, retries with backoff."""

from __future__ import annotations

import json
import logging
import threading
import time

from service.domain.jobview import job_public
from service.domain.settings import Settings
from service.domain.store import webhook_keys
from service.domain.webhooks import Target, WebhookURLError, build_delivery, resolve_webhook

log = logging.getLogger("meshtex.webhooks")
BACKOFF_S = (1, 5, 30, 120, 600, 1800)


def queue_delivery(redis, prefix: str, rec: dict, event: str) -> None:
    """Queue the job (as the API shows it) for its webhook; the sender thread posts it."""
    payload = job_public(rec).model_dump(mode="json")
    item = {
        "url": rec["webhook_url"],
        "event": event,
        "payload": payload,
        "attempt": 0,
        "owner": rec.get("owner"),
    }
    redis.rpush(webhook_keys(prefix)[0], json.dumps(item))


class WebhookSender:
    """Pops deliveries, POSTs them signed, schedules retries; stops when asked."""

    def __init__(self, redis, settings: Settings) -> None:
        self.redis, self.settings = redis, settings
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="meshtex-webhooks", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        pending, retry = webhook_keys(self.settings.key_prefix)
        while not self._stop.is_set():
            try:
                for raw in self.redis.zrangebyscore(retry, "-inf", time.time(), start=0, num=50):
                    if self.redis.zrem(retry, raw):
                        self.redis.rpush(pending, raw)
                raw = self.redis.lpop(pending)
                if raw is None:
                    self._stop.wait(0.2)
                    continue
                self.deliver(json.loads(raw))
            except Exception:  # pragma: no cover - keep the thread alive
                log.exception("webhook loop error")
                self._stop.wait(1.0)

    def deliver(self, item: dict) -> bool:
        """POST one delivery, signed with its job owner's secret, to the addresses its host resolves to
        now (checked, then connected to: a DNS answer that changes between the check and the connection
        cannot redirect it); the response is read up to a byte cap within one total deadline."""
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
