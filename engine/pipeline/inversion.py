"""Alg. 2, GAN inversion in latent space: the decoded views pulled to agree in texture space by
optimizing their latents through the decoder (stage 5), and the cross-view spread that measures it."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from engine.backends.base import DiffusionBackend
from engine.chunks import Chunker, MemoryBudget, slices
from engine.geometry.project import taps
from engine.params import (
    TextureParams,
)
from engine.pipeline.diffusion import CancelCheck, Progress, check_cancel, decode_views
from engine.pipeline.result import JobGeometry


@dataclass(frozen=True)
class Inverted:
    """A look after stage 5: its decoded views (N, 3, H, W) on the device, the spreads, the report."""

    views: torch.Tensor
    spread: float
    spread_before: float
    inversion: dict


def invert_look(
    backend: DiffusionBackend,
    params: TextureParams,
    geo: JobGeometry,
    latents: torch.Tensor,
    report: Progress,
    should_cancel: CancelCheck | None,
    memory: MemoryBudget,
) -> Inverted:
    """Stage 5 for one look's final latents (N, C, h, w): decode, GAN inversion (Alg. 2), decode."""
    device = backend.device
    img_buf, img_w, cameras = geo.img_buf, geo.img_w, geo.cameras
    # 5. invert (Alg. 2): make the decoded views agree in texture space
    n = len(cameras)
    texels = ViewTexels(img_buf.uv, img_w, params.invert_texture_size, device)
    decoder = Chunker(n, params.view_chunk, device, budget=memory, stage="decode")
    spreader = Chunker(n, params.view_chunk, device, budget=memory, stage="spread")
    decoded_before = decode_views(backend, latents, decoder)
    spread_before = cross_view_spread(decoded_before, texels, spreader)
    inversion: dict = {"steps_run": 0}
    if params.invert and params.invert_steps > 0:
        latents, inversion = gan_inversion(
            backend, latents, texels, params, report, should_cancel, initial=decoded_before, memory=memory
        )
        views = decode_views(backend, latents, decoder)
    else:
        views = decoded_before
    spread = cross_view_spread(views, texels, spreader)
    return Inverted(views, spread, spread_before, inversion)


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


