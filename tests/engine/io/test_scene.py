"""glTF scenes in, the same scenes out: the flattening, the per-material bake in each primitive's own
UVs, and model.glb as an edit of the input document."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from pygltflib import GLTF2

from engine.backends.oracle import OracleBackend
from engine.errors import MeshError
from engine.geometry.project import backproject, psnr
from engine.geometry.raster import rasterize
from engine.io.mesh import load_mesh
from engine.io.result import ATLAS
from engine.io.scene import glb_parts, read_accessor
from engine.meshdata import MeshLimits
from engine.params import TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.outputs import write_outputs
from engine.pipeline.texture import texture_mesh
from tests.engine.conftest import fast
from tests.engine.gltf import validate_glb
from tests.engine.scenes import write_scene_glb

FAST = fast(views=6, uv="keep")  # the scene's own UVs unless a test asks for others


def _doc(path):
    data = path.read_bytes()
    json_chunk, blob = glb_parts(data)
    return GLTF2.from_json(json_chunk.decode()), blob, json.loads(json_chunk)


def _content(raw: dict, blob: bytes, value, key: str = ""):
    """``value`` (JSON of a document ``raw``) with what an index names in place of the index: a
    texture info's image bytes, an accessor's description and data, so that two documents that hold
    the same things under other numbers compare equal."""
    if isinstance(value, list):
        return [_content(raw, blob, v, key) for v in value]
    if not isinstance(value, dict):
        return value
    if key.endswith("Texture") and "index" in value:
        image = raw["images"][raw["textures"][value["index"]]["source"]]
        view = raw["bufferViews"][image["bufferView"]]
        start = view.get("byteOffset", 0)
        return {**value, "index": bytes(blob[start : start + view["byteLength"]])}
    out = {}
    for k, v in value.items():
        accessor = key in ("attributes", "targets") or k in ("indices", "input", "output")
        out[k] = _accessor(raw, blob, v) if accessor and isinstance(v, int) else _content(raw, blob, v, k)
    return out


def _accessor(raw: dict, blob: bytes, index: int) -> tuple:
    acc = raw["accessors"][index]
    data = read_accessor(GLTF2.from_json(json.dumps(raw)), blob, index, raw=True).tobytes()
    return tuple(sorted((k, str(v)) for k, v in acc.items() if k not in ("bufferView", "byteOffset"))), data


def _image_bytes(raw: dict, blob: bytes) -> list[bytes]:
    out = []
    for image in raw.get("images") or []:
        view = raw["bufferViews"][image["bufferView"]]
        out.append(bytes(blob[view.get("byteOffset", 0) : view.get("byteOffset", 0) + view["byteLength"]]))
    return out


@pytest.fixture(scope="module")
def scene_glb(tmp_path_factory):
    return write_scene_glb(tmp_path_factory.mktemp("scene") / "scene.glb")


def test_a_scene_flattens_every_instance_and_remembers_its_primitives(scene_glb):
    mesh = load_mesh(scene_glb)
    scene = mesh.scene
    assert [p.mesh for p in scene.primitives] == [0, 1] and scene.materials == [0, 1]
    assert mesh.num_faces == 4 * 256  # the body and three instances of the wheel
    nodes, counts = np.unique(scene.face_node, return_counts=True)
    assert nodes.tolist() == [1, 3, 4, 5] and counts.tolist() == [256] * 4
    # world transforms: the spare wheel sits where root (y + 0.5) and its own transform put it
    spare = mesh.vertices[np.unique(mesh.faces[scene.face_node == 5])]
    np.testing.assert_allclose(0.5 * (spare.min(0) + spare.max(0)), [0.0, 1.1, -1.1], atol=1e-6)
    assert [m.name for m in mesh.materials] == ["paint", "rubber"]
    assert mesh.materials[0].image is not None and mesh.materials[0].base_color[0] == pytest.approx(0.9)


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_a_textured_scene_comes_back_as_an_edit_of_its_document(tiny, glctx, scene_glb, tmp_path):
    mesh = load_mesh(scene_glb)
    result = texture_mesh(mesh, JobContext(tiny, glctx, TextureParams(prompt="a toy truck", **FAST)))
    assert set(result.looks[0].slots()) == {0, 1}
    report = {m["name"]: m for m in result.metrics["materials"]}
    assert report["paint"]["textured"] and report["rubber"]["textured"]
    assert 0 < report["rubber"]["coverage"] <= 1 and report["paint"]["uv"] == "keep"
    # body and wheel share the 0..1 UV square: the diffusion works on its own atlas of the scene
    assert result.metrics["uv"]["mode"] == "unwrap" and "overlap" in result.uv_report.reason
    write_outputs(glctx, result, tmp_path, mesh_name="scene.glb")
    validate_glb(tmp_path / "model.glb", input=scene_glb)

    before, blob_in, raw_in = _doc(scene_glb)
    after, blob_out, raw_out = _doc(tmp_path / "model.glb")
    # the hierarchy, names, transforms and extras are the input's; the instanced mesh is stored once
    assert raw_out["nodes"] == raw_in["nodes"] and raw_out["scenes"] == raw_in["scenes"]
    assert _content(raw_out, blob_out, raw_out["meshes"]) == _content(raw_in, blob_in, raw_in["meshes"])
    assert len(after.meshes) == 2 and len(raw_out["accessors"]) == len(raw_in["accessors"])
    assert raw_out["extensionsUsed"] == raw_in["extensionsUsed"]
    # positions and indices read the same
    for prim_in, prim_out in zip(before.meshes[0].primitives, after.meshes[0].primitives):
        for accessor in (prim_in.attributes.POSITION, prim_in.indices):
            np.testing.assert_array_equal(
                read_accessor(after, blob_out, accessor), read_accessor(before, blob_in, accessor)
            )
        assert prim_out.indices == prim_in.indices
    # only the base colour changed: it points at a new image named by its material, its factor is white
    for m_in, m_out, raw_m_in, raw_m_out in zip(
        before.materials, after.materials, raw_in["materials"], raw_out["materials"]
    ):
        assert m_out.name == m_in.name
        image = after.images[after.textures[m_out.pbrMetallicRoughness.baseColorTexture.index].source]
        assert image.name == f"texture_{m_in.name}.png"
        assert m_out.pbrMetallicRoughness.baseColorFactor == [1.0, 1.0, 1.0, 1.0]
        kept = {k: v for k, v in raw_m_in.items() if k != "pbrMetallicRoughness"}
        out = {k: v for k, v in raw_m_out.items() if k != "pbrMetallicRoughness"}
        assert _content(raw_out, blob_out, out) == _content(raw_in, blob_in, kept)
        pbr_in = {k: v for k, v in raw_m_in["pbrMetallicRoughness"].items() if not k.startswith("baseColor")}
        pbr_out = {
            k: v for k, v in raw_m_out["pbrMetallicRoughness"].items() if not k.startswith("baseColor")
        }
        assert pbr_out == pbr_in
    assert raw_out["materials"][0]["extensions"] == raw_in["materials"][0]["extensions"]
    # the old base colours are gone with nothing left to use them; the normal map stays
    old_base = {
        _content(raw_in, blob_in, m["pbrMetallicRoughness"]["baseColorTexture"], "baseColorTexture")["index"]
        for m in raw_in["materials"]
    }
    assert not old_base & set(_image_bytes(raw_out, blob_out)) and len(after.images) == len(before.images)
    # and it loads back as the same scene, with the generated texture on each material
    again = load_mesh(tmp_path / "model.glb")
    assert again.num_faces == mesh.num_faces
    np.testing.assert_allclose(again.vertices, mesh.vertices, atol=1e-6)
    assert again.materials[1].image.shape[:2] == (512, 512)


def _triangles(doc, blob, prim, attribute: str) -> np.ndarray:
    """(F, 3, width): a primitive's attribute at each triangle corner (what the renderer draws)."""
    values = read_accessor(doc, blob, getattr(prim.attributes, attribute))
    return values[read_accessor(doc, blob, prim.indices).reshape(-1, 3)]


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_uv_unwrap_packs_every_primitive_into_one_atlas_as_a_new_texcoord_set(
    tiny, glctx, scene_glb, tmp_path
):
    mesh = load_mesh(scene_glb)
    params = TextureParams(prompt="a toy truck", **{**FAST, "uv": "unwrap"})
    result = texture_mesh(mesh, JobContext(tiny, glctx, params))
    assert result.looks[0].slots() == {} and ATLAS in result.looks[0].textures
    assert [p["uv"] for p in result.metrics["primitives"]] == ["unwrap", "unwrap"]
    assert [p["instances"] for p in result.metrics["primitives"]] == [1, 3]
    atlas = result.metrics["scene_atlas"]
    assert atlas["utilization"] > 0.3 and atlas["overlap"] < 0.01
    assert all(m["textured"] and m["texture"] == "atlas" for m in result.metrics["materials"])
    write_outputs(glctx, result, tmp_path, mesh_name="scene.glb")
    validate_glb(tmp_path / "model.glb", input=scene_glb)

    before, blob_in, raw_in = _doc(scene_glb)
    after, blob_out, raw_out = _doc(tmp_path / "model.glb")
    assert raw_out["nodes"] == raw_in["nodes"] and raw_out["scenes"] == raw_in["scenes"]
    assert len(after.meshes) == 2 and [m.name for m in after.meshes] == ["body", "wheel"]
    # both materials read the one atlas, on the new set TEXCOORD_1 (body) / TEXCOORD_0 (uv-less wheel)
    atlas_textures = {m.pbrMetallicRoughness.baseColorTexture.index for m in after.materials}
    assert len(atlas_textures) == 1 and len(after.materials) == 2
    for m_in, m_out in zip(raw_in["materials"], raw_out["materials"]):
        normal_in = _content(raw_in, blob_in, m_in["normalTexture"], "normalTexture")
        assert _content(raw_out, blob_out, m_out["normalTexture"], "normalTexture") == normal_in
        assert m_out["name"] == m_in["name"]
    for mesh_in, mesh_out in zip(before.meshes, after.meshes):
        prim_in, prim_out = mesh_in.primitives[0], mesh_out.primitives[0]
        new_set = 1 if prim_in.attributes.TEXCOORD_0 is not None else 0
        assert after.materials[prim_out.material].pbrMetallicRoughness.baseColorTexture.texCoord in (
            new_set,
            None if new_set == 0 else new_set,
        )
        # what is drawn is unchanged: every corner's position and old attributes, in the same order
        for attribute in ("POSITION", "TEXCOORD_0", "NORMAL", "COLOR_0"):
            if getattr(prim_in.attributes, attribute) is None:
                continue
            np.testing.assert_array_equal(
                _triangles(after, blob_out, prim_out, attribute),
                _triangles(before, blob_in, prim_in, attribute),
            )
        uv = _triangles(after, blob_out, prim_out, f"TEXCOORD_{new_set}")
        assert np.isfinite(uv).all() and uv.min() >= 0.0 and uv.max() <= 1.0
    # it loads back with complete UVs from the atlas set, as the same geometry
    again = load_mesh(tmp_path / "model.glb")
    assert again.has_complete_uv and again.num_faces == mesh.num_faces
    np.testing.assert_allclose(again.vertices[again.faces], mesh.vertices[mesh.faces], atol=1e-6)


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_uv_auto_keeps_usable_uvs_and_unwraps_a_primitive_without_them(tiny, glctx, tmp_path):
    path = write_scene_glb(tmp_path / "no_wheel_uv.glb", wheel_uv=False)
    mesh = load_mesh(path)
    params = TextureParams(prompt="a toy truck", **{**FAST, "uv": "auto"})
    result = texture_mesh(mesh, JobContext(tiny, glctx, params))
    primitives = result.metrics["primitives"]
    assert [p["uv"] for p in primitives] == ["keep", "unwrap"]
    assert "usable TEXCOORD_0" in primitives[0]["reason"] and "no TEXCOORD" in primitives[1]["reason"]
    report = {m["name"]: m for m in result.metrics["materials"]}
    assert report["paint"]["texture"] == "own" and report["rubber"]["texture"] == "atlas"
    assert 0 < report["rubber"]["coverage"] <= 1
    manifest = write_outputs(glctx, result, tmp_path / "out", mesh_name="scene.glb")
    assert [p["uv"] for p in manifest["primitives"]] == ["keep", "unwrap"]
    assert [m["name"] for m in manifest["materials"]] == ["paint", "rubber"]
    validate_glb(tmp_path / "out" / "model.glb", input=path)
    after, _, _ = _doc(tmp_path / "out" / "model.glb")
    paint, rubber = after.materials
    assert (
        paint.pbrMetallicRoughness.baseColorTexture.index
        != rubber.pbrMetallicRoughness.baseColorTexture.index
    )
    assert set(vars(after.meshes[1].primitives[0].attributes)) >= {"POSITION", "COLOR_0", "TEXCOORD_0"}
    # under keep, the wheel without UVs is left as it was, and the report says how to texture it
    keep = texture_mesh(mesh, JobContext(tiny, glctx, TextureParams(prompt="x", **FAST)))
    rubber_keep = {m["name"]: m for m in keep.metrics["materials"]}["rubber"]
    assert not rubber_keep["textured"] and "uv=auto" in rubber_keep["reason"]


