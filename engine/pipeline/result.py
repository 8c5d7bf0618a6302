"""What the pipeline returns and what its stages share: :class:`TextureResult`, one :class:`Look` per
look of a job with variants, and :class:`JobGeometry` (stages 1 to 4, computed once for every look)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from engine.geometry.cameras import Camera
from engine.geometry.raster import GBuffers
from engine.geometry.scene_uv import SceneUV
from engine.geometry.uv import UVReport
from engine.meshdata import Mesh
from engine.params import (
    TextureParams,
)
from engine.pipeline.selection import MaterialSelection


@dataclass(frozen=True)
class TextureResult:
    """A textured mesh.

    mesh: the mesh with the UVs of ``texture`` (input coordinates and face order). texture: (3, T, T)
    float32 in [0, 1]. views: (N, 3, H, W) decoded view images that were baked. cameras: the N views.
    metrics, timings (seconds per stage), uv_report, latent_texture_size. material_textures: for a
    glTF scene, {glTF material index: (3, T, T) uint8 texture in its primitives' own UVs} (else empty).
    atlas_texture: (3, T, T) uint8, the scene's shared atlas of unwrapped primitives, or None. scene_uv: the
    scene's output UVs per primitive, or a multi-material OBJ's own UVs (None otherwise). source: the
    mesh as loaded (its own UVs). The export writes them into the input document. fill_cameras,
    fill_views: (F, 3, H, W) the fill views that were baked too (none: an empty list and None).
    variants: a job with variants: every look (:class:`Look`), the first being the one in the fields
    above; empty otherwise. chosen_materials: the materials a ``materials`` selection textured (the
    others keep their own), or None (all).
    """

    mesh: Mesh
    texture: torch.Tensor
    views: torch.Tensor
    cameras: list[Camera]
    metrics: dict
    timings: dict
    uv_report: UVReport
    latent_texture_size: int
    params: TextureParams
    backend: dict = field(default_factory=dict)
    material_textures: dict = field(default_factory=dict)
    atlas_texture: torch.Tensor | None = None
    scene_uv: SceneUV | None = None
    source: Mesh | None = None
    fill_cameras: list[Camera] = field(default_factory=list)
    fill_views: torch.Tensor | None = None
    variants: list[Look] = field(default_factory=list)
    chosen_materials: frozenset[int] | None = None
    # (R, 3, H, W) each reference's art as aligned in its view: the last R of ``cameras`` (None: none)
    reference_art: torch.Tensor | None = None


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
class Look:
    """One look of a job with variants. texture: (3, T, T); views: (N, 3, H, W) the decoded views;
    material_textures, atlas_texture: as :class:`TextureResult`'s, for this look; fill_views:
    (F, 3, H, W) or None."""

    name: str
    prompt: str
    seed: int
    texture: torch.Tensor
    views: torch.Tensor
    material_textures: dict
    atlas_texture: torch.Tensor | None
    fill_views: torch.Tensor | None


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
