"""The views as the stages hold them: decoded from their latents in chunks, and in texture space: the
per-view texel sums (:class:`ViewTexels`) that Alg. 2's loss and the cross-view spread run on, and the
views an inversion holds fixed (:class:`Anchor`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from engine.backends.base import DiffusionBackend
from engine.chunks import Chunker
from engine.geometry.project import taps


def decode_views(backend: DiffusionBackend, latents: torch.Tensor, chunker: Chunker) -> torch.Tensor:
    """(N, 3, H, W) float32 images of (N, C, h, w) latents, decoded in chunks of views, no grad."""
    with torch.no_grad():
        return chunker.map(lambda s: backend.decode(latents[s], views=s).float())


class ViewTexels:
    """Nearest-texel taps of every weighted pixel of N views, kept on a device, for per-view sums in
    texture space over any chunk of views (the inversion's loss, the cross-view spread).

    texel, weight, view, pixel: (P,) flat texel index, pixel weight, view index and flat pixel index
    within its view, for the P pixels with weight > 0, sorted by view; offsets: N + 1 starts into P.
    total: (S*S,) float32 summed weight per texel over all views. shared: (S*S,) bool, texels that two
    or more views see. size: S.
    """

    def __init__(self, uv: torch.Tensor, weights: torch.Tensor, size: int, device: torch.device) -> None:
        uv, weights = uv.cpu(), weights.cpu()
        n, h, w = weights.shape
        sel = weights > 0
        view, row, col = torch.nonzero(sel, as_tuple=True)
        self.size, self.n, self.pixels = size, n, h * w
        self.texel = taps(uv[sel], size, "nearest").index[:, 0].to(device)
        self.weight = weights[sel].to(device, torch.float32)
        self.view = view.to(device)
        self.pixel = (row * w + col).to(device)
        self.offsets = [0, *torch.cumsum(sel.flatten(1).sum(1), 0).tolist()]
        self.total = torch.zeros(size * size, device=device).index_add_(0, self.texel, self.weight)
        self.weight_sum = float(self.weight.sum())
        cells = size * size
        pairs = torch.unique(self.view * cells + self.texel)  # (view, texel) pairs that occur
        self.shared = torch.bincount(pairs % cells, minlength=cells) >= 2

    def sums(self, images: torch.Tensor, views: slice) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-view weighted sums of ``images`` (n, C, H, W), the views ``views``, differentiable.

        Returns value (n, S*S, C) and weight (n, S*S)."""
        a, b = views.start or 0, views.stop
        lo, hi = self.offsets[a], self.offsets[b]
        local = self.view[lo:hi] - a
        dest = local * (self.size * self.size) + self.texel[lo:hi]
        w = self.weight[lo:hi]
        c = images.shape[1]
        flat = images.permute(0, 2, 3, 1).reshape(-1, c)
        vals = flat[local * self.pixels + self.pixel[lo:hi]].float() * w[:, None]
        cells = (b - a) * self.size * self.size
        value = torch.zeros(cells, c, device=images.device).index_add(0, dest, vals)
        weight = torch.zeros(cells, device=images.device).index_add_(0, dest, w)
        return value.view(b - a, -1, c), weight.view(b - a, -1)


def cross_view_spread(images: torch.Tensor, texels: ViewTexels, chunker: Chunker | None = None) -> float:
    """Weighted per-texel standard deviation of the views' colours, averaged over texels that two or
    more views see (0 = the views agree everywhere). Accumulated over the chunks of views of
    ``chunker`` (all views at once without one):
    ``var = (sum_v value_v^2 / w_v - (sum_v value_v)^2 / W) / W`` per texel and channel."""
    n, c = images.shape[:2]
    device = texels.texel.device
    chunker = chunker or Chunker(n, n, device)
    cells = texels.size * texels.size
    sq = torch.zeros(cells, c, dtype=torch.float64, device=device)
    total_value = torch.zeros(cells, c, dtype=torch.float64, device=device)
    seen_count = torch.zeros(cells, dtype=torch.int32, device=device)
    with torch.no_grad():
        for s in chunker.slices():
            value, weight = texels.sums(images[s].to(device), s)
            value, weight = value.double(), weight.double()
            seen = weight > 1e-8
            sq += torch.where(seen[..., None], value * value / weight.clamp_min(1e-8)[..., None], 0.0).sum(0)
            total_value += value.sum(0)
            seen_count += seen.sum(0, dtype=torch.int32)
        total = texels.total.double().clamp_min(1e-8)[:, None]
        var = ((sq - total_value * total_value / total) / total).clamp_min(0.0)
        multi = seen_count >= 2
        if not bool(multi.any()):
            return 0.0
        return float(var.sum(1).sqrt()[multi].mean())


@dataclass(frozen=True)
class Anchor:
    """Views an inversion holds fixed (the fill's: the main views, already inverted), as the texel
    sums of :meth:`ViewTexels.sums` over all of them: value (S*S, 3) weighted colours, weight (S*S,)."""

    value: torch.Tensor
    weight: torch.Tensor

    @classmethod
    def of(cls, images: torch.Tensor, texels: ViewTexels, chunker: Chunker) -> Anchor:
        """The anchor of ``images`` (N, 3, H, W), the views ``texels`` was made for."""
        device = texels.texel.device
        value = torch.zeros(texels.size * texels.size, 3, device=device)
        weight = torch.zeros(texels.size * texels.size, device=device)
        with torch.no_grad():
            for s in chunker.slices():
                v, w = texels.sums(images[s].to(device), s)
                value += v.sum(0)
                weight += w.sum(0)
        return cls(value, weight)

    def plus(self, other: Anchor) -> Anchor:
        return Anchor(self.value + other.value, self.weight + other.weight)


def anchor_gap(images: torch.Tensor, texels: ViewTexels, anchor: Anchor, chunker: Chunker) -> float:
    """How far the views ``images`` (N, 3, H, W) are from the ``anchor`` where both paint: the mean
    over those texels of the absolute difference of their weighted colours (mean over channels)."""
    fixed = Anchor.of(images, texels, chunker)
    both = (fixed.weight > 1e-8) & (anchor.weight > 1e-8)
    if not bool(both.any()):
        return 0.0
    mine = fixed.value[both] / fixed.weight[both, None]
    theirs = anchor.value[both] / anchor.weight[both, None]
    return float((mine - theirs).abs().mean())
