"""``meshtex submit``'s client side: it writes only the artifacts it expects, inside --out, and backs off
while the server is down instead of spinning."""

from __future__ import annotations

import httpx

from service.cli.client import follow, safe_artifacts


def test_only_known_artifact_names_inside_out_from_the_same_server_are_downloaded(tmp_path):
    artifacts = {
        "model.glb": "/v1/jobs/j/artifacts/model.glb",
        "../../.bashrc": "/v1/jobs/j/artifacts/x",
        "evil.sh": "/v1/jobs/j/artifacts/evil.sh",
        "texture.png": "https://elsewhere.example/texture.png",
    }
    assert safe_artifacts(artifacts, tmp_path) == {"model.glb": "/v1/jobs/j/artifacts/model.glb"}


def test_follow_backs_off_while_the_server_fails_then_returns_the_job():
    calls = {"n": 0}

    def handler(request: httpx.Request) -> httpx.Response:
        calls["n"] += 1
        if calls["n"] <= 6:
            return httpx.Response(503, json={"code": "redis_unavailable"})
        if request.url.path.endswith("/events"):
            body = 'id: 1-0\nevent: terminal\ndata: {"status": "succeeded"}\n\n'
            return httpx.Response(200, text=body, headers={"content-type": "text/event-stream"})
        return httpx.Response(200, json={"status": "running"})

    waits: list[float] = []
    client = httpx.Client(base_url="http://meshtex.test", transport=httpx.MockTransport(handler))
    assert follow(client, "j", sleep=waits.append) == {"status": "succeeded"}
    assert waits == sorted(waits) and waits[0] == 0.5 and waits[-1] >= 4.0  # doubling, not spinning
