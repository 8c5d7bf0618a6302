"""What the stages hand one another: the known pixels of a denoising loop and the views it runs over,
what every look shares (:class:`JobGeometry`), and each stage's outcome for a look (inverted, filled,
baked). The result itself is :mod:`engine.io.result`'s."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from engine.geometry.cameras import Camera
from engine.geometry.raster import GBuffers
from engine.geometry.scene_uv import SceneUV
from engine.geometry.uv import UVReport
from engine.io.channels import BASE_COLOR
from engine.io.result import ATLAS, JOB_UV
from engine.meshdata import Mesh
from engine.params import TextureParams
from engine.pipeline.selection import MaterialSelection


@dataclass(frozen=True)
class KnownPixels:
    """Pixels of the views being denoised that must come out as they are (the fill pass).

    latents: (N, C, h, w) the known rendering's clean latents, or (L x N, C, h, w) each look's own.
    mask: (N, 1, h, w) float in [0, 1]: 1 known, 0 generated, soft across the edge (both repeated for
    L looks' L x N rows where they hold N). noise: (L x N, C,
    h, w) the fixed noise that takes the known latents to each step (with DDIM's deterministic steps,
    one draw keeps them on one trajectory); None (the default): the views' own starting noise, which
    :func:`engine.pipeline.diffusion.multiview_diffusion` fills in, so that the blend keeps the noise's
    variance across the band.
    """

    latents: torch.Tensor
    mask: torch.Tensor
    noise: torch.Tensor | None = None

    def blend(self, x: torch.Tensor, scheduler, t: torch.Tensor | None) -> torch.Tensor:
        """``x`` with the known pixels replaced by their latents noised to step ``t`` (clean: None)."""
        latents, mask = self.latents, self.mask
        if x.shape[0] > latents.shape[0]:  # several looks: the same known pixels for each
            latents = latents.repeat(x.shape[0] // latents.shape[0], 1, 1, 1)
        if x.shape[0] > mask.shape[0]:  # one mask for every look's known pixels
            mask = mask.repeat(x.shape[0] // mask.shape[0], 1, 1, 1)
        z = latents if t is None else scheduler.add_noise(latents, self.noise, t.reshape(1))
        return mask * z + (1.0 - mask) * x


@dataclass(frozen=True)
class LatentViews:
    """The N views a denoising loop runs over, at latent resolution: their cameras, G-buffers (h x w),
    back-projection weights (N, h, w), depth condition (N, 1, h, w), and the side of their SH latent
    texture."""

    cameras: list[Camera]
    buf: GBuffers
    weights: torch.Tensor
    depth: torch.Tensor
    texture_size: int


@dataclass(frozen=True)
class JobGeometry:
    """What every look shares: the input mesh (``source``) and the target mesh with the diffusion's UVs,
    the N cameras, the image G-buffers (N views at H x W) and their bake weights (N, H, W), the (T, T)
    chart mask, the latent texture size, the ``materials`` selection, how the UVs were made, and a
    scene's (or a multi-material OBJ's) output UVs (None for a single mesh)."""

    source: Mesh
    target: Mesh
    cameras: list[Camera]
    img_buf: GBuffers
    img_w: torch.Tensor
    charts: torch.Tensor
    latent_size: int
    selection: MaterialSelection
    uv_report: UVReport
    scene_uv: SceneUV | None


@dataclass(frozen=True)
class Inverted:
    """A look after stage 5: its decoded views (N, 3, H, W) on the device, the spreads, the report."""

    views: torch.Tensor
    spread: float
    spread_before: float
    inversion: dict


@dataclass(frozen=True)
class FillOutcome:
    """What the fill stage did for a look.

    cameras: the F fill views. views: (F, 3, H, W) their decoded images, or None. uv, weights: (F, H, W,
    2) and (F, H, W) their uv buffers and bake weights (0 where the main pass's texture is kept).
    visible, seen_before, seen_after: (G*G,) bool cells of the visibility grid (None when the fill is
    off). cell_face: (G*G,) int64 face under each cell, -1 outside the charts. info: the plan's report.
    coverage_before: the chart coverage of the main views' own bake.
    """

    cameras: list[Camera]
    views: torch.Tensor | None
    uv: torch.Tensor | None
    weights: torch.Tensor | None
    visible: torch.Tensor | None
    seen_before: torch.Tensor | None
    seen_after: torch.Tensor | None
    cell_face: torch.Tensor | None
    info: dict
    coverage_before: float | None

    @classmethod
    def none(cls, params: TextureParams) -> FillOutcome:
        return cls([], None, None, None, None, None, None, None, {"mode": params.fill_mode, "cap": 0}, None)

    def metrics(self, face_material: np.ndarray, material_report: list[dict]) -> dict:
        """metrics.json's visibility figures and ``fill`` section; adds each material's own visible
        coverage to its entry of ``material_report``."""
        if self.visible is None:
            return {"visible_coverage": None, "visible_coverage_after_fill": None, **self.info, "views": []}
        total = max(1, int(self.visible.sum()))
        before = int(self.seen_before.sum()) / total
        after = int(self.seen_after.sum()) / total
        cell_mat = torch.full_like(self.cell_face, -1)
        inside = self.cell_face >= 0
        cell_mat[inside] = torch.from_numpy(face_material)[self.cell_face[inside]]
        for entry in material_report:
            cells = self.visible & (cell_mat == int(entry["material"]))
            n = int(cells.sum())
            entry["visible_texels"] = n
            entry["visible_coverage"] = int((self.seen_before & cells).sum()) / n if n else None
            entry["visible_coverage_after_fill"] = int((self.seen_after & cells).sum()) / n if n else None
        return {"visible_coverage": before, "visible_coverage_after_fill": after, **self.info}


@dataclass(frozen=True)
class LookOutcome:
    """One look baked. textures: {surface: {channel: (C, T, T)}} (:class:`engine.io.result.Look`'s);
    views: (N, 3, H, W); fill_views: (F, 3, H, W) or None; metrics: the look's figures."""

    textures: dict
    views: torch.Tensor
    fill_cameras: list[Camera]
    fill_views: torch.Tensor | None
    metrics: dict

    @property
    def texture(self) -> torch.Tensor:
        """The base colour on the job's UVs: (3, T, T)."""
        return self.textures[JOB_UV][BASE_COLOR]


def surfaces(texture: torch.Tensor, material_textures: dict, atlas: torch.Tensor | None) -> dict:
    """{surface: {channel: texture}} of a look's base colour on the job's UVs, its materials' own
    (a texture several materials share stays one tensor) and a scene's atlas."""
    out: dict = {JOB_UV: {BASE_COLOR: texture}}
    out.update({m: {BASE_COLOR: t} for m, t in sorted(material_textures.items())})
    if atlas is not None:
        out[ATLAS] = {BASE_COLOR: atlas}
    return out
