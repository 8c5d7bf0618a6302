"""Webhooks signed the Standard Webhooks way, with URL checks against internal addresses."""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import ipaddress
import json
import os
import socket
import time
import uuid
from dataclasses import dataclass
from urllib.parse import urlsplit


class WebhookURLError(ValueError):
    """The webhook URL is malformed or points at an address that is not allowed."""


# prefixes that reach IPv4 space through a translator or a tunnel: a way around the address checks
TRANSLATED = (ipaddress.ip_network("64:ff9b::/96"), ipaddress.ip_network("64:ff9b:1::/48"))
TUNNELED = (ipaddress.ip_network("2002::/16"), ipaddress.ip_network("2001::/32"))


@dataclass(frozen=True)
class Target:
    """A checked webhook destination: ``url`` as given, its ``host``, ``port`` and ``scheme``, and the
    ``addresses`` it resolved to, every one of them checked (None: an allow-listed host, resolved by
    the client as usual)."""

    url: str
    scheme: str
    host: str
    port: int
    addresses: tuple[str, ...] | None


GLOBAL_UNICAST_V6 = ipaddress.ip_network("2000::/3")


def _forbidden(addr: ipaddress.IPv4Address | ipaddress.IPv6Address) -> bool:
    if isinstance(addr, ipaddress.IPv6Address):
        if addr.ipv4_mapped is not None:
            return _forbidden(addr.ipv4_mapped)
        # only global unicast (2000::/3): ::a.b.c.d (IPv4-compatible) and ::ffff:0:a.b.c.d
        # (IPv4-translated) count as "global" to the ipaddress module, yet reach the IPv4 address
        if addr not in GLOBAL_UNICAST_V6:
            return True
        if any(addr in net for net in TRANSLATED + TUNNELED):
            return True
    return not addr.is_global or addr.is_multicast


def resolve_webhook(url: str, allow_hosts: set[str], *, resolve: bool = True) -> Target:
    """Parse and check a webhook URL: http(s) with a host, and every address its host resolves to
    globally routable (not loopback, private, carrier-grade NAT, link-local, reserved, NAT64 or 6to4),
    unless the host is allow-listed. Resolved once: the delivery connects to these addresses."""
    try:
        parts = urlsplit(url)
        port = parts.port
        host = (parts.hostname or "").lower()
    except ValueError as exc:
        raise WebhookURLError(f"webhook_url is not a valid URL ({exc}): {url[:200]!r}") from None
    if parts.scheme not in ("http", "https") or not host:
        raise WebhookURLError(f"webhook_url must be an http(s) URL with a host, got {url[:200]!r}")
    port = port or (443 if parts.scheme == "https" else 80)
    if host in allow_hosts:
        return Target(url, parts.scheme, host, port, None)
    try:
        addrs = [ipaddress.ip_address(host)]
    except ValueError:
        if not resolve:
            return Target(url, parts.scheme, host, port, None)
        try:
            infos = socket.getaddrinfo(host, port, proto=socket.IPPROTO_TCP)
        except socket.gaierror as exc:
            raise WebhookURLError(f"webhook host {host!r} does not resolve") from exc
        addrs = [ipaddress.ip_address(info[4][0].split("%")[0]) for info in infos]
    for addr in addrs:
        if _forbidden(addr):
            raise WebhookURLError(f"webhook host {host!r} resolves to a non-public address ({addr})")
    return Target(url, parts.scheme, host, port, tuple(dict.fromkeys(str(a) for a in addrs)))


def check_webhook_url(url: str, allow_hosts: set[str], *, resolve: bool = True) -> None:
    """Refuse a webhook URL that :func:`resolve_webhook` would refuse."""
    resolve_webhook(url, allow_hosts, resolve=resolve)


def check_secret(secret: str, name: str) -> None:
    """A signing secret in the Standard Webhooks form: ``whsec_`` and base64 of at least 24 bytes."""
    if not secret.startswith("whsec_"):
        raise ValueError(f"{name} must be a whsec_<base64> secret (Standard Webhooks), got {secret[:6]!r}...")
    try:
        raw = base64.b64decode(secret[len("whsec_") :], validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ValueError(f"{name} is not whsec_ followed by base64") from exc
    if len(raw) < 24:
        raise ValueError(f"{name} holds {len(raw)} bytes; use at least 24 (e.g. 32 random bytes)")


def new_secret() -> str:
    return "whsec_" + base64.b64encode(os.urandom(32)).decode()


def _secret_bytes(secret: str) -> bytes:
    return base64.b64decode(secret[len("whsec_") :]) if secret.startswith("whsec_") else secret.encode()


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
