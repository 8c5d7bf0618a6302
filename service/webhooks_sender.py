"""Webhook delivery off the GPU path: a queue in Redis, a sender thread, retries with backoff."""

from __future__ import annotations

import json
import logging
import threading
import time

from service.settings import Settings
from service.webhooks import WebhookURLError, build_delivery, check_webhook_url

log = logging.getLogger("meshtex.webhooks")
BACKOFF_S = (1, 5, 30, 120, 600, 1800)


def _keys(prefix: str) -> tuple[str, str]:
    return f"{prefix}:webhooks", f"{prefix}:webhooks:retry"


def queue_delivery(redis, prefix: str, rec: dict, event: str) -> None:
    """Queue the job (as the API shows it) for its webhook; the sender thread posts it."""
    from service.app import to_public

    payload = to_public(rec).model_dump(mode="json")
    item = {"url": rec["webhook_url"], "event": event, "payload": payload, "attempt": 0}
    redis.rpush(_keys(prefix)[0], json.dumps(item))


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
        pending, retry = _keys(self.settings.key_prefix)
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
        import httpx

        _, retry = _keys(self.settings.key_prefix)
        try:
            check_webhook_url(item["url"], self.settings.webhook_hosts)
        except WebhookURLError as exc:
            log.warning("webhook to %s dropped: %s", item["url"], exc)
            return False
        headers, body = build_delivery(self.settings.webhook_secret, item["event"], item["payload"])
        try:
            resp = httpx.post(
                item["url"], content=body, headers=headers, timeout=10.0, follow_redirects=False
            )
            if 200 <= resp.status_code < 300:
                return True
            reason = f"HTTP {resp.status_code}"
        except httpx.HTTPError as exc:
            reason = type(exc).__name__
        item["attempt"] += 1
        if item["attempt"] >= self.settings.webhook_max_attempts:
            log.warning("webhook to %s failed %d times (%s); giving up", item["url"], item["attempt"], reason)
            return False
        delay = BACKOFF_S[min(item["attempt"] - 1, len(BACKOFF_S) - 1)]
        self.redis.zadd(retry, {json.dumps(item): time.time() + delay})
        return False
