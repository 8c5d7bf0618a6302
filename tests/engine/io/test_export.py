"""The writers of a result (GLB, OBJ zip, USDZ, PNG): valid files, a reload gives back geometry, UVs and
pixels, one name per texture in every format, and a channel added as data reaches all of them."""

from __future__ import annotations

import dataclasses
import io
import json
import zipfile

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from engine.io import channels
from engine.io.channels import BASE_COLOR, Channel
from engine.io.glb import glb_bytes, mesh_glb_bytes
from engine.io.mesh import load_mesh
from engine.io.obj_zip import obj_zip_bytes
from engine.io.png import png_bytes
from engine.io.result import JOB_UV, Look, TextureResult
from engine.io.samples import torus
from engine.io.scene import glb_parts
from tests.engine.gltf import validate_glb


def _mesh_and_texture():
    mesh = torus(segments=24, rings=12, texture_size=64)
    mesh = type(mesh)(
        mesh.vertices * 3.0 + [5.0, 0.0, -2.0], mesh.faces, mesh.uv, mesh.face_material, mesh.materials
    )
    return mesh, mesh.materials[0].image[..., :3]


def _result(mesh, *looks, **channels_) -> TextureResult:
    """A flat result of ``looks`` ((name, image) each; more than one: a job with variants)."""
    made = [
        Look(name, name, 0, {JOB_UV: {BASE_COLOR: image, **channels_}}, None, None) for name, image in looks
    ]
    return TextureResult(mesh, made, named_looks=len(made) > 1)


def test_glb_reloads_with_same_geometry_uvs_and_pixels(tmp_path):
    mesh, image = _mesh_and_texture()
    path = tmp_path / "model.glb"
    path.write_bytes(mesh_glb_bytes(mesh, image))
    validate_glb(path)
    back = load_mesh(path)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-5)  # input coordinates, not normalized
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_allclose(back.uv, mesh.uv, atol=1e-6)
    np.testing.assert_array_equal(back.materials[0].image[..., :3], image)
    scene = trimesh.load(path)
    material = next(iter(scene.geometry.values())).visual.material
    assert isinstance(material, trimesh.visual.material.PBRMaterial)


def test_obj_zip_reloads_with_same_geometry_and_texture(tmp_path):
    mesh, image = _mesh_and_texture()
    data = obj_zip_bytes(_result(mesh, ("default", image)))
    names = set(zipfile.ZipFile(io.BytesIO(data)).namelist())
    assert names == {"model.obj", "model.mtl", "texture.png"}
    path = tmp_path / "model.zip"
    path.write_bytes(data)
    back = load_mesh(path)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_allclose(back.uv, mesh.uv, atol=1e-6)
    np.testing.assert_array_equal(back.materials[0].image[..., :3], image)


def test_png_is_lossless():
    _, image = _mesh_and_texture()
    back = np.asarray(Image.open(io.BytesIO(png_bytes(image))))
    np.testing.assert_array_equal(back, image)


def test_the_glb_keeps_the_inputs_object_and_material_names(tmp_path):
    """An OBJ's object and its material slots keep their names in the GLB: one primitive a slot, all
    on the one texture; the zip's OBJ and MTL name them the same way."""
    from tests.engine.meshfiles import write_two_slot_obj

    mesh = load_mesh(write_two_slot_obj(tmp_path))
    image = np.full((16, 16, 3), 200, np.uint8)
    (tmp_path / "m.glb").write_bytes(mesh_glb_bytes(mesh, image))
    validate_glb(tmp_path / "m.glb")
    doc = json.loads(glb_parts((tmp_path / "m.glb").read_bytes())[0])
    assert doc["nodes"][0]["name"] == "body" and doc["meshes"][0]["name"] == "body"
    assert [m["name"] for m in doc["materials"]] == ["paint", "rubber"]
    assert len(doc["meshes"][0]["primitives"]) == 2 and len(doc["images"]) == 1
    back = load_mesh(tmp_path / "m.glb")
    assert [m.name for m in back.materials] == ["paint", "rubber"]
    np.testing.assert_array_equal(back.face_material, mesh.face_material)
    single, _ = _mesh_and_texture()
    single = type(single)(
        single.vertices, single.faces, single.uv, single.face_material, single.materials, name="crate"
    )
    doc = json.loads(glb_parts(mesh_glb_bytes(single, image))[0])
    assert doc["nodes"][0]["name"] == "crate" and doc["materials"][0]["name"] == single.materials[0].name
    with zipfile.ZipFile(io.BytesIO(obj_zip_bytes(_result(single, ("default", image))))) as zf:
        assert "o crate" in zf.read("model.obj").decode()
        assert f"newmtl {single.materials[0].name}" in zf.read("model.mtl").decode()


