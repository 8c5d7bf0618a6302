"""Webhooks signed the Standard Webhooks way, with URL checks against internal addresses."""

from __future__ import annotations

import base64
import hashlib
import hmac
import ipaddress
import json
import socket
import time
import uuid
from urllib.parse import urlsplit


class WebhookURLError(ValueError):
    """The webhook URL is malformed or points at an address that is not allowed."""


def check_webhook_url(url: str, allow_hosts: set[str], *, resolve: bool = True) -> None:
    """Refuse non-HTTP(S) URLs and hosts resolving to any address that is not globally routable
    (loopback, private, carrier-grade NAT, link-local, reserved), unless the host is allow-listed."""
    try:
        parts = urlsplit(url)
        port = parts.port
        host = (parts.hostname or "").lower()
    except ValueError as exc:
        raise WebhookURLError(f"webhook_url is not a valid URL ({exc}): {url[:200]!r}") from None
    if parts.scheme not in ("http", "https") or not host:
        raise WebhookURLError(f"webhook_url must be an http(s) URL with a host, got {url[:200]!r}")
    if host in allow_hosts:
        return
    try:
        addrs = [ipaddress.ip_address(host)]
    except ValueError:
        if not resolve:
            return
        try:
            infos = socket.getaddrinfo(host, port or 443, proto=socket.IPPROTO_TCP)
        except socket.gaierror as exc:
            raise WebhookURLError(f"webhook host {host!r} does not resolve") from exc
        addrs = [ipaddress.ip_address(info[4][0]) for info in infos]
    for addr in addrs:
        if not addr.is_global or addr.is_multicast:
            raise WebhookURLError(f"webhook host {host!r} resolves to a non-public address ({addr})")


def _secret_bytes(secret: str) -> bytes:
    if secret.startswith("whsec_"):
        return base64.b64decode(secret[len("whsec_") :])
    return secret.encode()


def sign(secret: str, msg_id: str, timestamp: int, body: bytes) -> str:
    """``v1,<base64 HMAC-SHA256 of "{id}.{timestamp}.{body}">`` (Standard Webhooks)."""
    to_sign = f"{msg_id}.{timestamp}.".encode() + body
    digest = hmac.new(_secret_bytes(secret), to_sign, hashlib.sha256).digest()
    return "v1," + base64.b64encode(digest).decode()


def verify(secret: str, headers: dict[str, str], body: bytes, tolerance_s: int = 300) -> bool:
    """Check a delivery as a receiver would."""
    msg_id, ts = headers.get("webhook-id", ""), headers.get("webhook-timestamp", "0")
    if abs(time.time() - int(ts)) > tolerance_s:
        return False
    expected = sign(secret, msg_id, int(ts), body)
    return any(hmac.compare_digest(expected, s) for s in headers.get("webhook-signature", "").split())


def build_delivery(secret: str | None, event: str, payload: dict) -> tuple[dict[str, str], bytes]:
    body = json.dumps({"type": f"job.{event}", "timestamp": int(time.time()), "data": payload}).encode()
    msg_id = f"msg_{uuid.uuid4().hex}"
    ts = int(time.time())
    headers = {"content-type": "application/json", "webhook-id": msg_id, "webhook-timestamp": str(ts)}
    if secret:
        headers["webhook-signature"] = sign(secret, msg_id, ts, body)
    return headers, body