@pytest.mark.slow
def test_oracle_retexturing_of_the_milk_truck_reproduces_each_material(glctx, shared_meshes, tmp_path):
    """Each textured material of the truck, baked in its own UVs from renders of the truck itself,
    agrees with its own texture over the texels the views see; the UV-less glass and trim, baked into
    the scene's atlas, agree with their base colours."""
    mesh = load_mesh(shared_meshes / "milk_truck" / "CesiumMilkTruck.glb")
    params = TextureParams(
        prompt="oracle", steps=4, views=8, resolution=256, texture_size=512, invert=False, uv="auto"
    )
    result = texture_mesh(mesh, JobContext(OracleBackend(mesh), glctx, params))
    report = {m["name"]: m for m in result.metrics["materials"]}
    assert report["truck"]["textured"] and report["wheels"]["textured"]
    # as in the input, truck and wheels (UVs apart in one square) share one texture
    assert report["truck"]["texture"] == report["wheels"]["texture"] == "shared"
    assert result.looks[0].texture(0) is result.looks[0].texture(3)
    # glass and window trim have no UVs: uv=auto gives them the scene's atlas
    assert report["glass"]["textured"] and report["glass"]["texture"] == "atlas"
    write_outputs(glctx, result, tmp_path, mesh_name="truck.glb")
    validate_glb(tmp_path / "model.glb", input=shared_meshes / "milk_truck" / "CesiumMilkTruck.glb")
    _, blob_in, raw_in = _doc(shared_meshes / "milk_truck" / "CesiumMilkTruck.glb")
    _, blob_out, raw_out = _doc(tmp_path / "model.glb")
    assert raw_out["nodes"] == raw_in["nodes"]
    assert _content(raw_out, blob_out, raw_out["meshes"][1]) == _content(raw_in, blob_in, raw_in["meshes"][1])
    assert _content(raw_out, blob_out, raw_out["animations"]) == _content(
        raw_in, blob_in, raw_in["animations"]
    )
    # the shared texture and the atlas; the input's own image is used by nothing now, and gone
    names = {i["name"] for i in raw_out["images"]}
    assert names == {f"texture_{raw_in['materials'][0]['name']}.png", "texture_atlas.png"}
    truck_in, truck_out = raw_in["meshes"][0]["primitives"], raw_out["meshes"][0]["primitives"]
    assert _content(raw_out, blob_out, truck_out[0]) == _content(raw_in, blob_in, truck_in[0])  # own UVs
    for p_in, p_out in zip(truck_in[1:], truck_out[1:]):
        assert "TEXCOORD_0" not in p_in["attributes"] and "TEXCOORD_0" in p_out["attributes"]
        assert p_out["material"] == p_in["material"]  # only these use glass and trim: edited in place

    from PIL import Image

    scene = mesh.scene
    cams = result.cameras
    buf = rasterize(glctx, mesh.normalized_vertices(), mesh.faces, cams, 256, uv=np.nan_to_num(mesh.uv))
    for name, material in (("truck", 0), ("wheels", 3)):
        slot = [m.name for m in mesh.materials].index(name)
        original = Image.fromarray(mesh.materials[slot].image[..., :3]).resize((512, 512), Image.BILINEAR)
        reference = torch.from_numpy(np.array(original)).permute(2, 0, 1).float() / 255.0
        faces = torch.from_numpy(scene.material_faces(material))
        pick = faces[buf.face_id.clamp_min(0)] & (buf.face_id >= 0)
        seen = backproject(torch.zeros(len(cams), 1, 256, 256), buf.uv, pick.float(), 512, "nearest").seen
        figure = psnr(result.looks[0].texture(material).float() / 255.0, reference, seen)
        print(f"{name}: {figure:.2f} dB over {int(seen.sum())} seen texels")
        assert figure >= 24.0, name
    # glass and trim: the atlas agrees with their base colour over their seen texels
    corner = result.scene_uv.corner_uv.reshape(-1, 2)
    soup = mesh.normalized_vertices()[mesh.faces].reshape(-1, 3)
    tri = np.arange(len(soup)).reshape(-1, 3)
    buf = rasterize(glctx, soup, tri, cams, 256, uv=corner)
    for name, material in (("glass", 1), ("window_trim", 2)):
        slot = [m.name for m in mesh.materials].index(name)
        colour = torch.tensor(mesh.materials[slot].base_color[:3]).view(3, 1, 1).expand(3, 512, 512)
        faces = torch.from_numpy(scene.material_faces(material))
        pick = faces[buf.face_id.clamp_min(0)] & (buf.face_id >= 0)
        seen = backproject(torch.zeros(len(cams), 1, 256, 256), buf.uv, pick.float(), 512, "nearest").seen
        figure = psnr(result.looks[0].texture(ATLAS).float() / 255.0, colour, seen)
        print(f"{name} (atlas): {figure:.2f} dB over {int(seen.sum())} seen texels")
        assert figure >= 24.0, name


