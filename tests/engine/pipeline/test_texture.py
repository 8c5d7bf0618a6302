"""The paper's pipeline end to end: mechanics with ``tiny``, quality with ``oracle``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from engine.backends.oracle import OracleBackend, OracleOptions
from engine.errors import CanceledError
from engine.geometry.project import psnr
from engine.geometry.raster import rasterize
from engine.geometry.render import render_textured
from engine.io.mesh import load_mesh
from engine.io.samples import torus
from engine.params import TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.outputs import write_outputs
from engine.pipeline.texture import texture_mesh
from tests.conftest import texture_artifacts
from tests.engine.conftest import fast
from tests.engine.gltf import validate_glb

FAST = fast(steps=4, invert_steps=3)  # no fill: it has its own tests (test_fill.py)


def test_tiny_job_runs_every_stage_and_reports_progress(glctx, tiny, donut):
    events = []
    result = texture_mesh(
        donut,
        JobContext(
            tiny,
            glctx,
            TextureParams(prompt="a glazed donut", **FAST),
            progress=lambda s, i, n: events.append((s, i, n)),
        ),
    )
    stages = list(dict.fromkeys(s for s, _, _ in events))
    assert stages == ["uv", "cameras", "rasterize", "diffuse", "invert", "bake"]
    diffuse = [(i, n) for s, i, n in events if s == "diffuse"]
    assert diffuse[0] == (0, 4) and diffuse[-1] == (4, 4)
    assert result.texture.shape == (3, 512, 512)
    assert result.views.shape == (4, 3, 128, 128)
    assert set(result.timings) == {"uv", "cameras", "rasterize", "diffuse", "invert", "bake"}
    assert result.metrics["reprojection_psnr_db"] > 20
    assert 0 < result.metrics["coverage"] <= 1


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_same_seed_same_texture_other_seed_other_texture(glctx, tiny, donut):
    params = TextureParams(prompt="a glazed donut", seed=5, **FAST)
    a = texture_mesh(donut, JobContext(tiny, glctx, params)).texture
    b = texture_mesh(donut, JobContext(tiny, glctx, params)).texture
    c = texture_mesh(
        donut, JobContext(tiny, glctx, TextureParams(prompt="a glazed donut", seed=6, **FAST))
    ).texture
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_stochastic_ddim_draws_its_noise_in_texture_space_and_stays_deterministic(glctx, tiny, donut):
    params = TextureParams(prompt="a donut", eta=0.5, background="fixed", **FAST)
    a = texture_mesh(donut, JobContext(tiny, glctx, params)).texture
    b = texture_mesh(donut, JobContext(tiny, glctx, params)).texture
    assert torch.equal(a, b)


@pytest.mark.parametrize("stage", ["diffuse", "invert", "bake"])
def test_cancel_stops_at_the_next_step(glctx, tiny, donut, stage, monkeypatch):
    monkeypatch.setattr("engine.pipeline.progress.CANCEL_EVERY_S", 0.0)  # every report checks
    seen = []

    def progress(s, i, n):
        seen.append(s)

    def should_cancel():
        return seen.count(stage) >= 2

    with pytest.raises(CanceledError):
        texture_mesh(
            donut,
            JobContext(
                tiny, glctx, TextureParams(prompt="x", **FAST), progress=progress, should_cancel=should_cancel
            ),
        )
    if stage == "bake":  # a stage with no denoising steps stops within its fit, before its end
        assert seen.count("bake") >= 2 and seen[-1] == "bake"
    else:
        assert "bake" not in seen


@pytest.mark.parametrize(
    ("change", "name"),
    [
        ({"steps": 0}, "steps"),
        ({"guidance_scale": 60.0}, "guidance_scale"),
        ({"texture_size": 256}, "texture_size"),
        ({"sh_order": 3}, "sh_order"),
        ({"alpha": 1.5}, "alpha"),
        ({"views": 0}, "views"),
        ({"camera_layout": "cube"}, "camera_layout"),
        ({"latent_texture_size": 8}, "latent_texture_size"),
        ({"prompt": "  "}, "prompt"),
        ({"resolution": 100}, "resolution"),
    ],
)
def test_bad_parameters_name_themselves(glctx, tiny, donut, change, name):
    params = {**FAST, "prompt": "x", **change}
    with pytest.raises(ValueError, match=name):
        texture_mesh(donut, JobContext(tiny, glctx, TextureParams(**params)))


def test_outputs_and_manifest(glctx, tiny, donut, tmp_path):
    result = texture_mesh(donut, JobContext(tiny, glctx, TextureParams(prompt="a donut", **FAST)))
    manifest = write_outputs(glctx, result, tmp_path, mesh_name="donut.obj", preview_res=64)
    assert set(manifest["artifacts"]) == texture_artifacts()
    for name in manifest["artifacts"]:
        assert (tmp_path / name).stat().st_size > 0, name
    validate_glb(tmp_path / "model.glb")
    saved = json.loads((tmp_path / "manifest.json").read_text())
    assert saved["params"]["prompt"] == "a donut" and saved["seed"] == 0
    assert saved["model"]["backend"] == "tiny" and len(saved["model"]["weights_sha256"]) == 64
    assert saved["versions"]["torch"] and saved["versions"]["diffusers"]
    assert {"diffuse", "invert", "bake", "export"} <= set(saved["seconds"])
    assert saved["peak_memory"]["host_max_rss_mb"] > 0
    memory = saved["memory"]  # the budget, each stage's chunk and measured cost, the job's peak
    assert memory["budget_bytes"] > 0 and memory["peak_bytes"] > 0
    assert {"unet", "decode", "invert", "spread"} <= set(memory["stages"])
    views = {name: stage for name, stage in memory["stages"].items() if name != "bake"}
    assert all(stage["chunk"] >= 1 for stage in views.values())
    bake = memory["stages"]["bake"]  # the bake follows the budget too: its chunks and what it took
    assert bake["view_chunk"] >= 1 and bake["row_chunk"] >= 16 and bake["touched_texels"] > 0
    assert 0 < bake["peak_above_start_bytes"] <= memory["budget_bytes"]
    assert manifest["latent_texture_size"] == result.latent_texture_size
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert {"coverage", "cross_view_spread", "seam", "reprojection_psnr_db"} <= set(metrics)
    texture = np.asarray(Image.open(tmp_path / "texture.png"))
    assert texture.shape == (512, 512, 3)


def _oracle_psnr(glctx, mesh, backend, **overrides):
    params = TextureParams(
        prompt="oracle",
        **{
            "steps": 10,
            "resolution": 256,
            "texture_size": 512,
            "invert_texture_size": 256,
            "fill_views": 0,
            **overrides,
        },
    )
    result = texture_mesh(mesh, JobContext(backend, glctx, params))
    res = params.resolution
    ref = render_textured(glctx, mesh, result.cameras, res, lit=False)
    out = render_textured(glctx, result.mesh, result.cameras, res, texture=result.texture, lit=False)
    seen = rasterize(glctx, mesh.normalized_vertices(), mesh.faces, result.cameras, res).mask
    return psnr(out, ref, seen), result


@pytest.mark.slow  # about 7 s or more alone: the full tier
@pytest.mark.parametrize("scale", [1, 2])
def test_oracle_texture_reproduces_the_reference(glctx, scale):
    mesh = torus(segments=48, rings=24, texture_size=256)
    value, result = _oracle_psnr(glctx, mesh, OracleBackend(mesh, OracleOptions(scale_factor=scale)))
    assert value >= 28.0, value
    assert result.metrics["cross_view_spread"] < 0.02


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_gan_inversion_repairs_views_that_decode_differently(glctx):
    mesh = torus(segments=48, rings=24, texture_size=256)
    figures = {}
    for invert in (False, True):
        oracle = OracleBackend(mesh, OracleOptions(color_shift=0.08, offset_px=1, seed=3, perturb="decoder"))
        _, result = _oracle_psnr(glctx, mesh, oracle, uv="unwrap", invert=invert, invert_steps=40)
        figures[invert] = result.metrics
    assert figures[True]["cross_view_spread"] < 0.5 * figures[False]["cross_view_spread"]
    assert figures[True]["seam"] < 0.8 * figures[False]["seam"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["spot", "blub"])
def test_oracle_on_real_meshes(glctx, shared_meshes, name):
    folder = shared_meshes / name
    mesh = load_mesh(folder / f"{name}_triangulated.obj")
    mesh = mesh.with_texture(np.asarray(Image.open(folder / f"{name}_texture.png").convert("RGBA")))
    value, _ = _oracle_psnr(glctx, mesh, OracleBackend(mesh), resolution=512, texture_size=1024)
    assert value >= 28.0, value


def _grid_mesh(n: int, rng: np.random.Generator, split_uv: bool):
    """An n x n grid of quads; with ``split_uv`` every quad gets its own UV copy (a seam on every edge)."""
    from engine.meshdata import Mesh

    u, v = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    verts = np.stack([u, v, rng.random(u.shape) * 0.2], -1).reshape(-1, 3).astype(np.float64)
    faces = []
    for i in range(n):
        for j in range(n):
            a, b = i * (n + 1) + j, (i + 1) * (n + 1) + j
            faces += [(a, b, b + 1), (a, b + 1, a + 1)]
    faces = np.array(faces, np.int64)
    uv = verts[:, :2] / n
    if split_uv:  # every triangle its own vertices, UVs jittered per copy
        verts, faces = verts[faces.reshape(-1)], np.arange(faces.size).reshape(-1, 3)
        uv = verts[:, :2] / n + rng.normal(0, 0.01, (len(verts), 2))
    # a third face on one edge: a non-manifold edge pairs its faces in face order
    faces = np.vstack([faces, faces[:1, [1, 0, 2]]])
    return Mesh(verts, faces, uv, np.zeros(len(faces), np.int64), ())


@pytest.mark.parametrize("split_uv", [False, True])
def test_seam_figure_matches_the_plain_loop(split_uv):
    from engine.geometry.reference import seam_figure_loop
    from engine.pipeline.bake import seam_figure

    rng = np.random.default_rng(3)
    mesh = _grid_mesh(6, rng, split_uv)
    texture = torch.from_numpy(rng.random((3, 32, 32))).float()
    fast, loop = seam_figure(mesh, texture), seam_figure_loop(mesh, texture)
    assert fast == pytest.approx(loop, rel=1e-9, abs=1e-12)
    assert (fast > 0) == split_uv
    sample = torus(segments=12, rings=6, texture_size=16)  # periodic UVs: seams where the UVs wrap
    tex = torch.from_numpy(rng.random((3, 16, 16))).float()
    assert seam_figure(sample, tex) == pytest.approx(seam_figure_loop(sample, tex), rel=1e-9)


def test_an_auto_latent_texture_is_never_below_the_papers_128(glctx, donut):
    """The paper reports degenerate textures under 128; a small mask or a dense atlas would go lower."""
    from engine.geometry.cameras import make_cameras
    from engine.geometry.raster import rasterize
    from engine.params import PRESETS
    from engine.pipeline.texture import auto_latent_size

    buf = rasterize(glctx, donut.normalized_vertices(), donut.faces, make_cameras(2), 32, uv=donut.uv)
    assert auto_latent_size(buf, donut, utilization=0.95) == 128  # the formula alone gives less
    big = rasterize(glctx, donut.normalized_vertices(), donut.faces, make_cameras(2), 256, uv=donut.uv)
    assert auto_latent_size(big, donut, utilization=0.5) > 128
    assert PRESETS["draft"]["latent_texture_size"] >= 128
