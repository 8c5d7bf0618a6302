"""model.usdz: the scene's hierarchy, instances stored once, materials with the generated textures, and
a package that USD's own validators accept."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from engine.io.mesh import load_mesh
from engine.io.scene import glb_parts
from engine.params import TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.outputs import write_outputs
from engine.pipeline.texture import texture_mesh
from tests.engine.conftest import fast
from tests.engine.scenes import write_scene_glb

pxr = pytest.importorskip("pxr")
from pxr import Usd, UsdGeom, UsdShade, UsdValidation  # noqa: E402

FAST = fast(steps=2, invert_steps=1)


def _validate(stage) -> None:
    registry = UsdValidation.ValidationRegistry()
    errors = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators()).Validate(stage)
    assert [e.GetMessage() for e in errors] == []


def _meshes(stage):
    """Every drawn mesh (instance proxies included) with its world points and bound texture file."""
    cache = UsdGeom.XformCache()
    out = []
    for prim in Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()):
        if prim.GetTypeName() != "Mesh":
            continue
        mesh = UsdGeom.Mesh(prim)
        points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
        world = np.asarray(cache.GetLocalToWorldTransform(prim), dtype=np.float64)
        points = points @ world[:3, :3] + world[3, :3]  # USD matrices act on row vectors
        material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
        shader = stage.GetPrimAtPath(material.GetPath().AppendChild("baseColor"))
        file = shader.GetAttribute("inputs:file").Get().path if shader else None
        out.append((prim, points, material, file))
    return out


@pytest.mark.slow  # >= 10 s: the full tier
def test_a_scene_as_usdz_keeps_its_hierarchy_instances_and_materials(glctx, tiny, tmp_path):
    path = write_scene_glb(tmp_path / "scene.glb", wheel_uv=False)
    mesh = load_mesh(path)
    params = TextureParams(prompt="a toy truck", outputs=("glb", "usdz"), **FAST)
    result = texture_mesh(mesh, JobContext(tiny, glctx, params))
    manifest = write_outputs(glctx, result, tmp_path / "out", mesh_name="scene.glb")
    assert manifest["artifacts"][:2] == ["model.glb", "model.usdz"]
    assert not (tmp_path / "out" / "model.zip").exists() and not (tmp_path / "out" / "texture.png").exists()

    package = tmp_path / "out" / "model.usdz"
    stage = Usd.Stage.Open(str(package))
    _validate(stage)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    nodes = [
        str(p.GetPath()) for p in stage.Traverse() if p.GetTypeName() == "Xform" and p.GetName() != "geometry"
    ]
    assert nodes == [
        "/Root",
        "/Root/root",
        "/Root/root/body",
        "/Root/root/rig",
        "/Root/root/rig/wheel_front",
        "/Root/root/rig/wheel_back",
        "/Root/root/rig/wheel_spare",
    ]
    # the wheel is stored once and drawn three times
    prototypes = stage.GetPrimAtPath("/Prototypes")
    assert [c.GetName() for c in prototypes.GetAllChildren()] == ["body", "wheel"]
    instances = [p for p in stage.Traverse() if p.IsInstance()]
    assert len(instances) == 4 and len({p.GetPrototype() for p in instances}) == 2
    drawn = _meshes(stage)
    assert len(drawn) == 4
    # the world-space geometry is the scene's, and each part reads its material's generated texture
    points = np.concatenate([p for _, p, _, _ in drawn])
    np.testing.assert_allclose(points.min(0), mesh.vertices.min(0), atol=1e-5)
    np.testing.assert_allclose(points.max(0), mesh.vertices.max(0), atol=1e-5)
    names = {
        prim.GetParent().GetParent().GetName(): material.GetPrim().GetName() for prim, _, material, _ in drawn
    }
    assert names == {
        "body": "paint",
        "wheel_front": "rubber",
        "wheel_back": "rubber",
        "wheel_spare": "rubber",
    }
    files = zipfile.ZipFile(package).namelist()
    for prim, _, _, file in drawn:
        assert file.lstrip("./") in files
        assert UsdGeom.PrimvarsAPI(prim).GetPrimvar("st").IsDefined()
    # the GLB names each texture as the USDZ does: the materials' own and the scene's atlas
    doc = json.loads(glb_parts((tmp_path / "out" / "model.glb").read_bytes())[0])
    generated = {image["name"] for image in doc["images"] if image["name"].startswith("texture")}
    assert generated == {f for f in files if f.endswith(".png")} and "texture_atlas.png" in generated


@pytest.mark.slow  # >= 10 s: the full tier
def test_an_untextured_input_as_usdz_is_one_textured_mesh(glctx, tiny, tmp_path):
    from engine.io.samples import torus

    mesh = torus(segments=16, rings=8, texture_size=8)
    params = TextureParams(prompt="a donut", outputs=("usdz",), **FAST)
    result = texture_mesh(mesh, JobContext(tiny, glctx, params))
    manifest = write_outputs(glctx, result, tmp_path, mesh_name="torus.obj")
    assert manifest["artifacts"] == [
        "model.usdz",
        "preview.png",
        "views.png",
        "metrics.json",
        "manifest.json",
    ]
    stage = Usd.Stage.Open(str(tmp_path / "model.usdz"))
    _validate(stage)
    ((_, points, _, file),) = _meshes(stage)
    assert len(points) == len(result.mesh.vertices) and file is not None