def _as_gltf(glb: Path, folder: Path, *, embed: bool) -> Path:
    """The scene as a .gltf: its buffer and images as files beside it, or as data URIs."""
    import base64

    (folder / "textures").mkdir(parents=True, exist_ok=True)
    json_chunk, blob = glb_parts(glb.read_bytes())
    doc = json.loads(json_chunk)

    def uri(name: str, data: bytes, mime: str) -> str:
        if embed:
            return f"data:{mime};base64," + base64.b64encode(data).decode()
        (folder / name).write_bytes(data)
        return name.replace(" ", "%20")  # a URI, percent-encoded

    for i, image in enumerate(doc["images"]):
        view = doc["bufferViews"][image.pop("bufferView")]
        start = view.get("byteOffset", 0)
        image["uri"] = uri(
            f"textures/image {i}.png", blob[start : start + view["byteLength"]], image.pop("mimeType")
        )
    doc["buffers"][0]["uri"] = uri("scene.bin", blob, "application/octet-stream")
    out = folder / "scene.gltf"
    out.write_text(json.dumps(doc))
    return out


@pytest.mark.slow  # >= 10 s: the full tier
@pytest.mark.parametrize("embed", [True, False])
def test_a_gltf_with_data_uris_or_its_files_in_a_bundle_is_the_same_scene(
    tiny, glctx, scene_glb, tmp_path, embed
):
    from tests.engine.meshfiles import zip_folder

    gltf = _as_gltf(scene_glb, tmp_path / "src", embed=embed)
    upload = gltf if embed else zip_folder(tmp_path / "src", tmp_path / "scene.zip")
    mesh, reference = load_mesh(upload), load_mesh(scene_glb)
    assert mesh.scene is not None and mesh.num_faces == reference.num_faces
    np.testing.assert_array_equal(mesh.vertices, reference.vertices)
    np.testing.assert_array_equal(mesh.materials[0].image, reference.materials[0].image)
    result = texture_mesh(mesh, JobContext(tiny, glctx, TextureParams(prompt="a toy truck", **FAST)))
    write_outputs(glctx, result, tmp_path / "out", mesh_name="scene.gltf")
    validate_glb(tmp_path / "out" / "model.glb", input=scene_glb)
    _, _, raw_out = _doc(tmp_path / "out" / "model.glb")
    raw_in = json.loads(gltf.read_text())
    assert raw_out["nodes"] == raw_in["nodes"] and raw_out["meshes"] == raw_in["meshes"]
    assert [m["name"] for m in raw_out["materials"]] == [m["name"] for m in raw_in["materials"]]


