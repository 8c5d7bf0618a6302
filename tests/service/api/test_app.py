"""The app's own HTTP surface: /docs (Swagger UI from the package, under the self-only CSP) and 405s
whose Allow lists every method of the path."""

from __future__ import annotations

import re

from service.testing.stack import auth


def test_docs_is_swagger_ui_from_this_origin(stack):
    page = stack.client.get("/docs")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "default-src 'self'" in page.headers["content-security-policy"]
    html = page.text
    assert "<script>" not in html  # no inline script: the CSP allows none for this page
    refs = re.findall(r'(?:src|href)="([^"]+)"', html)
    refs = [r for r in refs if r != "data:,"]  # the icon: none
    assert refs and all(r.startswith("/") and not r.startswith("//") for r in refs), refs
    assets = [r for r in refs if r.startswith("/static/")]
    assert {"/static/vendor/swagger-ui/swagger-ui-bundle.js", "/static/docs.js"} <= set(assets)
    for ref in assets:
        resp = stack.client.get(ref)
        assert resp.status_code == 200 and resp.content, ref
    init = stack.client.get("/static/docs.js").text
    assert '"/openapi.json"' in init and "http" not in init
    assert stack.client.get("/openapi.json").status_code == 200
    assert stack.client.get("/redoc").status_code == 404  # its page would load from a CDN


def test_a_405_lists_every_method_of_the_path(stack):
    for method, path, allowed in (
        ("OPTIONS", "/v1/jobs", "GET, POST"),
        ("PUT", "/v1/jobs", "GET, POST"),
        ("OPTIONS", "/v1/jobs/5b0f1c3e-0000-4000-8000-000000000001", "DELETE, GET"),
        ("POST", "/v1/jobs/5b0f1c3e-0000-4000-8000-000000000001", "DELETE, GET"),
        ("OPTIONS", "/healthz", "GET"),
    ):
        resp = stack.client.request(method, path, headers=auth("alice"))
        assert resp.status_code == 405, (method, path)
        assert resp.headers["allow"] == allowed, (method, path)
        assert resp.headers["content-type"].startswith("application/problem+json")
        assert resp.json()["code"] == "method_not_allowed"
