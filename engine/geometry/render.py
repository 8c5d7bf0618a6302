"""Colour renders of textured meshes from G-buffers: material shading, previews, grids and strips."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from engine.geometry.cameras import Camera
from engine.geometry.project import sample_texture
from engine.geometry.raster import GBuffers, GLContext, rasterize
from engine.meshdata import Mesh

BACKGROUND = (0.5, 0.5, 0.5)


def image_to_tensor(image: np.ndarray) -> torch.Tensor:
    """(H, W, C) uint8 image -> (3, H, W) float32 in [0, 1] (RGB only)."""
    return torch.from_numpy(np.ascontiguousarray(image[..., :3])).permute(2, 0, 1).float() / 255.0


def tensor_to_image(t: torch.Tensor) -> np.ndarray:
    """(3, H, W) float in [0, 1] (or uint8, as :func:`as_stored` keeps a texture) -> (H, W, 3) uint8."""
    if t.dtype == torch.uint8:
        return t.detach().permute(1, 2, 0).contiguous().numpy()
    return (t.detach().clamp(0, 1).permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)


def as_stored(t: torch.Tensor) -> torch.Tensor:
    """(3, H, W) float in [0, 1] -> (3, H, W) uint8 on the CPU, as every output writes it: a finished
    texture kept until the export takes a quarter of its float32 bytes."""
    return (t.detach().cpu().clamp(0, 1) * 255.0 + 0.5).to(torch.uint8)


def material_colors(mesh: Mesh, gbuf: GBuffers, mode: str = "bilinear") -> torch.Tensor:
    """(N, 3, H, W) base colour of each pixel from its face's material (texture times factor); 0 off-mesh."""
    n, h, w = gbuf.mask.shape
    out = torch.zeros(n, 3, h, w)
    face_mat = torch.from_numpy(mesh.face_material)
    pix_mat = torch.where(gbuf.mask, face_mat[gbuf.face_id.clamp_min(0)], -1)
    for index, material in enumerate(mesh.materials):
        sel = pix_mat == index
        if not bool(sel.any()):
            continue
        factor = torch.tensor(material.base_color[:3]).view(1, 3, 1, 1)
        if material.image is None:
            colour = factor.expand(n, 3, h, w)
        else:
            colour = sample_texture(image_to_tensor(material.image), gbuf.uv, mode) * factor
        out = torch.where(sel[:, None], colour, out)
    return out


def shade(colors: torch.Tensor, gbuf: GBuffers, *, lit: bool = True, background=BACKGROUND) -> torch.Tensor:
    """Composite colours on a background; ``lit`` darkens grazing faces a little (a headlight)."""
    img = colors
    if lit:
        cos = (gbuf.normal * gbuf.view_dirs[:, None, None, :]).sum(-1).abs()
        img = img * (0.6 + 0.4 * cos)[:, None]
    bg = torch.tensor(background, dtype=img.dtype).view(1, 3, 1, 1)
    return torch.where(gbuf.mask[:, None], img, bg)


def render_textured(
    glctx: GLContext,
    mesh: Mesh,
    cameras: Sequence[Camera],
    resolution: int,
    *,
    texture: torch.Tensor | None = None,
    lit: bool = True,
) -> torch.Tensor:
    """(N, 3, H, W) renders of the mesh with ``texture`` (3, T, T) at its UVs, or its own materials."""
    gbuf = rasterize(
        glctx,
        mesh.normalized_vertices(),
        mesh.faces,
        cameras,
        resolution,
        uv=mesh.uv,
        face_mask=mesh.valid_faces(),
    )
    colors = material_colors(mesh, gbuf) if texture is None else sample_texture(texture, gbuf.uv, "bilinear")
    return shade(colors * gbuf.mask[:, None], gbuf, lit=lit)


def grid(images: torch.Tensor, columns: int | None = None, pad: int = 4) -> np.ndarray:
    """Tile (N, 3, H, W) images into one (H', W', 3) uint8 picture, ``columns`` per row."""
    n, _, h, w = images.shape
    cols = columns or int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    canvas = np.full((rows * h + (rows + 1) * pad, cols * w + (cols + 1) * pad, 3), 255, np.uint8)
    for i in range(n):
        r, c = divmod(i, cols)
        y, x = pad + r * (h + pad), pad + c * (w + pad)
        canvas[y : y + h, x : x + w] = tensor_to_image(images[i])
    return canvas
