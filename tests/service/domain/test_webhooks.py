"""Webhook delivery against hostile receivers and DNS: resolved once and connected to the checked
address (no rebinding), translated and tunnelled IPv6 refused, one total deadline and a byte cap on the
response, and per-key Standard Webhooks secrets that the standardwebhooks library itself verifies."""

from __future__ import annotations

import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import ClassVar

import pytest

from service.domain.settings import Settings
from service.domain.webhooks import WebhookURLError, build_delivery, new_secret, resolve_webhook
from service.domain.webhooks_sender import post_pinned

REAL_GETADDRINFO = socket.getaddrinfo


class _Hook(BaseHTTPRequestHandler):
    seen: ClassVar[list[dict]] = []
    slow = False

    def do_POST(self):
        self.rfile.read(int(self.headers.get("content-length", 0)))
        _Hook.seen.append({k.lower(): v for k, v in self.headers.items()})
        self.send_response(200)
        self.end_headers()
        if _Hook.slow:  # a receiver that never stops answering
            try:
                for _ in range(200):
                    self.wfile.write(b"x" * 1024)
                    self.wfile.flush()
                    time.sleep(0.05)
            except OSError:
                pass

    def log_message(self, *args):
        pass


@pytest.fixture
def hook():
    _Hook.seen, _Hook.slow = [], False
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Hook)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield server.server_port
    server.shutdown()


def _resolver(answers: list[str], calls: list[str]):
    def fake(host, port, *args, **kwargs):
        if host == "hooks.example.com":
            calls.append(host)
            ip = answers[min(len(calls) - 1, len(answers) - 1)]
            return [(socket.AF_INET, socket.SOCK_STREAM, 6, "", (ip, port))]
        return REAL_GETADDRINFO(host, port, *args, **kwargs)

    return fake


def test_a_dns_answer_that_changes_after_the_check_cannot_redirect_the_delivery(monkeypatch, hook):
    calls: list[str] = []
    # first answer public, every later one the loopback receiver: a rebinding attack
    monkeypatch.setattr(socket, "getaddrinfo", _resolver(["192.0.0.9", "127.0.0.1"], calls))
    monkeypatch.setattr("service.domain.webhooks._forbidden", lambda addr: str(addr) == "127.0.0.1")
    target = resolve_webhook(f"http://hooks.example.com:{hook}/in", set())
    assert target.addresses == ("192.0.0.9",)
    status, _ = post_pinned(target, {}, b"{}", deadline_s=1.0, max_response_bytes=1024)
    assert status is None and _Hook.seen == [] and calls == ["hooks.example.com"]


def test_the_pinned_connection_keeps_the_url_host(monkeypatch, hook):
    monkeypatch.setattr(socket, "getaddrinfo", _resolver(["127.0.0.1"], []))
    monkeypatch.setattr("service.domain.webhooks._forbidden", lambda addr: False)
    target = resolve_webhook(f"http://hooks.example.com:{hook}/in", set())
    status, _ = post_pinned(
        target, {"content-type": "application/json"}, b"{}", deadline_s=5, max_response_bytes=1024
    )
    assert status == 200 and _Hook.seen[-1]["host"] == f"hooks.example.com:{hook}"


@pytest.mark.parametrize(
    "url",
    [
        "http://[64:ff9b::7f00:1]/h",  # NAT64 of 127.0.0.1
        "http://[64:ff9b::a00:1]/h",  # NAT64 of 10.0.0.1
        "http://[2002:7f00:1::1]/h",  # 6to4 of 127.0.0.1
        "http://[::ffff:169.254.169.254]/h",  # IPv4-mapped metadata service
        "http://169.254.169.254/latest/meta-data",
        "http://[::127.0.0.1]/h",  # IPv4-compatible (::/96): "global" to the ipaddress module
        "http://[::ffff:0:7f00:1]/h",  # IPv4-translated (::ffff:0:0:0/96): likewise
        "http://[fec0::1]/h",  # site-local, outside global unicast
    ],
)
def test_translated_tunnelled_and_mapped_internal_addresses_are_refused(url):
    with pytest.raises(WebhookURLError):
        resolve_webhook(url, set())


def test_a_global_unicast_ipv6_address_is_a_webhook_destination():
    assert resolve_webhook("https://[2606:4700:4700::1111]/h", set()).addresses == ("2606:4700:4700::1111",)


def test_a_receiver_that_never_stops_answering_meets_one_deadline(hook):
    _Hook.slow = True
    target = resolve_webhook(f"http://127.0.0.1:{hook}/in", {"127.0.0.1"})
    t0 = time.monotonic()
    status, _ = post_pinned(target, {}, b"{}", deadline_s=1.0, max_response_bytes=10**9)
    assert time.monotonic() - t0 < 2.5 and status in (200, None)
    t0 = time.monotonic()
    post_pinned(target, {}, b"{}", deadline_s=30, max_response_bytes=4096)  # the byte cap ends it
    assert time.monotonic() - t0 < 2.5


def test_each_key_signs_with_its_own_whsec_secret_as_standardwebhooks_verifies():
    from standardwebhooks.webhooks import Webhook, WebhookVerificationError

    alice, bob = new_secret(), new_secret()
    settings = Settings(webhook_secrets=f"alice={alice},bob={bob}")
    headers, body = build_delivery(
        settings.secret_for("alice"), "terminal", {"id": "j", "status": "succeeded"}
    )
    assert Webhook(alice).verify(body, headers)["data"]["status"] == "succeeded"
    with pytest.raises(WebhookVerificationError):
        Webhook(bob).verify(body, headers)
    assert settings.secret_for("carol") is None
    for bad in ("plain-text-secret", "whsec_not*base64", "whsec_c2hvcnQ="):
        with pytest.raises(ValueError, match=r"whsec_|bytes"):
            Settings(webhook_secret=bad)