def test_a_gltf_whose_files_are_not_in_the_upload_is_refused(scene_glb, tmp_path):
    from engine.errors import MeshError

    gltf = _as_gltf(scene_glb, tmp_path / "src", embed=False)
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "scene.gltf").write_bytes(gltf.read_bytes())
    with pytest.raises(MeshError) as err:
        load_mesh(alone / "scene.gltf")
    assert err.value.code == "parse_error" and "not in the upload" in str(err.value)


def _bad_glb(
    tmp_path: Path, name: str, view: dict | None = None, accessor: dict | None = None, **extra
) -> Path:
    """The corpus's one-triangle GLB with its position view or accessor changed."""
    from service.testing.hostile_corpus import glb_of, triangle_doc

    doc, blob = triangle_doc(**extra)
    doc["bufferViews"][0].update(view or {})
    doc["accessors"][0].update(accessor or {})
    path = tmp_path / f"{name}.glb"
    path.write_bytes(glb_of(doc, blob))
    return path


@pytest.mark.parametrize(
    ("view", "accessor", "says"),
    [
        ({"byteStride": -65}, {"count": 2}, "byteStride"),
        ({"byteStride": 0}, {}, "byteStride"),
        ({"byteStride": 2}, {}, "byteStride"),
        ({"byteStride": 253}, {}, "byteStride"),
        ({"byteStride": 2**31}, {}, "byteStride"),
        ({"byteStride": 8}, {}, "less than its 12-byte element"),
        ({}, {"count": -3}, "count"),
        ({}, {"count": 0}, "count"),
        ({}, {"byteOffset": -12}, "byteOffset"),
        ({}, {"byteOffset": 2}, "multiple of its component size"),
        ({"byteOffset": -4}, {}, "byteOffset"),
        ({"byteLength": 10**9}, {}, "past the"),
        ({}, {"count": 4}, "reads to byte 48"),
        ({"byteStride": 252}, {"count": 3}, "reads to byte"),
    ],
)
def test_accessors_and_views_are_checked_against_the_gltf_rules_before_a_byte_is_read(
    tmp_path, view, accessor, says
):
    """A negative or out-of-range stride, count or offset, or a view past the buffer, is a parse error
    with its name (a negative stride once read memory before the buffer and killed the process)."""
    from engine.errors import MeshError

    path = _bad_glb(tmp_path, "bad", view, accessor)
    with pytest.raises(MeshError, match=says) as err:
        load_mesh(path)
    assert err.value.code == "parse_error"


