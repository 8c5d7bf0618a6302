"""``meshtex submit``'s client side: it writes only the artifacts it expects, inside --out, and backs off
while the server is down instead of spinning."""

from __future__ import annotations

import httpx

from cli.client import follow, safe_artifacts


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


def test_submit_retries_a_refused_post_with_one_idempotency_key_and_the_options_as_params(tmp_path):
    import argparse
    import json

    from cli.client import submit
    from cli.main import build_parser

    mesh = tmp_path / "m.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    posts: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        posts.append(request)
        if len(posts) == 1:
            raise httpx.ConnectError("connection reset")
        if len(posts) == 2:
            return httpx.Response(503, json={"code": "queue_unavailable"}, headers={"Retry-After": "3"})
        return httpx.Response(202, json={"id": "j", "status": "queued"})

    args = build_parser().parse_args(
        ["submit", str(mesh), "--prompt", "a donut", "--steps", "3", "--no-invert", "--outputs", "glb,png"]
    )
    assert isinstance(args, argparse.Namespace)
    waits: list[float] = []
    assert submit(args, transport=httpx.MockTransport(handler), sleep=waits.append) == 0
    assert len(posts) == 3 and len({p.headers["idempotency-key"] for p in posts}) == 1
    assert waits[0] == 0.5 and waits[1] >= 3.0  # backoff, and the server's Retry-After
    body = posts[-1].read().decode()
    params = json.loads(body.split('name="params"')[1].split("\r\n\r\n", 1)[1].split("\r\n--")[0])
    assert params == {"prompt": "a donut", "steps": 3, "invert": False, "outputs": ["glb", "png"]}


def test_a_bad_option_is_refused_by_the_parser_before_any_request():
    import pytest

    from cli.main import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["submit", "m.obj", "--prompt", "x", "--scheduler", "bogus"])
    with pytest.raises(SystemExit):
        build_parser().parse_args(["texture", "m.obj", "--out", "o", "--prompt", "x", "--view-chunk", "many"])


def test_downloads_follow_a_redirect_to_a_presigned_url_without_the_api_key(tmp_path):
    """MESHTEX_ARTIFACT_REDIRECT: the artifact is a 307 to the object store; the download follows it,
    and the API key does not travel to the store's origin."""
    from cli.client import _download

    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        if request.url.host == "meshtex.test":
            return httpx.Response(
                307, headers={"Location": "http://store.test/b/texture.png?X-Amz-Signature=s"}
            )
        return httpx.Response(200, content=b"\x89PNG\r\n\x1a\nbytes")

    client = httpx.Client(
        base_url="http://meshtex.test",
        headers={"Authorization": "Bearer secret"},
        transport=httpx.MockTransport(handler),
    )
    _download(client, "/v1/jobs/j/artifacts/texture.png", tmp_path / "texture.png")
    assert (tmp_path / "texture.png").read_bytes() == b"\x89PNG\r\n\x1a\nbytes"
    assert [r.url.host for r in seen] == ["meshtex.test", "store.test"]
    assert "authorization" not in seen[1].headers


def test_submit_says_the_servers_warnings_before_the_job_runs(tmp_path, capsys):
    from cli.client import submit
    from cli.main import build_parser
    from engine.costs import texture_size_advice
    from engine.params import TextureParams

    mesh = tmp_path / "m.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    advice = texture_size_advice(TextureParams(prompt="a box", texture_size=4096))

    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(202, json={"id": "j", "status": "queued", "warnings": [advice]})

    args = build_parser().parse_args(["submit", str(mesh), "--prompt", "a box", "--texture-size", "4096"])
    assert submit(args, transport=httpx.MockTransport(handler), sleep=lambda s: None) == 0
    err = capsys.readouterr().err
    assert "warning [texture_size_beyond_views]: texture_size 4096" in err
    assert "2048 holds the same detail" in err


def test_submit_sends_concept_art_as_parts_named_by_file_name_alone(tmp_path, stack, glctx, capsys):
    """``--reference front=PATH`` sends the image as a part beside the mesh; the server keeps the file
    name, never the local path, and checks the image before it queues the job."""
    import json

    from cli.client import submit
    from cli.main import build_parser
    from engine.io.glb import mesh_glb_bytes
    from engine.io.samples import concept_art as render
    from engine.io.samples import cup
    from service.testing.stack import KEYS

    shape = cup(segments=24)
    mesh = tmp_path / "cup.glb"
    mesh.write_bytes(mesh_glb_bytes(shape, shape.materials[0].image[..., :3]))
    art = tmp_path / "art" / "front.png"
    art.parent.mkdir()
    art.write_bytes(render(glctx, shape, (0, 0)))

    def forward(request: httpx.Request) -> httpx.Response:  # the client's requests, to the real app
        resp = stack.client.request(
            request.method, request.url.path, headers=request.headers, content=request.read()
        )
        return httpx.Response(resp.status_code, headers=resp.headers, content=resp.content)

    base = ["submit", str(mesh), "--prompt", "a cup", "--model", "tiny", "--api-key", KEYS["alice"]]
    args = build_parser().parse_args([*base, "--reference", f"front={art}"])
    assert submit(args, transport=httpx.MockTransport(forward)) == 0
    job_id = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["id"]
    rec = stack.app.state.store.get(job_id)
    assert rec["params"]["references"] == [{"view": "front", "image": "front.png", "look": None}]
    assert list(rec["reference_keys"]) == ["front.png"] and str(tmp_path) not in json.dumps(rec["params"])
    missing = build_parser().parse_args([*base, "--reference", f"front={tmp_path / 'none.png'}"])
    assert submit(missing, transport=httpx.MockTransport(forward)) == 2
    assert "error [reference_missing]" in capsys.readouterr().err