def inversion_pass(
    backend: DiffusionBackend,
    param: torch.Tensor,
    texels: ViewTexels,
    average: torch.Tensor,
    chunker: Chunker,
    shared: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One pass of Alg. 2's loss over the views, chunk by chunk: decode, back-project, l1 to the fixed
    ``average`` (S*S, 3), backward, over the ``shared`` (S*S,) texels (default: those two of the views
    see). Adds the gradient to ``param.grad`` (the sum over chunks equals the whole batch's); returns
    the loss sum and the decodes' summed texture values (S*S, 3)."""
    device = param.device
    shared = (texels.shared if shared is None else shared)[None, :, None]
    loss = torch.zeros((), device=device)
    value_sum = torch.zeros(texels.size * texels.size, 3, device=device)
    for s in chunker.slices():
        value, weight = texels.sums(backend.decode(param[s], views=s), s)
        # sum_t w_v |avg_v - average| without dividing by w_v: |value_v - w_v * average|, over the
        # texels other views see too (elsewhere it is 0, and its subgradient rounding noise)
        part = ((value - weight[..., None] * average[None]).abs() * shared).sum()
        part.backward()  # Adam is scale-free: the unnormalized sum keeps fp16 gradients in range
        loss += part.detach()
        value_sum += value.detach().sum(0)
    return loss, value_sum


def gan_inversion(
    backend: DiffusionBackend,
    latents: torch.Tensor,
    texels: ViewTexels,
    params: TextureParams,
    report: Progress,
    should_cancel: CancelCheck | None,
    *,
    initial: torch.Tensor | None = None,
    fresh_average: bool = False,
    memory: MemoryBudget | None = None,
    anchor: Anchor | None = None,
    stage: str = "invert",
) -> tuple[torch.Tensor, dict]:
    """Alg. 2: per iteration, the weighted average texture of all decoded views (held fixed), then each
    view's l1 difference to it back-propagated through its own decode and back-projection; Adam.

    The views are decoded and back-propagated in chunks of views, the gradient summed over chunks, so
    the result does not depend on the chunk size. With ``view_chunk`` "auto" the chunk is sized from
    ``memory`` and one view's decode-and-backward cost, measured on the first chunk; when that fits
    fewer than all views, decoder checkpointing is measured on the next view and kept if it fits more
    (without ``memory``, all views at once). An explicit ``view_chunk`` runs as given. The average
    comes from the previous iteration's decodes (the first from ``initial``, the views decoded before
    inversion), which saves a decode of every view per iteration; ``fresh_average`` decodes them again
    first, as Alg. 2 is written. ``anchor``: views held fixed (the fill's: the main views), in the
    average and as targets (a texel an anchor view sees is shared); ``stage`` names the chunker.
    Stops early when the loss improves by less than ``invert_tol`` (relative) over 5 iterations (checked
    every 5 iterations: the only host read of the loop). Latents and Adam run in float32 on the
    backend's device, the decoder in the model's dtype."""
    n, c = latents.shape[0], 3
    device = backend.device
    param = latents.detach().to(device, torch.float32).clone().requires_grad_(True)
    opt = torch.optim.Adam([param], lr=params.invert_lr)
    backend.set_checkpointing(False)

    def checkpoint(on: bool) -> bool:
        backend.set_checkpointing(on)
        return backend.checkpointing == on

    chunker = Chunker(n, params.view_chunk, device, budget=memory, stage=stage, fallback=checkpoint)
    fixed_value, fixed_weight = (anchor.value, anchor.weight) if anchor is not None else (0.0, 0.0)
    total = (texels.total + fixed_weight).clamp_min(1e-8)[:, None]  # (S*S, 1)
    shared = texels.shared if anchor is None else texels.shared | ((anchor.weight > 0) & (texels.total > 0))

    def average_of(images_of: Callable[[slice], torch.Tensor]) -> torch.Tensor:
        value = torch.zeros(texels.size * texels.size, c, device=device)
        for s in slices(n, chunker.chunk or 1):
            value += texels.sums(images_of(s), s)[0].sum(0)
        return (value + fixed_value) / total

    def fresh(s: slice) -> torch.Tensor:
        with torch.no_grad():
            return backend.decode(param[s], views=s)

    def one_pass() -> tuple[torch.Tensor, torch.Tensor]:
        opt.zero_grad(set_to_none=True)
        return inversion_pass(backend, param, texels, average, chunker, shared)

    average = average_of(lambda s: initial[s].to(device)) if initial is not None else average_of(fresh)
    losses: list[torch.Tensor] = []
    history: list[float] = []
    steps = params.invert_steps
    good = param.detach().clone()  # the latents at the last check with finite losses
    nonfinite = False
    try:
        for it in range(steps):
            check_cancel(should_cancel)
            report("invert", it, steps)
            if fresh_average and it > 0:
                average = average_of(fresh)
            loss, value_sum = chunker.run(one_pass)
            opt.step()
            losses.append(loss)
            average = (value_sum + fixed_value) / total  # the next iteration's average, from these decodes
            if len(losses) % 5 == 0 or it == steps - 1:
                history = (torch.stack(losses) / texels.weight_sum).tolist()
                if not all(math.isfinite(v) for v in history[-5:]):
                    # an fp16 overflow in the decoder's backward: keep the last good latents
                    nonfinite = True
                    with torch.no_grad():
                        param.copy_(good)
                    break
                good = param.detach().clone()
                if len(history) > 5 and history[-6] - history[-1] < params.invert_tol * history[-6]:
                    break
    finally:
        backend.set_checkpointing(False)
    history = (torch.stack(losses) / texels.weight_sum).tolist() if losses else []
    report("invert", steps, steps)
    info = {
        "steps_run": len(history),
        "loss_first": history[0] if history else None,
        "loss_last": history[-1] if history else None,
        "view_chunk": chunker.chunk,
        "checkpointing": chunker.fallback_on,
        "average": "fresh" if fresh_average else "previous_iteration",
        "stopped_nonfinite": nonfinite,
    }
    return param.detach(), info
