"""GLB, OBJ zip and PNG exports: valid glTF 2.0, and a reload gives back geometry, UVs and pixels."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import trimesh
from PIL import Image

from engine.io.export import glb_bytes, obj_zip_bytes, png_bytes
from engine.io.mesh import load_mesh
from engine.io.samples import torus
from tests.engine.gltf import validate_glb


def _mesh_and_texture():
    mesh = torus(segments=24, rings=12, texture_size=64)
    mesh = type(mesh)(
        mesh.vertices * 3.0 + [5.0, 0.0, -2.0], mesh.faces, mesh.uv, mesh.face_material, mesh.materials
    )
    return mesh, mesh.materials[0].image[..., :3]


def test_glb_reloads_with_same_geometry_uvs_and_pixels(tmp_path):
    mesh, image = _mesh_and_texture()
    path = tmp_path / "model.glb"
    path.write_bytes(glb_bytes(mesh, image))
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
    data = obj_zip_bytes(mesh, image)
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
    import json

    from engine.io.scene import glb_parts
    from tests.engine.meshfiles import write_two_slot_obj

    mesh = load_mesh(write_two_slot_obj(tmp_path))
    image = np.full((16, 16, 3), 200, np.uint8)
    (tmp_path / "m.glb").write_bytes(glb_bytes(mesh, image))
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
    doc = json.loads(glb_parts(glb_bytes(single, image))[0])
    assert doc["nodes"][0]["name"] == "crate" and doc["materials"][0]["name"] == single.materials[0].name
    with zipfile.ZipFile(io.BytesIO(obj_zip_bytes(single, image))) as zf:
        assert "o crate" in zf.read("model.obj").decode()
        assert f"newmtl {single.materials[0].name}" in zf.read("model.mtl").decode()


def test_variant_materials_name_each_look_once():
    import json

    from engine.io.export import variants_glb_bytes
    from engine.io.scene import glb_parts

    mesh, image = _mesh_and_texture()
    looks = [("wood", image), ("metal", 255 - image), ("jade", image // 2)]
    doc = json.loads(glb_parts(variants_glb_bytes(mesh, looks))[0])
    base = mesh.materials[0].name
    assert [m["name"] for m in doc["materials"]] == [f"{base} (wood)", f"{base} (metal)", f"{base} (jade)"]
    assert [i["name"] for i in doc["images"]] == ["texture_wood.png", "texture_metal.png", "texture_jade.png"]