def test_variant_materials_name_each_look_once(tmp_path):
    mesh, image = _mesh_and_texture()
    result = _result(mesh, ("wood", image), ("metal", 255 - image), ("jade", image // 2))
    (tmp_path / "v.glb").write_bytes(glb_bytes(result))
    validate_glb(tmp_path / "v.glb")
    doc = json.loads(glb_parts((tmp_path / "v.glb").read_bytes())[0])
    base = mesh.materials[0].name
    assert [m["name"] for m in doc["materials"]] == [f"{base} (wood)", f"{base} (metal)", f"{base} (jade)"]
    assert [i["name"] for i in doc["images"]] == ["texture_wood.png", "texture_metal.png", "texture_jade.png"]
    with zipfile.ZipFile(io.BytesIO(obj_zip_bytes(result))) as zf:  # the zip names them the same
        assert {"texture_wood.png", "texture_metal.png", "texture_jade.png"} <= set(zf.namelist())


@pytest.fixture
def occlusion():
    """A channel no writer has a branch for: a scalar ambient-occlusion map."""
    channels.register(
        Channel(
            "occlusion", components=1, srgb=False, gltf=("occlusionTexture",), mtl="map_ao", usd="occlusion"
        )
    )
    yield channels.CHANNELS["occlusion"]
    channels.unregister("occlusion")


def test_a_channel_added_as_data_reaches_the_glb_the_zip_and_the_usdz(tmp_path, occlusion):
    pxr = pytest.importorskip("pxr")
    mesh, image = _mesh_and_texture()
    ao = torch.full((1, 32, 32), 0.25)
    result = _result(mesh, ("default", image), occlusion=ao)
    assert result.channels == [BASE_COLOR, "occlusion"]

    (tmp_path / "m.glb").write_bytes(glb_bytes(result))
    validate_glb(tmp_path / "m.glb")
    json_chunk, blob = glb_parts((tmp_path / "m.glb").read_bytes())
    doc = json.loads(json_chunk)
    [material] = doc["materials"]
    image_of = {t: doc["images"][doc["textures"][t]["source"]] for t in range(len(doc["textures"]))}
    assert image_of[material["occlusionTexture"]["index"]]["name"] == "texture_occlusion.png"
    view = doc["bufferViews"][image_of[material["occlusionTexture"]["index"]]["bufferView"]]
    png = blob[view["byteOffset"] : view["byteOffset"] + view["byteLength"]]
    assert np.unique(np.asarray(Image.open(io.BytesIO(png)))).tolist() == [64]  # 0.25 of 255

    with zipfile.ZipFile(io.BytesIO(obj_zip_bytes(result))) as zf:
        assert "map_ao texture_occlusion.png" in zf.read("model.mtl").decode()
        assert np.unique(np.asarray(Image.open(io.BytesIO(zf.read("texture_occlusion.png"))))).tolist() == [
            64
        ]

    from engine.io.usdz import usdz_bytes

    (tmp_path / "m.usdz").write_bytes(usdz_bytes(result))
    stage = pxr.Usd.Stage.Open(str(tmp_path / "m.usdz"))
    surfaces = [p for p in stage.Traverse() if p.GetName() == "PreviewSurface"]
    [surface] = surfaces
    source = pxr.UsdShade.Shader(surface).GetInput("occlusion").GetConnectedSources()[0][0].source
    assert source.GetInput("file").Get().path == "./texture_occlusion.png"
    assert source.GetInput("sourceColorSpace").Get() == "raw"


def test_kept_slots_whose_names_reduce_alike_keep_their_own_images(tmp_path):
    """A ``materials`` selection's kept slots are named by the one scheme too: two names that reduce
    alike (no letter of either is ASCII) get two files, and neither takes the job's texture's name."""
    from engine.meshdata import Material

    mesh, image = _mesh_and_texture()
    thirds = np.arange(mesh.num_faces) % 3
    wood, stone = (np.full((8, 8, 4), v, np.uint8) for v in (40, 200))
    materials = (Material("texture"), Material("木", image=wood), Material("石", image=stone))
    mesh = type(mesh)(mesh.vertices, mesh.faces, mesh.uv, thirds, materials)
    result = dataclasses.replace(
        _result(mesh, ("default", image)), source=mesh, chosen_materials=frozenset({0})
    )
    with zipfile.ZipFile(io.BytesIO(obj_zip_bytes(result))) as zf:
        blocks = zf.read("model.mtl").decode().split("\n\n")
        files = [next(ln.split()[-1] for ln in b.splitlines() if ln.startswith("map_Kd")) for b in blocks]
        assert len(set(files)) == 3 and files[0] == "texture.png"
        for file, own in zip(files[1:], (wood, stone), strict=True):
            np.testing.assert_array_equal(
                np.asarray(Image.open(io.BytesIO(zf.read(file))))[..., :3], own[..., :3]
            )
