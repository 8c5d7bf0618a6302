"""Uploads that cost far more than their size, or that used to crash the API: each is refused early
with a stable 4xx code, and the API's memory stays small while it does so."""

from __future__ import annotations

import io
import json
import tracemalloc
import zipfile

import numpy as np
import pytest
from PIL import Image

from engine.errors import MeshError
from engine.io.mesh import load_mesh
from engine.io.samples import torus
from service.testing.stack import FAST, auth, make_stack
from tests.service.helpers import OBJ, assert_problem, post


def _glb(nodes: int, materials: int = 1, image: bytes | None = None) -> bytes:
    """One 1,280-face mesh used by ``nodes`` nodes; ``materials`` primitives' materials share ``image``."""
    from pygltflib import (
        GLTF2,
        Accessor,
        Attributes,
        Buffer,
        BufferView,
        Material,
        Mesh,
        Node,
        PbrMetallicRoughness,
        Primitive,
        Scene,
        Texture,
        TextureInfo,
    )
    from pygltflib import Image as GImage

    t = torus(segments=40, rings=16, texture_size=8)
    blob = bytearray()
    doc = GLTF2(asset={"version": "2.0"})

    def view(data: bytes) -> int:
        blob.extend(b"\x00" * (-len(blob) % 4))
        doc.bufferViews.append(BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data)))
        blob.extend(data)
        return len(doc.bufferViews) - 1

    pos = t.vertices.astype(np.float32)
    doc.accessors.append(
        Accessor(
            bufferView=view(pos.tobytes()),
            componentType=5126,
            count=len(pos),
            type="VEC3",
            min=pos.min(0).tolist(),
            max=pos.max(0).tolist(),
        )
    )
    uv = t.uv.astype(np.float32)
    doc.accessors.append(
        Accessor(bufferView=view(uv.tobytes()), componentType=5126, count=len(uv), type="VEC2")
    )
    faces = t.faces.astype(np.uint32)
    per = len(faces) // materials
    prims = []
    for m in range(materials):
        part = faces[m * per : (m + 1) * per].reshape(-1)
        doc.accessors.append(
            Accessor(bufferView=view(part.tobytes()), componentType=5125, count=len(part), type="SCALAR")
        )
        prims.append(
            Primitive(
                attributes=Attributes(POSITION=0, TEXCOORD_0=1), indices=len(doc.accessors) - 1, material=m
            )
        )
    if image is not None:
        doc.images.append(GImage(bufferView=view(image), mimeType="image/png"))
        doc.textures.append(Texture(source=0))
    doc.materials = [
        Material(
            name=f"m{m}",
            pbrMetallicRoughness=PbrMetallicRoughness(
                baseColorTexture=TextureInfo(index=0) if image is not None else None
            ),
        )
        for m in range(materials)
    ]
    doc.meshes.append(Mesh(primitives=prims))
    doc.nodes = [Node(children=list(range(1, nodes + 1)))] + [
        Node(mesh=0, translation=[float(i), 0.0, 0.0]) for i in range(nodes)
    ]
    doc.scenes = [Scene(nodes=[0])]
    doc.scene = 0
    blob.extend(b"\x00" * (-len(blob) % 4))
    doc.buffers = [Buffer(byteLength=len(blob))]
    doc.set_binary_blob(bytes(blob))
    return b"".join(doc.save_to_bytes())


def _png(size: int) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (size, size), (90, 120, 200)).save(buf, format="PNG")
    return buf.getvalue()


def _peak_mb(fn) -> tuple[object, float]:
    tracemalloc.start()
    try:
        out = fn()
        return out, tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


@pytest.fixture
def api(tmp_path):
    stack = make_stack(tmp_path, max_active_jobs_per_key=2)
    yield stack
    stack.close()


def test_an_instancing_bomb_is_refused_before_it_is_flattened(api):
    bomb = _glb(nodes=500)
    assert len(bomb) < 200_000  # 500 x 1,280 = 640,000 faces from one stored mesh
    resp, peak = _peak_mb(lambda: post(api.client, bomb, {"prompt": "x", **FAST}, name="bomb.glb"))
    body = assert_problem(resp, 413, "too_many_faces")
    assert "MESHTEX_MAX_FACES" in body["detail"]
    assert peak < 25, f"{peak:.0f} MB allocated to refuse it"


