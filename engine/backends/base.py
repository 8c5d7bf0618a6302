"""The diffusion backend interface every backend of :mod:`engine.registry` implements, and what its
loader is given (:class:`LoadRequest`)."""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F

from engine.meshdata import Mesh


@dataclass(frozen=True)
class ViewSet:
    """What a backend may know of the views being denoised (the oracle renders its reference there).

    cameras: the N cameras. latent_resolution: h = w of the latents. glctx: the caller's GL context.
    prompts: the N rows' prompts (a job with several looks denoises each camera once per look), or ()
    """

    cameras: Sequence
    latent_resolution: int
    glctx: object
    prompts: tuple[str, ...] = ()


@dataclass(frozen=True)
class LoadRequest:
    """What a backend's loader (:attr:`engine.registry.BackendSpec.loader`) is given: the device, the
    weights' folders (None: the environment's, then the Hugging Face cache), the scheduler, the seed of
    random weights, the reference mesh of a backend that paints one (the oracle), and the backend's own
    ``options`` (the oracle's: scale_factor, color_shift, offset_px, perturb; others take none)."""

    device: str = "cpu"
    model_path: str | os.PathLike[str] | None = None
    t2i_model_path: str | os.PathLike[str] | None = None
    scheduler: str = "ddim"
    seed: int = 0
    reference: Mesh | None = None
    options: Mapping[str, Any] = field(default_factory=dict)


class DiffusionBackend(ABC):
    """Prompt encoding, guided noise prediction with a depth condition, a VAE and a scheduler.

    Latents are (N, latent_channels, h, w) with h = image resolution / vae_scale_factor; images are
    (N, 3, H, W) in [0, 1]. Every call runs on ``self.device`` in ``self.dtype`` and returns float32
    on that device. ``views`` (a slice) says which of the views given to :meth:`prepare` a chunk of
    latents holds, so that callers may run any batch over views in chunks.
    """

    name: str = "backend"
    model_id: str = ""
    latent_channels: int = 4
    vae_scale_factor: int = 8
    resolution_multiple: int = 64
    device: torch.device = torch.device("cpu")
    dtype: torch.dtype = torch.float32
    scheduler = None

    @abstractmethod
    def encode_prompts(self, prompts: Sequence[str], negative: Sequence[str]) -> torch.Tensor:
        """(2N, L, D) text embeddings: the N negative (unconditional) ones, then the N prompts."""

    @abstractmethod
    def predict_noise(
        self,
        latents: torch.Tensor,
        timestep,
        embeds: torch.Tensor,
        depth: torch.Tensor,
        guidance_scale: float,
        views: slice | None = None,
    ) -> torch.Tensor:
        """Guided model output (in the scheduler's ``prediction_type``) for (n, C, h, w) latents.

        depth: (n, 1, h, w) in [-1, 1] as the depth2img pipeline normalizes it (near is high).
        embeds: all N views' embeddings from :meth:`encode_prompts`; ``views`` picks this chunk's
        (all of them when None).
        """

    @abstractmethod
    def decode(self, latents: torch.Tensor, views: slice | None = None) -> torch.Tensor:
        """(n, 3, H, W) images in [0, 1]; differentiable."""

    @abstractmethod
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """(N, C, h, w) latents of images in [0, 1]."""

    def prepare(self, views: ViewSet) -> None:  # noqa: B027 - optional hook
        """Called once before denoising a set of views; most backends need nothing."""

    def set_checkpointing(self, enabled: bool) -> None:  # noqa: B027 - optional hook
        """Gradient checkpointing of the decoder (less memory per view for some recomputation)."""

    @property
    def checkpointing(self) -> bool:
        return False

    @property
    def prediction_type(self) -> str:
        return str(getattr(self.scheduler.config, "prediction_type", "epsilon"))

    def weights_hash(self) -> str:
        return ""

    def describe(self) -> dict:
        return {
            "backend": self.name,
            "model_id": self.model_id,
            "weights_sha256": self.weights_hash(),
            "latent_channels": self.latent_channels,
            "vae_scale_factor": self.vae_scale_factor,
            "prediction_type": self.prediction_type,
            "device": str(self.device),
            "dtype": str(self.dtype).replace("torch.", ""),
        }


def depth_condition(depth: torch.Tensor, mask: torch.Tensor, size: int) -> torch.Tensor:
    """Rendered depth (N, H, W) (distance, background 0) -> (N, 1, size, size) depth2img condition.

    The SD2 depth model was trained on MiDaS-style inverse depth: near is high and the background is the
    farthest. Object depth is mapped to [0.5, 1] (near = 1), the background to 0 (as TEXTure does), then
    resized bicubic and min-max normalized per image to [-1, 1] as diffusers' depth2img pipeline does:
    the background becomes -1 and the nearest point 1.
    """
    d = depth.to(torch.float32)
    m = mask.to(torch.bool)
    big = torch.finfo(torch.float32).max
    dmin = torch.where(m, d, big).flatten(1).amin(1).view(-1, 1, 1)
    dmax = torch.where(m, d, -big).flatten(1).amax(1).view(-1, 1, 1)
    inv = 1.0 - (d - dmin) / (dmax - dmin).clamp_min(1e-6)
    disparity = torch.where(m, 0.5 + 0.5 * inv, 0.0)
    resized = F.interpolate(disparity[:, None], size=(size, size), mode="bicubic", align_corners=False)
    lo = resized.flatten(1).amin(1).view(-1, 1, 1, 1)
    hi = resized.flatten(1).amax(1).view(-1, 1, 1, 1)
    return 2.0 * (resized - lo) / (hi - lo).clamp_min(1e-6) - 1.0
