"""A dense scan at the API's face limit through the whole tiny job (slow tier): the unwrap keeps its
time budget by falling back to the projection atlas, and every output is written."""

from __future__ import annotations

import json

import pytest

from engine.backends.tiny import load_tiny
from engine.io.samples import rough_torus
from engine.params import TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.outputs import write_outputs
from engine.pipeline.texture import texture_mesh

pytestmark = pytest.mark.slow


def test_a_500k_face_scan_goes_through_the_whole_tiny_job(glctx, tmp_path):
    import time

    mesh = rough_torus(500_000)
    assert mesh.num_faces >= 499_000
    params = TextureParams(
        prompt="a weathered stone ring",
        steps=1,
        views=2,
        resolution=64,
        texture_size=512,
        invert=False,
        latent_texture_size=64,
        uv="unwrap",
        uv_budget_s=8.0,
        outputs=("glb", "png"),
    )
    start = time.perf_counter()
    result = texture_mesh(mesh, JobContext(load_tiny(seed=0), glctx, params))
    written = write_outputs(glctx, result, tmp_path, mesh_name="scan")
    report = result.uv_report
    # xatlas cannot unwrap this in 8 s: it is not even started, and the projection atlas, made first,
    # is used (the unwrap's time is then the projection's own, which benchmarks measure, not tests)
    assert report.method == "projection" and "xatlas would need at least" in report.fallback
    assert report.overlap < 1e-3 and report.utilization >= 0.5, report
    assert {"model.glb", "texture.png", "manifest.json"} <= set(written["artifacts"])
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["uv"]["method"] == "projection" and manifest["uv"]["charts"] == report.charts
    assert (tmp_path / "model.glb").stat().st_size > 10 * 2**20  # 500k faces' worth of geometry
    assert time.perf_counter() - start < 600  # a hang guard only: it takes 80 s on a 2-core VM
