"""The latent diffusion model of diffusers components (:class:`DepthUNetBackend`: UNet, VAE, CLIP text
encoder), depth-conditioned or text-to-image. ``sd2-depth`` loads its weights into it
(:mod:`engine.backends.sd2`), ``tiny`` builds small random ones (:mod:`engine.backends.tiny`)."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from engine.backends.base import DiffusionBackend
from engine.errors import EngineError


def _placed(module, device: torch.device, dtype: torch.dtype):
    """Move a module (casting only when its dtype differs) and freeze it for inference."""
    first = next(module.parameters())
    if first.device != device or first.dtype != dtype:  # loaded in place already: leave it
        module = module.to(device) if first.dtype == dtype else module.to(device, dtype)
    return module.eval().requires_grad_(False)


@dataclass(frozen=True)
class Components:
    """A latent diffusion model's diffusers components: the UNet, the VAE, the CLIP text encoder and its
    tokenizer, and the scheduler."""

    unet: Any
    vae: Any
    text_encoder: Any
    tokenizer: Any
    scheduler: Any


class DepthUNetBackend(DiffusionBackend):
    """A latent diffusion model (UNet, VAE, CLIP text encoder): depth-conditioned (the UNet takes the
    latents plus one depth channel, as SD2-depth) or, with ``depth=False``, plain text-to-image (as SD
    2.1 base, for Alg. 1; the depth argument of :meth:`predict_noise` is then ignored)."""

    def __init__(
        self,
        parts: Components,
        *,
        name: str,
        model_id: str,
        device: torch.device,
        dtype: torch.dtype,
        weights_hash: str = "",
        depth: bool = True,
    ) -> None:
        unet, vae, text_encoder = parts.unet, parts.vae, parts.text_encoder
        want = vae.config.latent_channels + (1 if depth else 0)
        if unet.config.in_channels != want:
            kind = (
                "a depth model takes latents plus depth (1)"
                if depth
                else "a text-to-image model takes latents"
            )
            raise EngineError(
                f"the UNet takes {unet.config.in_channels} channels; {kind} "
                f"({vae.config.latent_channels} latent channels)",
                code="model_invalid",
            )
        self.depth_conditioned = depth
        self.name, self.model_id = name, model_id
        device = torch.device(device)
        if device.type == "cuda" and device.index is None:  # "cuda" -> the current GPU, by its index
            device = torch.device("cuda", torch.cuda.current_device())
        self.device, self.dtype = device, dtype
        self.unet, self.vae, self.text_encoder = (
            _placed(m, self.device, dtype) for m in (unet, vae, text_encoder)
        )
        self.tokenizer = parts.tokenizer
        self.scheduler = parts.scheduler
        self.latent_channels = int(vae.config.latent_channels)
        self.vae_scale_factor = 2 ** (len(vae.config.block_out_channels) - 1)
        self.resolution_multiple = self.vae_scale_factor * 2 ** (len(unet.config.block_out_channels) - 1)
        self.scaling_factor = float(getattr(vae.config, "scaling_factor", 0.18215))
        self._hash = weights_hash

    @torch.no_grad()
    def encode_prompts(self, prompts: Sequence[str], negative: Sequence[str]) -> torch.Tensor:
        texts = list(negative) + list(prompts)
        ids = self.tokenizer(
            texts,
            padding="max_length",
            max_length=self.tokenizer.model_max_length,
            truncation=True,
            return_tensors="pt",
        ).input_ids.to(self.device)
        return self.text_encoder(ids)[0].to(self.dtype)

    @torch.no_grad()
    def predict_noise(
        self, latents, timestep, embeds, depth, guidance_scale: float, views: slice | None = None
    ) -> torch.Tensor:
        n = latents.shape[0]
        total = embeds.shape[0] // 2
        pick = views or slice(0, total)
        uncond, cond = embeds[:total][pick], embeds[total:][pick]
        lat = latents.to(self.device, self.dtype)
        if self.depth_conditioned:
            lat = torch.cat([lat, depth.to(self.device, self.dtype)], dim=1)
        if guidance_scale > 1.0:
            model_in = torch.cat([lat, lat])
            out = self.unet(model_in, timestep, encoder_hidden_states=torch.cat([uncond, cond])).sample
            out_u, out_c = out[:n].float(), out[n:].float()
            out = out_u + guidance_scale * (out_c - out_u)  # guidance in float32
        else:
            out = self.unet(lat, timestep, encoder_hidden_states=cond).sample
        return out.to(torch.float32)

    def decode(self, latents: torch.Tensor, views: slice | None = None) -> torch.Tensor:
        images = self.vae.decode(latents.to(self.device, self.dtype) / self.scaling_factor).sample
        return ((images.to(torch.float32) + 1.0) / 2.0).clamp(0.0, 1.0)

    def describe(self) -> dict:
        attention = sorted({type(p).__name__ for p in self.unet.attn_processors.values()})
        return {**super().describe(), "depth_conditioned": self.depth_conditioned, "attention": attention}

    def set_checkpointing(self, enabled: bool) -> None:
        if enabled:
            self.vae.enable_gradient_checkpointing()
        else:
            self.vae.disable_gradient_checkpointing()

    @property
    def checkpointing(self) -> bool:
        return bool(getattr(self.vae.decoder, "gradient_checkpointing", False))

    @torch.no_grad()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        x = images.to(self.device, self.dtype) * 2.0 - 1.0
        return (self.vae.encode(x).latent_dist.mean * self.scaling_factor).to(torch.float32)

    def weights_hash(self) -> str:
        if not self._hash:
            h = hashlib.sha256()
            for module in (self.unet, self.vae, self.text_encoder):
                for key, tensor in sorted(module.state_dict().items()):
                    h.update(key.encode())
                    h.update(tensor.detach().cpu().contiguous().float().numpy().tobytes())
            self._hash = h.hexdigest()
        return self._hash