def test_a_strided_view_reads_the_right_elements(tmp_path):
    """Interleaved positions (stride 16: 12 bytes of position, 4 of padding) read as the plain ones."""
    from service.testing.hostile_corpus import glb_of, triangle_doc

    doc, blob = triangle_doc()
    pos = np.frombuffer(blob[:36], np.float32).reshape(3, 3)
    padded = np.concatenate([pos, np.full((3, 1), 7.0, np.float32)], 1).tobytes()
    doc["bufferViews"][0].update(byteLength=len(padded), byteStride=16)
    doc["bufferViews"][1]["byteOffset"] = len(padded)
    doc["buffers"][0]["byteLength"] = len(padded) + len(blob) - 36
    path = tmp_path / "strided.glb"
    path.write_bytes(glb_of(doc, padded + blob[36:]))
    mesh = load_mesh(path)
    np.testing.assert_array_equal(np.sort(mesh.vertices, 0), np.sort(pos.astype(np.float64), 0))


@pytest.mark.parametrize(
    ("nodes", "roots", "says"),
    [
        ([{"mesh": 0, "children": [1, 1]}, {"mesh": 0}], [0], "two parents"),
        ([{"mesh": 0, "children": [1]}, {"children": [0]}], [0], "also a child"),
        ([{"mesh": 0}, {"children": [2]}, {"children": [1]}], [0], "cycle"),
        ([{"mesh": 0, "children": [5]}], [0], "not a node"),
        ([{"mesh": 0, "children": [0]}], [0], "its own child"),
        ([{"mesh": 0}], [3], "does not exist"),
    ],
)
def test_a_node_graph_that_is_not_a_forest_is_refused_before_the_walk(tmp_path, nodes, roots, says):
    from engine.errors import MeshError
    from service.testing.hostile_corpus import glb_of, triangle_doc

    doc, blob = triangle_doc(nodes=nodes, scenes=[{"nodes": roots}])
    path = tmp_path / "graph.glb"
    path.write_bytes(glb_of(doc, blob))
    with pytest.raises(MeshError, match=says) as err:
        load_mesh(path)
    assert err.value.code == "parse_error"


