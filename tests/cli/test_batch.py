"""A batch's own parts: which meshes a command names, the keys that make a re-run find its jobs, one
folder per mesh, and the 429s it waits out (against a mock server)."""

from __future__ import annotations

import json

import httpx

from cli.batch import expand, idempotency_key, out_names, run_batch
from cli.main import build_parser


def test_paths_folders_and_globs_name_each_mesh_once(tmp_path):
    (tmp_path / "a" / "deep").mkdir(parents=True)
    for name in ("a/x.glb", "a/deep/y.OBJ", "a/notes.txt", "b.ply"):
        (tmp_path / name).write_bytes(b"x")
    found = expand([str(tmp_path / "a"), str(tmp_path / "*.ply"), str(tmp_path / "a" / "x.glb")])
    assert [p.relative_to(tmp_path).as_posix() for p in found] == ["a/deep/y.OBJ", "a/x.glb", "b.ply"]


def test_the_key_follows_the_bytes_and_the_parameters(tmp_path):
    mesh, art = tmp_path / "m.glb", tmp_path / "front.png"
    mesh.write_bytes(b"mesh")
    art.write_bytes(b"art")
    key = idempotency_key(mesh, {"prompt": "a", "steps": 3}, [art])
    assert key == idempotency_key(mesh, {"steps": 3, "prompt": "a"}, [art])  # the order of keys is not
    assert key != idempotency_key(mesh, {"prompt": "b", "steps": 3}, [art])
    assert key != idempotency_key(mesh, {"prompt": "a", "steps": 3}, [art], attempt=1)  # --retry-failed
    art.write_bytes(b"other art")
    assert key != idempotency_key(mesh, {"prompt": "a", "steps": 3}, [art])


def test_two_meshes_of_one_stem_get_folders_of_their_own(tmp_path):
    a, b, c = tmp_path / "a" / "chair.glb", tmp_path / "b" / "chair.glb", tmp_path / "table.obj"
    names = out_names([a, b, c])
    assert names[str(c.resolve())] == "table" and len(set(names.values())) == 3
    assert all(n.startswith("chair-") for k, n in names.items() if "chair" in k)


def test_a_batch_backs_off_a_5xx_waits_out_429s_and_counts_what_failed(tmp_path, capsys):
    for name in ("a.obj", "b.obj"):
        (tmp_path / name).write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    refused = {"n": 0}

    def handler(request: httpx.Request) -> httpx.Response:
        if request.method == "POST":
            body = request.read()
            if b'filename="a.obj"' in body:
                refused["n"] += 1
                if refused["n"] == 1:  # a server in trouble: backed off, a few times at most
                    return httpx.Response(503, json={"code": "queue_unavailable"})
                if refused["n"] <= 3:  # the key's cap: twice, asking for 3 s
                    return httpx.Response(
                        429, json={"code": "too_many_active_jobs"}, headers={"Retry-After": "3"}
                    )
                return httpx.Response(202, json={"id": "ja", "status": "queued"})
            return httpx.Response(422, json={"code": "parse_error", "detail": "not a mesh"})
        return httpx.Response(200, json={"id": "ja", "status": "succeeded", "artifacts": {}})

    out = tmp_path / "out"
    args = build_parser().parse_args(
        ["submit", str(tmp_path / "a.obj"), str(tmp_path / "b.obj"), "--prompt", "x", "--out", str(out)]
    )
    waits: list[float] = []
    code = run_batch(args, expand(args.mesh), transport=httpx.MockTransport(handler), sleep=waits.append)
    assert code == 1 and waits[:3] == [0.5, 3.0, 3.0]
    manifest = {
        e["mesh"].rsplit("/", 1)[-1]: e for e in json.loads((out / "batch.json").read_text())["meshes"]
    }
    assert manifest["a.obj"]["status"] == "succeeded" and manifest["a.obj"]["job_id"] == "ja"
    assert manifest["b.obj"]["status"] == "rejected" and manifest["b.obj"]["error_code"] == "parse_error"
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["failed"] == 1
