"""Alg. 3's denoising loop: MultiDiffusion of N views on a spherical-harmonic latent texture, with
known pixels blended in (a ``materials`` selection's kept parts, the references, the fill's painted
texture)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import torch

from engine.backends.base import DiffusionBackend, ViewSet
from engine.chunks import Chunker, MemoryBudget
from engine.geometry.cameras import Camera
from engine.geometry.project import SHProjector, SHTexture
from engine.params import LookSpec, TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.types import KnownPixels, LatentViews


def view_prompt(prompt: str, label: str, enabled: bool) -> str:
    return f"{prompt}, {label} view" if enabled else prompt


def multiview_diffusion(
    ctx: JobContext,
    views: LatentViews,
    *,
    known: KnownPixels | None = None,
    seed: int | None = None,
    stage: str = "diffuse",
    looks: list[LookSpec] | None = None,
    variant_alpha: float = 0.0,
) -> torch.Tensor:
    """Alg. 3's loop over ``views``: render U per view, one guided UNet call over the views (in chunks
    of views that fit the job's memory budget), a scheduler step per view, back-project and solve the
    SH least squares. Everything stays on the backend's device, in float32 (the UNet runs in the
    model's dtype inside the backend); the timesteps go to the device once, so the loop makes no
    host-to-device copy per UNet call.

    ``looks`` (a job with variants): L looks denoised together, one SH latent texture each, their
    L x N views through the same chunked UNet calls; each look draws from its own seed, so with
    ``variant_alpha`` 0 a look is what a job of its own would make. ``variant_alpha`` > 0 is Alg. 1's
    joint update: every look starts from the first look's noise, and after every step each look's
    texture moves that share of the way to the looks' mean.

    ``known`` (the fill pass): before every UNet call the known pixels' latents are replaced by the
    known rendering's latents noised to that step, and the result ends on them (blended latent
    diffusion), so only the unknown pixels are generated, to match. ``seed`` (default: the job's) seeds
    the draws of a single look; ``stage`` names the progress reports. Returns the views' final latents
    (L x N, C, h, w), look by look."""
    backend, params, device = ctx.backend, ctx.params, ctx.device
    seed = params.seed if seed is None else seed
    looks = looks or [LookSpec("", params.prompt or "", params.negative_prompt, seed)]
    cameras, lat_buf = views.cameras, views.buf
    n, c, nl, h = len(cameras), backend.latent_channels, len(looks), lat_buf.resolution
    mask = lat_buf.mask[:, None].to(device)
    depth = views.depth.to(device)
    rows_depth = depth.repeat(nl, 1, 1, 1) if nl > 1 else depth
    gens = [torch.Generator(device=device).manual_seed(look.seed) for look in looks]
    shared = variant_alpha > 0 and nl > 1
    backend.prepare(
        ViewSet(list(cameras) * nl, h, ctx.glctx, tuple(look.prompt for look in looks for _ in cameras))
    )
    embeds = encode_look_prompts(backend, params, cameras, looks)
    unets = unet_chunkers(n, nl, shared, params, device, ctx.memory, stage)

    scheduler = backend.scheduler
    scheduler.set_timesteps(params.steps)
    draw = NoiseDraws(c, views.texture_size, params.sh_order, device)
    projector = SHProjector(
        lat_buf.uv, views.weights, lat_buf.view_dirs, views.texture_size, params.sh_order, params.alpha,
        device=device,
    )  # fmt: skip
    render = projector.render
    us, backgrounds, fixed_bg, bg_noises = draw.initial(backend, params, gens, n, h, shared)

    def views_of(us: list[SHTexture], backgrounds: list[torch.Tensor]) -> torch.Tensor:
        x = [torch.where(mask, render(u), bg) for u, bg in zip(us, backgrounds, strict=True)]
        return x[0] if nl == 1 else torch.cat(x)

    if known is not None and known.noise is None:
        # the known pixels take the views' own starting noise to each step: a surface point then has
        # one noise in both terms of the soft blend, whose variance stays 1 across the band
        sigma0 = float(getattr(scheduler, "init_noise_sigma", 1.0))
        known = dataclasses.replace(known, noise=views_of(us, backgrounds) / sigma0)

    # the scheduler's own arithmetic stays on host scalars; the UNet gets the device copies
    timesteps = list(scheduler.timesteps)
    on_device = scheduler.timesteps.to(device)
    for i, t in enumerate(timesteps):
        ctx.check_cancel()
        ctx.progress(stage, i, len(timesteps))
        t_dev = on_device[i]
        # a. every view's latent from its look's shared texture; off-mesh pixels keep their own
        if fixed_bg is not None:
            backgrounds = [
                scheduler.add_noise(fixed_bg.expand(n, -1, -1, -1), noise, t_dev.reshape(1))
                for noise in bg_noises
            ]
        x = views_of(us, backgrounds)
        if known is not None:  # the known pixels, noised to this step
            x = known.blend(x, scheduler, t_dev)
        # b. the guided UNet over all views of all looks (2 x rows with CFG), chunked by rows
        model_in = scheduler.scale_model_input(x, t)
        out = guided_noise(backend, unets, model_in, t_dev, embeds, rows_depth, params.guidance_scale)
        # c. the scheduler step per view (its noise, if any, drawn in texture space too)
        extra = {}
        if params.scheduler == "ddim" and params.eta > 0:
            noise = draw.variance(gens, mask, render, n, h, shared)
            extra = {"eta": params.eta, "variance_noise": noise}
        x_prev = scheduler.step(out, t, x, **extra).prev_sample
        # d. back-project and solve U = (1 - alpha) LSQ_N + alpha LSQ_0, per look
        blocks = list(x_prev.split(n)) if nl > 1 else [x_prev]
        us = [projector.fuse(b) for b in blocks]
        if shared:  # Alg. 1's joint update, in texture space
            mean = torch.stack([u.coeffs for u in us]).mean(0)
            us = [SHTexture((1.0 - variant_alpha) * u.coeffs + variant_alpha * mean, u.weight) for u in us]
        backgrounds = blocks
    ctx.progress(stage, len(timesteps), len(timesteps))
    final = views_of(us, backgrounds)
    return final if known is None else known.blend(final, None, None)


def unet_chunkers(
    n: int,
    looks: int,
    shared: bool,
    params: TextureParams,
    device: torch.device,
    memory: MemoryBudget | None,
    stage: str,
) -> list[Chunker]:
    """The chunkers of the UNet calls over ``looks`` x ``n`` rows: one over every row when the looks are
    coupled (``shared``), else one per look, so that an independent look is its own job's result (a
    chunker measures on its first call, as in its own job)."""
    name = "unet" if stage == "diffuse" else f"{stage}_unet"
    if shared or looks == 1:
        return [Chunker(n * looks, params.view_chunk, device, budget=memory, stage=name)]
    return [Chunker(n, params.view_chunk, device, budget=memory, stage=name) for _ in range(looks)]


def guided_noise(
    backend: DiffusionBackend,
    unets: list[Chunker],
    model_in: torch.Tensor,
    t: torch.Tensor,
    embeds: torch.Tensor,
    depth: torch.Tensor,
    guidance_scale: float,
) -> torch.Tensor:
    """The guided noise prediction (rows, C, h, w) for every row of ``model_in``: each chunker of
    :func:`unet_chunkers` runs over its own block of rows, in chunks that fit the budget."""
    block = model_in.shape[0] // len(unets)

    def predict(s: slice, at: int) -> torch.Tensor:
        rows = slice(at + s.start, at + s.stop)
        return backend.predict_noise(model_in[rows], t, embeds, depth[rows], guidance_scale, views=rows)

    outs = [unet.map(lambda s, at=j * block: predict(s, at)) for j, unet in enumerate(unets)]
    return outs[0] if len(outs) == 1 else torch.cat(outs)


class NoiseDraws:
    """The denoising loop's Gaussian draws on ``device``, each from a look's own generator: C-channel
    noise in view space, and in texture space as order-0 SH (S x S, ``order``'s coefficients) so every
    view sees the same noise."""

    def __init__(self, channels: int, size: int, order: int, device: torch.device) -> None:
        self.c, self.size, self.k, self.device = channels, size, (order + 1) ** 2, device

    def randn(self, gen: torch.Generator, *shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen, device=self.device)

    def texture_noise(self, gen: torch.Generator) -> SHTexture:
        s, device = self.size, self.device
        coeffs = torch.zeros(self.k, self.c, s, s, device=device)
        coeffs[0] = self.randn(gen, self.c, s, s) * (2.0 * math.sqrt(math.pi))
        return SHTexture(coeffs, torch.ones(s, s, device=device))

    def variance(
        self,
        gens: list[torch.Generator],
        mask: torch.Tensor,
        render: Callable[[SHTexture], torch.Tensor],
        n: int,
        h: int,
        shared: bool,
    ) -> torch.Tensor:
        """DDIM's step noise (L x N, C, h, h) for L looks: in texture space on the mesh (``mask``
        (N, 1, h, h)), in view space off it. Coupled looks (``shared``) share one draw, which their
        joint update would otherwise average away (Alg. 1)."""
        own = gens[:1] if shared else gens
        drawn = [
            torch.where(mask, render(self.texture_noise(g)), self.randn(g, n, self.c, h, h)) for g in own
        ]
        if shared:
            drawn = drawn * len(gens)
        return drawn[0] if len(drawn) == 1 else torch.cat(drawn)

    def initial(
        self,
        backend: DiffusionBackend,
        params: TextureParams,
        gens: list[torch.Generator],
        n: int,
        h: int,
        shared: bool,
    ) -> tuple[list[SHTexture], list[torch.Tensor], torch.Tensor | None, list[torch.Tensor]]:
        """Each look's starting SH latent texture and (N, C, h, h) off-mesh background, scaled by the
        scheduler's initial sigma; with ``background`` "fixed", the grey background's latent (1, C, h, h)
        and each look's noise for it. ``shared`` (Alg. 1): every look starts from the first's."""
        sigma0 = float(getattr(backend.scheduler, "init_noise_sigma", 1.0))
        us, backgrounds = [], []
        for gen in gens:
            u = self.texture_noise(gen)
            us.append(SHTexture(u.coeffs * sigma0, u.weight))
            backgrounds.append(self.randn(gen, n, self.c, h, h) * sigma0)
        fixed_bg, bg_noises = None, []
        if params.background == "fixed":
            grey = torch.full((1, 3, h * backend.vae_scale_factor, h * backend.vae_scale_factor), 0.5)
            fixed_bg = backend.encode(grey).to(self.device)
            bg_noises = [self.randn(gen, n, self.c, h, h) for gen in gens]
        if shared:
            nl = len(gens)
            us, backgrounds = [us[0]] * nl, [backgrounds[0]] * nl
            if fixed_bg is not None:
                bg_noises = [bg_noises[0]] * nl
        return us, backgrounds, fixed_bg, bg_noises


def encode_look_prompts(
    backend: DiffusionBackend, params: TextureParams, cameras: list[Camera], looks: list[LookSpec]
) -> torch.Tensor:
    """The prompt embeddings of L looks' N views, laid out as the backends index them: every row's
    negative, then every row's prompt (2 x L x N rows). Each look is encoded on its own: a batch's size
    changes a CPU matmul's last bits, and a look must be what a job of its own would make."""
    n = len(cameras)
    parts = [
        backend.encode_prompts(
            [view_prompt(look.prompt, cam.label, params.view_prompts) for cam in cameras],
            [look.negative_prompt] * n,
        )
        for look in looks
    ]
    return parts[0] if len(looks) == 1 else torch.cat([p[:n] for p in parts] + [p[n:] for p in parts])
