"""POST /v1/inspect: a file's materials, read under the upload limits, with nothing kept."""

from __future__ import annotations

from service.testing.stack import auth
from tests.service.helpers import assert_problem


def _inspect(client, data: bytes, name: str, who: str = "alice"):
    return client.post("/v1/inspect", files={"file": (name, data)}, headers=auth(who))


def test_a_files_materials_in_its_order_and_nothing_kept(stack, tmp_path):
    from tests.engine.scenes import write_scene_glb

    data = write_scene_glb(tmp_path / "scene.glb").read_bytes()
    resp = _inspect(stack.client, data, "scene.glb")
    assert resp.status_code == 200, resp.text
    body = resp.json()
    assert body["materials"] == [{"index": 0, "name": "paint"}, {"index": 1, "name": "rubber"}]
    assert body["input_name"] == "scene.glb" and body["size_bytes"] == len(data)
    obj = b"mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nusemtl body\nf 1 2 3\nusemtl glass\nf 2 4 3\n"
    body = _inspect(stack.client, obj, "two.obj").json()
    assert [m["name"] for m in body["materials"]] == ["body", "glass"]
    # no job, and no upload left in the store
    assert stack.client.get("/v1/jobs", headers=auth("alice")).json()["items"] == []
    root = stack.settings.storage_root
    assert not any(p.is_file() for p in root.rglob("*")) if root.exists() else True


def test_what_is_not_a_mesh_is_refused_with_the_uploads_codes(stack):
    assert_problem(
        _inspect(stack.client, b"\x89PNG\r\n\x1a\n" + b"\0" * 64, "x.png"), 415, "unsupported_media_type"
    )
    assert_problem(_inspect(stack.client, b"", "empty.obj"), 422, "no_faces")
    resp = stack.client.post("/v1/inspect", files={"mask": ("m.png", b"x")}, headers=auth("alice"))
    assert_problem(resp, 422, "invalid_request")
    assert stack.client.post("/v1/inspect", files={"file": ("m.obj", b"v 0 0 0\n")}).status_code == 401
