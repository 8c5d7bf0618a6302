"""Alg. 1, consistent 2D diffusion: N images from N prompts whose masked region agrees.

Shared noise inside the mask; each step ``U = where(m, alpha * U' + (1 - alpha) * mean(U'), U')``.
With alpha = 1 every image is the independent generation from the same noise; with alpha = 0 the masked
latents are identical.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from engine.backends.base import DiffusionBackend
from engine.chunks import Chunker, MemoryBudget
from engine.errors import ParamError
from engine.params import ImagesParams
from engine.pipeline.progress import CancelCheck, Progress, check_cancel
from engine.pipeline.views import decode_views


def center_crop_mask(resolution: int, pixels: int) -> torch.Tensor:
    """(H, W) bool: the centred square of side ``pixels``."""
    if not 0 < pixels <= resolution:
        raise ValueError(f"center_crop must be in [1, {resolution}], got {pixels}")
    m = torch.zeros(resolution, resolution, dtype=torch.bool)
    lo = (resolution - pixels) // 2
    m[lo : lo + pixels, lo : lo + pixels] = True
    return m


def consistent_images(
    backend: DiffusionBackend,
    params: ImagesParams,
    mask: torch.Tensor,
    *,
    progress: Progress | None = None,
    should_cancel: CancelCheck | None = None,
    return_latents: bool = False,
    memory: MemoryBudget | None = None,
):
    """Run Alg. 1. ``mask`` is (H, W) bool at image resolution. Returns (N, 3, H, W) images in [0, 1]
    (and the final latents when ``return_latents``). The UNet and the decoder run in chunks of images
    sized from ``memory`` (default: the device's "auto" budget)."""
    params.check()
    if params.resolution % backend.resolution_multiple:
        raise ParamError(
            f"resolution must be a multiple of {backend.resolution_multiple}, got {params.resolution}"
        )
    if mask.shape != (params.resolution, params.resolution):
        raise ValueError(f"mask must be {params.resolution} x {params.resolution}, got {tuple(mask.shape)}")
    report = progress or (lambda stage, step, total: None)
    n, c = len(params.prompts), backend.latent_channels
    h = params.resolution // backend.vae_scale_factor
    device = backend.device
    memory = memory or MemoryBudget.for_device(device)
    memory.start()
    m = F.interpolate(mask[None, None].float(), size=(h, h), mode="nearest")[0, 0].bool().to(device)

    # 1. shared noise in the mask, independent noise outside (on the backend's device, float32)
    gen = torch.Generator(device=device).manual_seed(params.seed)
    shared = torch.randn(1, c, h, h, generator=gen, device=device)
    independent = torch.randn(n, c, h, h, generator=gen, device=device)
    scheduler = backend.scheduler
    scheduler.set_timesteps(params.steps)
    u = torch.where(m, shared, independent) * float(getattr(scheduler, "init_noise_sigma", 1.0))

    # 2. prompts, and a flat depth condition for a depth-conditioned model (Alg. 1 has no geometry;
    #    a text-to-image model ignores it)
    embeds = backend.encode_prompts(list(params.prompts), [params.negative_prompt] * n)
    depth = torch.zeros(n, 1, h, h, device=device)
    unet = Chunker(n, "auto", device, budget=memory, stage="unet")
    on_device = scheduler.timesteps.to(device)  # the UNet's timesteps, copied to the device once

    # 3. the denoising loop with the joint update
    timesteps = list(scheduler.timesteps)
    for i, t in enumerate(timesteps):
        check_cancel(should_cancel)
        report("diffuse", i, len(timesteps))
        model_in = scheduler.scale_model_input(u, t)
        out = unet.map(
            lambda s, model_in=model_in, t_dev=on_device[i]: backend.predict_noise(
                model_in[s], t_dev, embeds, depth[s], params.guidance_scale, views=s
            )
        )
        stepped = scheduler.step(out, t, u).prev_sample
        mean = stepped.mean(dim=0, keepdim=True)
        u = torch.where(m, params.alpha * stepped + (1.0 - params.alpha) * mean, stepped)
    report("diffuse", len(timesteps), len(timesteps))

    # 4. decode
    decoder = Chunker(n, "auto", device, budget=memory, stage="decode")
    images = decode_views(backend, u, decoder).cpu()
    return (images, u.cpu()) if return_latents else images


def independent_images(
    backend: DiffusionBackend, params: ImagesParams, initial: torch.Tensor
) -> torch.Tensor:
    """Reference for alpha = 1: each prompt denoised alone from its given initial latent (1, C, h, w)."""
    out = []
    for i, prompt in enumerate(params.prompts):
        scheduler = backend.scheduler
        scheduler.set_timesteps(params.steps)
        u = initial[i : i + 1].to(backend.device)
        embeds = backend.encode_prompts([prompt], [params.negative_prompt])
        depth = torch.zeros(1, 1, u.shape[2], u.shape[3], device=backend.device)
        for t in scheduler.timesteps:
            noise = backend.predict_noise(
                scheduler.scale_model_input(u, t), t, embeds, depth, params.guidance_scale
            )
            u = scheduler.step(noise, t, u).prev_sample
        out.append(u.cpu())
    return torch.cat(out)


__all__ = ["ImagesParams", "center_crop_mask", "consistent_images", "independent_images"]
