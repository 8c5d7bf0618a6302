"""Rebake: render a textured mesh from the views and bake those renders onto its own UVs or a fresh
atlas. It transfers a texture to a new UV layout and proves that rasterization, projection and the bake
agree (re-rendering the result must reproduce the source renders)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from engine.errors import MeshError
from engine.geometry.cameras import LAYOUTS, Camera, make_cameras, preview_cameras
from engine.geometry.project import psnr, sample_texture, view_weights
from engine.geometry.raster import GLContext, rasterize, rasterize_uv
from engine.geometry.render import grid, material_colors, render_textured, shade
from engine.geometry.uv import UV_MODES, UVReport, prepare_uv
from engine.io.glb import mesh_glb_bytes
from engine.io.png import atomic_write, png_bytes, texture_png
from engine.meshdata import Mesh
from engine.pipeline.outputs import jsonable

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class RebakeOptions:
    """Parameters of a rebake; see ``meshtex rebake --help``."""

    uv: str = "keep"
    views: int = 8
    camera_layout: str = "sphere"
    angles: Sequence[tuple[float, float]] | None = None
    resolution: int = 512
    texture_size: int = 1024
    weight_power: float = 1.0
    front_weight: float = 1.0
    iterations: int = 40
    uv_budget_s: float = 60.0

    def check(self) -> None:
        if self.uv not in ("keep", "unwrap", "auto"):
            raise ValueError(f"uv must be one of {UV_MODES}, got {self.uv!r}")
        if self.camera_layout not in LAYOUTS:
            raise ValueError(f"camera_layout must be one of {LAYOUTS}, got {self.camera_layout!r}")
        if not 1 <= self.views <= 64:
            raise ValueError(f"views must be in [1, 64], got {self.views}")
        if not 64 <= self.resolution <= 2048:
            raise ValueError(f"resolution must be in [64, 2048], got {self.resolution}")
        if not 64 <= self.texture_size <= 4096:
            raise ValueError(f"texture_size must be in [64, 4096], got {self.texture_size}")


@dataclass(frozen=True)
class RebakeResult:
    """What a rebake made.

    mesh: the target mesh (its UVs). texture: (3, T, T) float32. source_views / result_views:
    (N, 3, H, W) renders of the source and of the result at the same cameras. mask: (N, H, W).
    """

    mesh: Mesh
    texture: torch.Tensor
    cameras: list[Camera]
    source_views: torch.Tensor
    result_views: torch.Tensor
    mask: torch.Tensor
    uv_report: UVReport
    metrics: dict = field(default_factory=dict)


def rebake(
    glctx: GLContext, source: Mesh, options: RebakeOptions | None = None, progress: Progress | None = None
) -> RebakeResult:
    """Run the rebake stages on a loaded source mesh."""
    opts = options or RebakeOptions()
    opts.check()
    timings: dict[str, float] = {}
    report = progress or (lambda stage, step, total: None)

    def stage(name: str, step: int):
        report(name, step, 5)
        return time.perf_counter()

    # 1. check inputs
    if not source.textured and all(m.base_color == (1.0, 1.0, 1.0, 1.0) for m in source.materials):
        raise MeshError("the source mesh has no texture or material colour to rebake", code="untextured")

    # 2. cameras and source renders
    t = stage("render", 1)
    cameras = make_cameras(opts.views, opts.camera_layout, angles=opts.angles, front_weight=opts.front_weight)
    valid = source.valid_faces()
    src_buf = rasterize(
        glctx,
        source.normalized_vertices(),
        source.faces,
        cameras,
        opts.resolution,
        uv=source.uv,
        face_mask=valid,
    )
    source_views = material_colors(source, src_buf)
    timings["render"] = time.perf_counter() - t

    # 3. target UVs
    t = stage("uv", 2)
    target, uv_report = prepare_uv(
        source, opts.uv, glctx, texture_size=opts.texture_size, budget_s=opts.uv_budget_s
    )
    timings["uv"] = time.perf_counter() - t

    # 4. target G-buffers and weights
    t = stage("rasterize", 3)
    tgt_buf = rasterize(
        glctx,
        target.normalized_vertices(),
        target.faces,
        cameras,
        opts.resolution,
        uv=target.uv,
        face_mask=valid,
    )
    weights = view_weights(
        tgt_buf.normal,
        tgt_buf.mask,
        tgt_buf.view_dirs,
        power=opts.weight_power,
        view_weight=[c.weight for c in cameras],
    )
    charts = rasterize_uv(glctx, target.uv, target.faces[valid], opts.texture_size).mask
    timings["rasterize"] = time.perf_counter() - t

    # 5. bake
    from engine.geometry.bake import FitOptions, fit_texture

    t = stage("bake", 4)
    fit = FitOptions(iterations=opts.iterations)
    baked = fit_texture(source_views, tgt_buf.uv, weights, opts.texture_size, chart_mask=charts, options=fit)
    timings["bake"] = time.perf_counter() - t

    # 6. measure
    t = stage("measure", 5)
    result_views = sample_texture(baked.texture, tgt_buf.uv, "bilinear") * tgt_buf.mask[:, None]
    mask = tgt_buf.mask & src_buf.mask
    per_view = [psnr(result_views[i], source_views[i], mask[i]) for i in range(len(cameras))]
    chart_texels = int(charts.sum())
    metrics = {
        "coverage": float((baked.observed & charts).sum()) / chart_texels if chart_texels else 0.0,
        "psnr_db": psnr(result_views, source_views, mask),
        "psnr_per_view_db": per_view,
        "views": [{"label": c.label, "azimuth": c.azimuth, "elevation": c.elevation} for c in cameras],
        "uv": {
            "mode": uv_report.mode,
            "utilization": uv_report.utilization,
            "overlap": uv_report.overlap,
            "xatlas_attempts": uv_report.attempts,
            "reason": uv_report.reason,
            "method": uv_report.method,
            "charts": uv_report.charts,
            "fallback": uv_report.fallback,
            "seconds": uv_report.seconds,
        },
        "bake_residual": baked.residual,
        "faces": source.num_faces,
        "degenerate_faces": int((~valid).sum()),
        "renderer": glctx.renderer,
    }
    timings["measure"] = time.perf_counter() - t
    metrics["seconds"] = timings
    return RebakeResult(target, baked.texture, cameras, source_views, result_views, mask, uv_report, metrics)


def write_outputs(glctx: GLContext, result: RebakeResult, out_dir: str | Path, resolution: int = 384) -> dict:
    """Write model.glb, texture.png, preview.png, turntable.png and metrics.json into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    atomic_write(out / "model.glb", mesh_glb_bytes(result.mesh, result.texture))
    atomic_write(out / "texture.png", texture_png(result.texture))
    cams = preview_cameras()
    renders = render_textured(glctx, result.mesh, cams, resolution, texture=result.texture)
    atomic_write(out / "turntable.png", png_bytes(grid(renders[:8], columns=8)))
    atomic_write(out / "preview.png", png_bytes(grid(renders, columns=5)))
    metrics = dict(result.metrics)
    metrics["seconds"] = {**metrics.get("seconds", {}), "export": time.perf_counter() - t}
    atomic_write(out / "metrics.json", (json.dumps(jsonable(metrics), indent=2) + "\n").encode())
    return metrics


def comparison_image(result: RebakeResult) -> np.ndarray:
    """Source renders (top row) above the rebaked renders (bottom row), for eyes."""
    n = result.source_views.shape[0]
    bg = torch.tensor((0.5, 0.5, 0.5)).view(1, 3, 1, 1)
    src = torch.where(result.mask[:, None], result.source_views, bg)
    res = torch.where(result.mask[:, None], result.result_views, bg)
    return grid(torch.cat([src, res]), columns=n)


__all__ = ["RebakeOptions", "RebakeResult", "comparison_image", "rebake", "shade", "write_outputs"]