def test_a_node_graph_that_reuses_nodes_is_refused_at_once(tmp_path):
    """Node i has children [i+1, i+1]: 2^depth visits if walked. 912 bytes once took 99 s at depth 20."""
    from engine.errors import MeshError
    from service.testing.hostile_corpus import glb_of, triangle_doc

    depth = 40
    nodes = [{"children": [i + 1, i + 1]} for i in range(depth)] + [{"mesh": 0}]
    doc, blob = triangle_doc(nodes=nodes, scenes=[{"nodes": [0]}])
    path = tmp_path / "reuse.glb"
    path.write_bytes(glb_of(doc, blob))
    with pytest.raises(MeshError, match="two parents"):  # found before a node is visited
        load_mesh(path)


def test_the_gltf_arrays_are_counted_before_the_document_is_built(tmp_path):
    """20k empty nodes took pygltflib 15 s to build; the plain JSON's counts are checked first."""
    from engine.errors import MeshError
    from engine.meshdata import MeshLimits
    from service.testing.hostile_corpus import glb_of, triangle_doc

    doc, blob = triangle_doc(nodes=[{"mesh": 0}] + [{}] * 200_000)
    path = tmp_path / "many_nodes.glb"
    path.write_bytes(glb_of(doc, blob))
    with pytest.raises(MeshError, match="200001 nodes, more than the 10000") as err:
        load_mesh(path)
    assert err.value.code == "too_many_parts"
    doc, blob = triangle_doc()
    doc["meshes"][0]["primitives"] = doc["meshes"][0]["primitives"] * 50
    path.write_bytes(glb_of(doc, blob))
    with pytest.raises(MeshError, match="50 mesh primitives"):
        load_mesh(path, limits=MeshLimits(max_gltf_entries=40))
    assert load_mesh(path, limits=MeshLimits(max_gltf_entries=50)).faces.shape[0] >= 1


