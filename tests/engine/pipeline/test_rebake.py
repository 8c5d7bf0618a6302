"""The end-to-end check: render a textured mesh, bake onto its UVs or a fresh atlas, compare."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from engine.io.mesh import load_mesh
from engine.io.samples import torus
from engine.pipeline.rebake import RebakeOptions, rebake, write_outputs
from tests.engine.gltf import validate_glb

SMALL = {"resolution": 192, "texture_size": 256, "iterations": 40}


def test_rebake_keep_reproduces_the_source_renders(glctx):
    result = rebake(glctx, torus(texture_size=256), RebakeOptions(uv="keep", **SMALL))
    assert result.metrics["psnr_db"] >= 35.0
    assert min(result.metrics["psnr_per_view_db"]) >= 35.0
    assert result.metrics["coverage"] > 0.9
    assert result.uv_report.mode == "keep"


def test_rebake_unwrap_transfers_the_texture_to_a_new_atlas(glctx, tmp_path):
    source = torus(texture_size=256)
    result = rebake(glctx, source, RebakeOptions(uv="unwrap", **SMALL))
    assert result.uv_report.mode == "unwrap"
    assert not np.array_equal(result.mesh.uv.shape, source.uv.shape) or not np.allclose(
        result.mesh.uv, source.uv
    )
    assert result.metrics["psnr_db"] >= 30.0
    metrics = write_outputs(glctx, result, tmp_path, resolution=96)
    for name in ("model.glb", "texture.png", "preview.png", "turntable.png", "metrics.json"):
        assert (tmp_path / name).stat().st_size > 0, name
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["psnr_db"] == pytest.approx(metrics["psnr_db"])
    assert set(saved["seconds"]) >= {"render", "uv", "rasterize", "bake", "export"}
    assert len(saved["psnr_per_view_db"]) == 8
    validate_glb(tmp_path / "model.glb")
    # the exported model renders like the source: reload and rebake it onto its own UVs
    again = rebake(glctx, load_mesh(tmp_path / "model.glb"), RebakeOptions(uv="keep", **SMALL))
    assert again.metrics["psnr_db"] >= 35.0


def _shared_case(shared_meshes, name):
    if name == "spot":
        mesh = load_mesh(shared_meshes / "spot" / "spot_triangulated.obj")
        return mesh.with_texture(
            np.asarray(Image.open(shared_meshes / "spot" / "spot_texture.png").convert("RGBA"))
        )
    if name == "blub":
        mesh = load_mesh(shared_meshes / "blub" / "blub_triangulated.obj")  # its MTL names no map_Kd
        return mesh.with_texture(
            np.asarray(Image.open(shared_meshes / "blub" / "blub_texture.png").convert("RGBA"))
        )
    return load_mesh(shared_meshes / "sneaker" / "sneaker.glb")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["spot", "blub", "sneaker"])
@pytest.mark.parametrize(("uv", "floor_db"), [("keep", 35.0), ("unwrap", 30.0)])
def test_rebake_real_meshes(glctx, shared_meshes, artifacts, name, uv, floor_db):
    from engine.io.png import png_bytes
    from engine.pipeline.rebake import comparison_image

    source = _shared_case(shared_meshes, name)
    result = rebake(glctx, source, RebakeOptions(uv=uv, resolution=512, texture_size=1024))
    (artifacts / f"rebake_{name}_{uv}.png").write_bytes(png_bytes(comparison_image(result)))
    assert result.metrics["psnr_db"] >= floor_db, result.metrics["psnr_per_view_db"]
