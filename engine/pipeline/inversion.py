"""Alg. 2, GAN inversion in latent space: the decoded views pulled to agree in texture space by
optimizing their latents through the decoder; stage 5 (a look's views), and the fill's views inverted
against the main views held fixed (stage 6f)."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from engine.backends.base import DiffusionBackend
from engine.chunks import Chunker, slices
from engine.pipeline.context import JobContext
from engine.pipeline.fill_plan import fill_invert_steps
from engine.pipeline.progress import offset
from engine.pipeline.types import Inverted, JobGeometry
from engine.pipeline.views import Anchor, ViewTexels, anchor_gap, cross_view_spread, decode_views


def invert_look(ctx: JobContext, geo: JobGeometry, latents: torch.Tensor) -> Inverted:
    """Stage 5 for one look's final latents (N, C, h, w): decode, GAN inversion (Alg. 2), decode."""
    backend, params, memory, device = ctx.backend, ctx.params, ctx.memory, ctx.device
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
        latents, inversion = gan_inversion(ctx, latents, texels, initial=decoded_before)
        views = decode_views(backend, latents, decoder)
    else:
        views = decoded_before
    spread = cross_view_spread(views, texels, spreader)
    return Inverted(views, spread, spread_before, inversion)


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
    ctx: JobContext,
    latents: torch.Tensor,
    texels: ViewTexels,
    *,
    initial: torch.Tensor | None = None,
    fresh_average: bool = False,
    anchor: Anchor | None = None,
    stage: str = "invert",
) -> tuple[torch.Tensor, dict]:
    """Alg. 2: per iteration, the weighted average texture of all decoded views (held fixed), then each
    view's l1 difference to it back-propagated through its own decode and back-projection; Adam.

    The views are decoded and back-propagated in chunks of views, the gradient summed over chunks, so
    the result does not depend on the chunk size. With ``view_chunk`` "auto" the chunk is sized from
    the job's memory budget and one view's decode-and-backward cost, measured on the first chunk; when
    that fits fewer than all views, decoder checkpointing is measured on the next view and kept if it
    fits more (without a budget, all views at once). An explicit ``view_chunk`` runs as given. The
    average comes from the previous iteration's decodes (the first from ``initial``, the views decoded before
    inversion), which saves a decode of every view per iteration; ``fresh_average`` decodes them again
    first, as Alg. 2 is written. ``anchor``: views held fixed (the fill's: the main views), in the
    average and as targets (a texel an anchor view sees is shared); ``stage`` names the chunker.
    Stops early when the loss improves by less than ``invert_tol`` (relative) over 5 iterations (checked
    every 5 iterations: the only host read of the loop). Latents and Adam run in float32 on the
    backend's device, the decoder in the model's dtype."""
    n, c = latents.shape[0], 3
    backend, params, report, device = ctx.backend, ctx.params, ctx.progress, ctx.device
    param = latents.detach().to(device, torch.float32).clone().requires_grad_(True)
    opt = torch.optim.Adam([param], lr=params.invert_lr)
    backend.set_checkpointing(False)

    def checkpoint(on: bool) -> bool:
        backend.set_checkpointing(on)
        return backend.checkpointing == on

    chunker = Chunker(n, params.view_chunk, device, budget=ctx.memory, stage=stage, fallback=checkpoint)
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
            ctx.check_cancel()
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


def decode_fill(
    ctx: JobContext, latents: torch.Tensor, f: int, texels: ViewTexels | None, anchors: list[Anchor] | None
) -> tuple[list[torch.Tensor], list[dict | None]]:
    """Stage 6f: each look's ``f`` fill views (F, 3, H, W) decoded from its block of ``latents`` (L x F,
    C, h, w); with ``texels`` (the fill views' own, by their bake weights) and ``anchors`` (each look's
    main views, held fixed), after Alg. 2 over the block (:func:`invert_fill`). Also each look's
    inversion report (None where it did not run). Its progress runs on from the fill's diffusion."""
    params = ctx.params
    decoder = Chunker(f, params.view_chunk, ctx.device, budget=ctx.memory, stage="fill_decode")
    views, inversions = [], []
    for j, block in enumerate(latents.split(f)):
        info = None
        if texels is not None and texels.weight_sum > 0:
            at = params.steps + j * fill_invert_steps(params)  # the progress after the diffusion
            look = ctx.with_progress(offset(ctx.progress, "fill", at))
            block, info = invert_fill(look, block, texels, anchors[j], decoder)
        views.append(decode_views(ctx.backend, block, decoder))
        if info is not None:
            info["gap_after"] = anchor_gap(views[-1], texels, anchors[j], decoder)
        inversions.append(info)
    return views, inversions


def invert_fill(
    ctx: JobContext, latents: torch.Tensor, texels: ViewTexels, anchor: Anchor, decoder: Chunker
) -> tuple[torch.Tensor, dict]:
    """Stage 6f for one look: the fill views' latents (F, C, h, w) after :func:`fill_invert_steps` of
    Alg. 2 with the main views as the fixed ``anchor``, and the report (with the gap before it)."""
    before = decode_views(ctx.backend, latents, decoder)
    gap_before = anchor_gap(before, texels, anchor, decoder)
    own = ctx.with_params(invert_steps=fill_invert_steps(ctx.params))
    inverted, info = gan_inversion(own, latents, texels, initial=before, anchor=anchor, stage="fill_invert")
    return inverted, {**info, "gap_before": gap_before}
