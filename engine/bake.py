"""Stage 8, bake: fit a texture so that rendering it reproduces the views, fill what no view saw and
dilate across UV gutters so that mipmaps do not bleed.

The fit minimizes ``sum_v sum_p w * |bilinear(T, uv) - I|^2 + lambda * |grad T|^2`` by conjugate
gradients on the normal equations; the sampler and its adjoint are :func:`engine.project.gather` and
:func:`engine.project.splat` (closed form, no autograd needed: the uv buffers are fixed).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from engine.project import _selected, gather, splat, taps


@dataclass(frozen=True)
class BakeResult:
    """A fitted texture.

    texture: (C, T, T) float32, row 0 at v = 1, filled and dilated. observed: (T, T) bool texels that
    some view pixel touched. residual: final relative residual of the least-squares solve.
    """

    texture: torch.Tensor
    observed: torch.Tensor
    residual: float


def _laplacian(x: torch.Tensor) -> torch.Tensor:
    """Negative 5-point Laplacian (the gradient penalty's normal operator), Neumann borders."""
    p = F.pad(x[None], (1, 1, 1, 1), mode="replicate")[0]
    return 4 * x - p[:, :-2, 1:-1] - p[:, 2:, 1:-1] - p[:, 1:-1, :-2] - p[:, 1:-1, 2:]


def fit_texture(
    images: torch.Tensor,
    uv: torch.Tensor,
    weights: torch.Tensor,
    size: int,
    *,
    chart_mask: torch.Tensor | None = None,
    iterations: int = 60,
    smoothness: float = 1e-3,
    dilate_px: int = 8,
) -> BakeResult:
    """Fit a T x T texture to view images (N, C, H, W) at uv buffers (N, H, W, 2) with weights (N, H, W).

    chart_mask: (T, T) bool texels inside UV charts; gutters outside it are dilated from the charts.
    """
    if not 1 <= size <= 8192:
        raise ValueError(f"size must be in [1, 8192], got {size}")
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    c = images.shape[1]
    values, puv, pw, _ = _selected(images.float(), uv, weights.float())
    t = taps(puv, size, "bilinear")
    pw = pw.float()
    wsum = splat(pw[None], t).reshape(size, size)
    observed = wsum > 1e-6
    rhs = splat(values * pw, t).reshape(c, size, size)
    # Start from the back-projected average, filled, so unobserved texels begin somewhere sensible.
    x = torch.where(observed, rhs / wsum.clamp_min(1e-6), 0.0)
    x = push_pull_fill(x, observed)
    lam = smoothness * float(wsum[observed].mean()) if observed.any() else 0.0

    def normal_op(z: torch.Tensor) -> torch.Tensor:
        sampled = gather(z, t) * pw
        return splat(sampled, t).reshape(c, size, size) + lam * _laplacian(z)

    r = rhs - normal_op(x)
    p = r.clone()
    rs = (r * r).sum(dim=(1, 2))
    rs0 = rs.clamp_min(1e-30)
    for _ in range(iterations):
        ap = normal_op(p)
        alpha = rs / (p * ap).sum(dim=(1, 2)).clamp_min(1e-30)
        x = x + alpha[:, None, None] * p
        r = r - alpha[:, None, None] * ap
        rs_new = (r * r).sum(dim=(1, 2))
        if bool((rs_new / rs0 < 1e-10).all()):
            rs = rs_new
            break
        p = r + (rs_new / rs.clamp_min(1e-30))[:, None, None] * p
        rs = rs_new
    residual = float((rs / rs0).sqrt().max())
    x = torch.where(observed, x, push_pull_fill(x, observed))
    if chart_mask is not None:
        x = dilate_gutters(x, chart_mask, dilate_px)
    return BakeResult(x.clamp(0.0, 1.0), observed, residual)


def push_pull_fill(texture: torch.Tensor, known: torch.Tensor) -> torch.Tensor:
    """Fill texels where ``known`` (T, T) is False from the known ones by a push-pull pyramid."""
    if bool(known.all()) or not bool(known.any()):
        return texture
    w = known.to(texture.dtype)[None]
    levels: list[tuple[torch.Tensor, torch.Tensor]] = []
    cur_v, cur_w = texture * w, w
    while min(cur_v.shape[-2:]) > 1:
        levels.append((cur_v, cur_w))
        h, wd = cur_v.shape[-2:]
        pad = (0, wd % 2, 0, h % 2)
        v = F.avg_pool2d(F.pad(cur_v, pad)[None], 2)[0]
        ww = F.avg_pool2d(F.pad(cur_w, pad)[None], 2)[0]
        cur_v, cur_w = v, ww
    filled = cur_v / cur_w.clamp_min(1e-12)
    for v, ww in reversed(levels):
        up = F.interpolate(filled[None], scale_factor=2, mode="bilinear", align_corners=False)[0]
        up = up[:, : v.shape[1], : v.shape[2]]
        # Texels with full weight keep their own average; partial ones blend in the coarse level.
        own = v / ww.clamp_min(1e-12)
        alpha = ww.clamp(0.0, 1.0)
        filled = alpha * own + (1 - alpha) * up
    return torch.where(known[None], texture, filled)


def dilate_gutters(texture: torch.Tensor, chart_mask: torch.Tensor, pixels: int = 8) -> torch.Tensor:
    """Overwrite gutter texels within ``pixels`` of a chart with the mean of their filled neighbours,
    ring by ring, so that bilinear and mip sampling near chart borders read chart colours."""
    if pixels <= 0:
        return texture
    filled = chart_mask.clone()
    out = torch.where(filled[None], texture, 0.0)
    kernel = torch.ones(1, 1, 3, 3, dtype=texture.dtype, device=texture.device)
    for _ in range(pixels):
        wf = filled.to(texture.dtype)[None, None]
        count = F.conv2d(F.pad(wf, (1, 1, 1, 1)), kernel)[0, 0]
        ring = (~filled) & (count > 0)
        if not bool(ring.any()):
            break
        summed = F.conv2d(F.pad(out[:, None], (1, 1, 1, 1)), kernel)[:, 0]
        out = torch.where(ring[None], summed / count.clamp_min(1), out)
        filled = filled | ring
    return torch.where(filled[None], out, texture)
