"""``oracle``: a test instrument whose right answer is known.

Its "denoiser" predicts, for each view, the noise that leads to the rendering of a textured reference
mesh from that view (x0 known), so texturing a mesh with it must reproduce the reference. Its VAE is a
pointwise, almost invertible colour codec (a latent pixel is a colour, 3 channels, scale factor 1 or 2),
so the figure it gives measures geometry, projection, fusion and the bake, not a codec. Optional seeded
per-view perturbations (a colour shift, a small pixel offset) make the views disagree: in the targets
(``perturb="targets"``: the views want different things, which SH order and alpha arbitrate) or in the
decoder (``perturb="decoder"``: the same latents decode differently per view, as SD's VAE does, which is
what GAN inversion repairs).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from engine.backends.base import DiffusionBackend, LoadRequest, ViewSet
from engine.meshdata import Mesh

BACKGROUND = 0.5


@dataclass(frozen=True)
class OracleOptions:
    """How the oracle errs, as a real model would: its VAE's ``scale_factor`` (1 or 2), a per-view
    ``color_shift`` (0 to 0.5), a per-view ``offset_px`` (0 to 8), drawn from ``seed``, and what they
    ``perturb``: the "targets" it denoises to, or the "decoder" (so Alg. 2 has something to repair)."""

    scale_factor: int = 1
    color_shift: float = 0.0
    offset_px: int = 0
    seed: int = 0
    perturb: str = "targets"

    def __post_init__(self) -> None:
        if self.scale_factor not in (1, 2):
            raise ValueError(f"scale_factor must be 1 or 2, got {self.scale_factor}")
        if not 0.0 <= self.color_shift <= 0.5:
            raise ValueError(f"color_shift must be in [0, 0.5], got {self.color_shift}")
        if not 0 <= self.offset_px <= 8:
            raise ValueError(f"offset_px must be in [0, 8], got {self.offset_px}")
        if self.perturb not in ("targets", "decoder"):
            raise ValueError(f"perturb must be 'targets' or 'decoder', got {self.perturb!r}")


class OracleBackend(DiffusionBackend):
    name = "oracle"
    latent_channels = 3

    def __init__(
        self,
        reference: Mesh,
        options: OracleOptions = OracleOptions(),
        *,
        device: str | torch.device = "cpu",
        looks: dict[str, Mesh] | None = None,
        later_reference: Mesh | None = None,
    ) -> None:
        from engine.backends.schedulers import sd2_ddim

        scale_factor, color_shift, offset_px, seed = (
            options.scale_factor, options.color_shift, options.offset_px, options.seed
        )  # fmt: skip
        perturb = options.perturb
        self.reference = reference
        # the reference of every diffusion after the first (the fill's), so that a test sees which
        # pass painted what
        self.first_reference, self.later_reference, self.passes = reference, later_reference, 0
        self.looks = dict(looks or {})  # prompt -> its own reference, for jobs with several looks
        self.perturb = perturb
        self.vae_scale_factor = scale_factor
        self.resolution_multiple = 8
        self.color_shift, self.offset_px, self.seed = color_shift, offset_px, seed
        self.device = torch.device(device)
        self.dtype = torch.float32
        self.model_id = f"oracle:{reference.name}"
        self.scheduler = sd2_ddim()
        self._targets: torch.Tensor | None = None
        self._shift: torch.Tensor | None = None
        self._offsets: torch.Tensor | None = None

    def prepare(self, views: ViewSet) -> None:
        """Render the reference at the views (image resolution) and keep the encoded x0 targets."""
        if self.later_reference is not None:
            self.reference = self.first_reference if self.passes == 0 else self.later_reference
        self.passes += 1
        from engine.geometry.raster import rasterize
        from engine.geometry.render import material_colors

        res = views.latent_resolution * self.vae_scale_factor
        prompts = list(views.prompts) or [""] * len(views.cameras)
        refs = [self.looks.get(p, self.reference) for p in prompts]
        colors = torch.zeros(len(refs), 3, res, res)
        masks = torch.zeros(len(refs), res, res, dtype=torch.bool)
        for ref in {id(r): r for r in refs}.values():  # each reference rendered once, at its rows
            rows = [i for i, r in enumerate(refs) if r is ref]
            gbuf = rasterize(
                views.glctx,
                ref.normalized_vertices(),
                ref.faces,
                [views.cameras[i] for i in rows],
                res,
                uv=ref.uv,
                face_mask=ref.valid_faces(),
            )
            colors[rows], masks[rows] = material_colors(ref, gbuf), gbuf.mask
        gen = torch.Generator().manual_seed(self.seed)
        n = colors.shape[0]
        self._shift = torch.randn(n, 3, 1, 1, generator=gen) * self.color_shift
        self._offsets = torch.randint(-self.offset_px, self.offset_px + 1, (n, 2), generator=gen)
        if self.perturb == "targets":
            colors = self._perturbed(colors)
        img = torch.where(masks[:, None], colors, BACKGROUND)
        self._targets = self.encode(img).to(self.device)

    def _perturbed(self, images: torch.Tensor, views: slice | None = None) -> torch.Tensor:
        """Each view's colour shift and pixel offset (``images`` are the views ``views``, all if None)."""
        pick = views or slice(0, len(images))
        out = images + self._shift[pick].to(images.device)
        if self.offset_px > 0:
            offsets = self._offsets[pick]
            out = torch.stack(
                [torch.roll(out[i], tuple(offsets[i].tolist()), dims=(1, 2)) for i in range(len(out))]
            )
        return out.clamp(0.0, 1.0)

    def encode_prompts(self, prompts: Sequence[str], negative: Sequence[str]) -> torch.Tensor:
        return torch.zeros(len(prompts) + len(negative), 1, 1, device=self.device)

    def predict_noise(
        self, latents, timestep, embeds, depth, guidance_scale: float, views: slice | None = None
    ) -> torch.Tensor:
        if self._targets is None:
            raise RuntimeError("OracleBackend.prepare() must run before predict_noise()")
        targets = self._targets[views or slice(None)]
        if targets.shape != latents.shape:
            raise ValueError(
                f"latents {tuple(latents.shape)} do not match the oracle's views {tuple(targets.shape)}"
            )
        abar = self.scheduler.alphas_cumprod[int(timestep)].to(latents.device, latents.dtype)
        return (latents - abar.sqrt() * targets) / (1.0 - abar).sqrt()

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        x = images.to(self.device, torch.float32) * 2.0 - 1.0
        if self.vae_scale_factor > 1:
            x = F.avg_pool2d(x, self.vae_scale_factor)
        return x

    def decode(self, latents: torch.Tensor, views: slice | None = None) -> torch.Tensor:
        x = latents.to(self.device, torch.float32)
        if self.vae_scale_factor > 1:
            x = F.interpolate(x, scale_factor=self.vae_scale_factor, mode="bilinear", align_corners=False)
        images = ((x + 1.0) / 2.0).clamp(0.0, 1.0)
        if self.perturb == "decoder" and self._shift is not None:
            pick = views or slice(0, len(images))
            if len(self._shift[pick]) == len(images):
                images = self._perturbed(images, pick)
        return images

    def weights_hash(self) -> str:
        h = hashlib.sha256()
        h.update(self.reference.vertices.tobytes())
        h.update(self.reference.faces.tobytes())
        for m in self.reference.materials:
            if m.image is not None:
                h.update(m.image.tobytes())
        h.update(
            f"{self.vae_scale_factor}:{self.color_shift}:{self.offset_px}:{self.seed}:{self.perturb}".encode()
        )
        return h.hexdigest()


ORACLE_OPTIONS = ("scale_factor", "color_shift", "offset_px", "perturb")


def load(request: LoadRequest) -> OracleBackend:
    """The registry's loader of ``oracle``: on ``request.reference`` (a job's own mesh, or the reference
    the command line names as ``oracle:PATH``), with the options of :data:`ORACLE_OPTIONS`."""
    if request.reference is None:
        raise ValueError(
            "model 'oracle' paints a reference mesh: give it one (oracle:PATH on the command line)"
        )
    unknown = sorted(set(request.options) - set(ORACLE_OPTIONS))
    if unknown:
        raise ValueError(f"the oracle's options are {', '.join(ORACLE_OPTIONS)}, got {unknown}")
    options = OracleOptions(seed=request.seed, **request.options)
    return OracleBackend(request.reference, options, device=request.device)