def test_materials_sharing_one_big_texture_decode_nothing_in_the_api_and_it_once_in_the_worker(api, tmp_path):
    doc = _glb(nodes=1, materials=12, image=_png(2048))
    assert len(doc) < 200_000
    resp, peak = _peak_mb(lambda: post(api.client, doc, {"prompt": "x", **FAST}, name="shared.glb"))
    assert resp.status_code == 202, resp.text
    assert peak < 25, f"{peak:.0f} MB allocated to validate it"
    path = tmp_path / "shared.glb"
    path.write_bytes(doc)
    mesh = load_mesh(path)
    assert len(mesh.materials) == 12 and all(m.image is mesh.materials[0].image for m in mesh.materials)


def test_a_texture_past_the_pixel_cap_is_refused_before_decoding(tmp_path):
    from engine.meshdata import MeshLimits

    path = tmp_path / "big.glb"
    path.write_bytes(_glb(nodes=1, image=_png(1024)))
    with pytest.raises(MeshError) as err:
        load_mesh(path, limits=MeshLimits(max_image_pixels=512 * 512))
    assert err.value.code == "image_too_large" and "1024 x 1024" in str(err.value)


def _zip(members: dict[str, bytes]) -> bytes:
    """The same bytes on every call (a fixed date): parallel workers must collect the same test ids."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in members.items():
            zf.writestr(zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0)), data)
    return buf.getvalue()


def test_nested_zips_are_one_level_only(api):
    nested = OBJ
    for _ in range(30):
        nested = _zip({"inner.zip": nested}) if nested is not OBJ else _zip({"m.obj": OBJ})
    resp = post(api.client, nested, {"prompt": "x", **FAST}, name="deep.zip")
    assert_problem(resp, 422, "nested_archive")
    disguised = _zip({"m.obj": _zip({"m.obj": OBJ})})  # a zip named like a mesh inside the bundle
    assert_problem(post(api.client, disguised, {"prompt": "x", **FAST}, name="b.zip"), 422, "nested_archive")


@pytest.mark.parametrize(
    ("name", "data"),
    [
        ("flat.obj", b"v 0 0\nv 1 0\nv 0 1\nf 1 2 3\n"),
        ("clash.zip", _zip({"a": b"x", "a/m.obj": OBJ})),
        ("long.zip", _zip({"d" * 300 + ".obj": OBJ})),
    ],
    ids=["flat", "clash", "long"],
)
def test_uploads_that_used_to_crash_are_a_4xx_with_a_code(api, name, data):
    body = assert_problem(post(api.client, data, {"prompt": "x", **FAST}, name=name), 422, "parse_error")
    assert "/tmp" not in body["detail"] and "Traceback" not in body["detail"]


def test_a_gltf_with_a_truncated_texture_fails_its_job_with_parse_error(tmp_path):
    png = _png(64)
    path = tmp_path / "cut.glb"
    path.write_bytes(_glb(nodes=1, image=png[: len(png) // 2]))
    with pytest.raises(MeshError) as err:
        load_mesh(path)
    assert err.value.code == "parse_error"


def test_the_active_job_cap_answers_before_the_upload_is_read(api):
    for _ in range(2):
        assert post(api.client, OBJ, {"prompt": "x", **FAST}, name="m.obj").status_code == 202
    before = api.app.state.storage.children("jobs")
    resp = post(api.client, b"v 0 0 0\n" * 2_000_000, {"prompt": "x", **FAST}, name="m.obj")
    assert_problem(resp, 429, "too_many_active_jobs")
    assert api.app.state.storage.children("jobs") == before  # nothing of it was stored


def test_nan_and_infinity_are_refused_in_params(api):
    for bad in ('{"prompt": "x", "angles": [[NaN, 0]]}', '{"prompt": "x", "guidance_scale": Infinity}'):
        files = {"file": ("m.obj", io.BytesIO(OBJ)), "params": (None, bad)}
        resp = api.client.post("/v1/jobs", files=files, headers=auth("alice"))
        assert resp.status_code == 422, resp.text


def test_masks_are_decoded_under_the_pixel_cap_and_errors_show_no_paths(tmp_path):
    stack = make_stack(tmp_path, max_image_pixels=512 * 512)
    try:
        big = _png(1024)
        fields = {"kind": "images"}
        params = {"prompts": ["a", "b"], "model": "tiny", "steps": 2, "resolution": 64}
        resp = post(stack.client, big, params, name="mask.png", **fields)
        assert_problem(resp, 413, "image_too_large")
        cut = _png(256)[:300]
        body = assert_problem(
            post(stack.client, cut, params, name="mask.png", **fields), 415, "unsupported_media_type"
        )
        assert str(tmp_path) not in body["detail"] and "meshtex-upload" not in body["detail"]
    finally:
        stack.close()
        Image.MAX_IMAGE_PIXELS = 64 * 1024 * 1024  # the setting is process-wide in Pillow
    assert json.dumps(body)  # the problem is plain JSON


def test_responses_carry_security_headers_and_the_dashboard_a_self_only_csp(api):
    page = api.client.get("/")
    csp = page.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "script-src 'self' 'sha256-" in csp and "unsafe-inline" not in csp
    for resp in (page, api.client.get("/healthz"), api.client.get("/v1/jobs", headers=auth("alice"))):
        assert resp.headers["x-content-type-options"] == "nosniff"
        assert resp.headers["x-frame-options"] == "DENY" and resp.headers["referrer-policy"] == "no-referrer"


def test_metrics_can_require_a_key(tmp_path):
    stack = make_stack(tmp_path, metrics_require_key=True)
    try:
        assert_problem(stack.client.get("/metrics"), 401, "unauthorized")
        assert stack.client.get("/metrics", headers=auth("alice")).status_code == 200
    finally:
        stack.close()


def test_a_long_webhook_url_is_refused(api):
    url = "https://hooks.example.com/" + "a" * 2100
    resp = post(api.client, OBJ, {"prompt": "x", **FAST}, name="m.obj", webhook_url=url)
    body = assert_problem(resp, 422, "invalid_request")
    assert "2048" in body["detail"]


def test_unsafe_exposure_settings_refuse_to_start():
    from cli.serve import serve
    from service.domain.settings import Settings

    with pytest.raises(ValueError, match="empty"):
        Settings(redis_url="  ")
    with pytest.raises(ValueError, match="redis://"):
        Settings(redis_url="localhost:6379")
    with pytest.raises(ValueError, match="MESHTEX_ALLOW_INSECURE"):
        serve(Settings(), host="0.0.0.0", port=1)


def test_redis_down_is_a_503_with_retry_after_on_every_route_and_comes_back(api):
    server = api.app.state.redis.connection_pool.connection_kwargs["server"]
    server.connected = False
    try:
        for method, url in (("GET", "/v1/jobs"), ("GET", "/v1/jobs/0b6c7e2e-0000-4000-8000-000000000000")):
            resp = api.client.request(method, url, headers=auth("alice"))
            assert_problem(resp, 503, "redis_unavailable")
            assert resp.headers["retry-after"] == "5"
        resp = post(api.client, OBJ, {"prompt": "x", **FAST}, name="m.obj")
        assert_problem(resp, 503, "redis_unavailable")
        ready = api.client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["checks"]["redis"] == "unavailable"
    finally:
        server.connected = True
    assert api.client.get("/v1/jobs", headers=auth("alice")).status_code == 200


def test_a_full_disk_during_an_upload_is_503_storage_unavailable(tmp_path):
    import contextlib
    import errno

    stack = make_stack(tmp_path)
    storage = stack.app.state.storage

    class Full(io.BytesIO):
        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

    @contextlib.contextmanager
    def full_writer(key):
        yield Full()

    try:
        storage.writer = full_writer
        resp = post(
            stack.client, b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", {"prompt": "x", **FAST}, name="m.obj"
        )
        assert resp.status_code == 503 and resp.json()["code"] == "storage_unavailable", resp.text
        assert int(resp.headers["Retry-After"]) > 0
    finally:
        stack.close()