def _textured_glb(images: list[bytes], materials: int, image_entries_per_view: int = 1) -> bytes:
    """One triangle per material; ``image_entries_per_view`` image entries name each image's view."""
    from service.testing.hostile_corpus import glb_of, triangle_doc

    doc, blob = triangle_doc()
    views = []
    for data in images:
        blob += b"\x00" * (-len(blob) % 4)
        views.append(len(doc["bufferViews"]))
        doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)})
        blob += data
    doc["buffers"][0]["byteLength"] = len(blob)
    doc["images"] = [
        {"bufferView": v, "mimeType": "image/png"} for v in views for _ in range(image_entries_per_view)
    ]
    doc["textures"] = [{"source": i} for i in range(len(doc["images"]))]
    doc["materials"] = [
        {"name": f"m{i}", "pbrMetallicRoughness": {"baseColorTexture": {"index": i % len(doc["textures"])}}}
        for i in range(materials)
    ]
    doc["meshes"] = [
        {"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "material": i}]}
        for i in range(materials)
    ]
    doc["nodes"] = [{"mesh": i} for i in range(materials)]
    doc["scenes"] = [{"nodes": list(range(materials))}]
    return glb_of(doc, blob)


def _png_bytes(size: int, seed: int = 0) -> bytes:
    import io

    from PIL import Image

    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 255, (size, size, 3), dtype=np.uint8)).save(buf, "PNG")
    return buf.getvalue()


