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
