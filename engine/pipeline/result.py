"""What the stages share: :class:`JobGeometry` (stages 1 to 4, computed once for every look), and a
look's own figures in metrics.json. The result itself is :mod:`engine.io.result`'s."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from engine.geometry.cameras import Camera
from engine.geometry.raster import GBuffers
from engine.meshdata import Mesh
from engine.pipeline.selection import MaterialSelection

LOOK_FIGURES = (
    "coverage",
    "visible_coverage",
    "visible_coverage_after_fill",
    "cross_view_spread",
    "cross_view_spread_before_inversion",
    "seam",
    "reprojection_psnr_db",
)


def look_figures(metrics: dict) -> dict:
    """A look's own entry in metrics.json's ``variants``: its quality figures and material report."""
    out = {k: metrics.get(k) for k in LOOK_FIGURES}
    out["inversion"] = metrics.get("inversion")
    out["materials"] = metrics.get("materials")
    out["fill_views"] = len((metrics.get("fill") or {}).get("views") or [])
    return out


@dataclass(frozen=True)
class JobGeometry:
    """What every look shares: the target mesh with the diffusion's UVs, the N cameras, the image
    G-buffers (N views at H x W) and their bake weights (N, H, W), the (T, T) chart mask, the latent
    texture size, and the ``materials`` selection."""

    target: Mesh
    cameras: list[Camera]
    img_buf: GBuffers
    img_w: torch.Tensor
    charts: torch.Tensor
    latent_size: int
    selection: MaterialSelection