def test_image_entries_sharing_one_view_decode_once(tmp_path, monkeypatch):
    import engine.meshdata as md

    calls = []
    real = md.as_rgba
    monkeypatch.setattr(md, "as_rgba", lambda im: calls.append(1) or real(im))
    path = tmp_path / "shared.glb"
    path.write_bytes(_textured_glb([_png_bytes(64)], materials=24, image_entries_per_view=24))
    mesh = load_mesh(path)
    assert sum(m.image is not None for m in mesh.materials) == 24
    assert len(calls) == 1  # 24 image entries, one view: decoded once


def test_a_meshs_textures_together_are_capped(tmp_path):
    path = tmp_path / "many.glb"
    path.write_bytes(_textured_glb([_png_bytes(64, seed) for seed in range(3)], materials=3))
    limits = MeshLimits(max_image_pixels=64 * 64, max_total_image_pixels=2 * 64 * 64)
    with pytest.raises(MeshError) as exc:
        load_mesh(path, limits=limits)
    assert exc.value.code == "image_too_large" and "MESHTEX_MAX_TOTAL_IMAGE_PIXELS" in exc.value.message
    assert load_mesh(path, limits=MeshLimits(max_total_image_pixels=3 * 64 * 64)).num_faces == 3


def test_a_glb_texture_past_pillows_own_cap_is_image_too_large(tmp_path, monkeypatch):
    from PIL import Image

    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 32 * 32)  # the API sets it to the pixel limit
    path = tmp_path / "bomb.glb"
    path.write_bytes(_textured_glb([_png_bytes(64)], materials=1))  # 4x the cap: Pillow's bomb error
    with pytest.raises(MeshError) as exc:
        load_mesh(path, limits=MeshLimits(max_image_pixels=32 * 32))
    assert exc.value.code == "image_too_large"


def test_a_base_colour_jpeg_of_thousands_of_scans_is_refused_before_it_is_decoded(tmp_path):
    """Each scan of a progressive JPEG is a pass over every pixel: counted on the bytes first."""
    import time

    from engine.errors import MeshError
    from engine.io.mesh import load_mesh
    from service.testing.hostile_corpus import jpeg_base_colour_glb, scan_bomb

    path = tmp_path / "bomb.glb"
    path.write_bytes(jpeg_base_colour_glb(scan_bomb(1000, size=256)))
    start = time.perf_counter()
    try:
        load_mesh(path)
    except MeshError as exc:
        assert exc.code == "image_too_large" and "scans" in str(exc)
    else:
        raise AssertionError("the scan bomb was decoded")
    assert time.perf_counter() - start < 5.0
