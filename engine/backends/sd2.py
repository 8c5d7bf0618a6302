"""Stable Diffusion 2 depth through diffusers components (:class:`DepthUNetBackend`, the schedulers and
the offline loading of the weights). ``tiny`` and the random full-size architecture, which run the same
code path with components built in code, are :mod:`engine.backends.tiny`.

The real weights load strictly offline from a local directory (``MESHTEX_MODEL_PATH``) or the Hugging
Face cache; they are never downloaded at run time.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path

import torch

from engine.backends.base import DiffusionBackend
from engine.errors import EngineError
from engine.params import BOUNDS, SCHEDULERS

SD2_DEPTH_REPO = "stabilityai/stable-diffusion-2-depth"
SD2_T2I_REPO = "stabilityai/stable-diffusion-2-1-base"
COMPONENTS = ("unet", "vae", "text_encoder", "tokenizer", "scheduler")


class ModelNotFoundError(EngineError):
    """The model's weights are not on this machine."""

    code = "model_not_found"


def sd2_ddim(prediction_type: str = "epsilon"):
    """DDIM with Stable Diffusion 2's noise schedule (scaled linear betas 0.00085 to 0.012)."""
    from diffusers import DDIMScheduler

    return DDIMScheduler(
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule="scaled_linear",
        clip_sample=False,
        set_alpha_to_one=False,
        steps_offset=1,
        prediction_type=prediction_type,
    )


def make_scheduler(name: str, config):
    """A diffusers scheduler by name, built from a model's scheduler config, set up so that its
    ``step()`` advances the sample it is given: the pipeline passes the rendered, fused latents there,
    and a sampler that rebuilds its state from its own history would undo the fusion. So DDIM never
    clips (whatever the snapshot's file says), and UniPC runs its predictor only: its corrector
    recomputes the sample from its own ``last_sample``. Euler and DPM-Solver++ step from the sample
    given (``tests/engine/backends/test_backends.py`` checks each)."""
    from diffusers import (
        DDIMScheduler,
        DPMSolverMultistepScheduler,
        EulerDiscreteScheduler,
        UniPCMultistepScheduler,
    )

    classes = {
        "ddim": DDIMScheduler,
        "euler": EulerDiscreteScheduler,
        "dpmsolver++": DPMSolverMultistepScheduler,
        "unipc": UniPCMultistepScheduler,
    }
    if name not in classes:
        raise ValueError(f"scheduler must be one of {SCHEDULERS}, got {name!r}")
    overrides: dict = {}
    if name == "ddim":
        overrides = {"clip_sample": False, "thresholding": False}
    elif name == "unipc":
        overrides = {"disable_corrector": list(range(int(BOUNDS["steps"][1]) + 1))}
    return classes[name].from_config(config, **overrides)


def _placed(module, device: torch.device, dtype: torch.dtype):
    """Move a module (casting only when its dtype differs) and freeze it for inference."""
    first = next(module.parameters())
    if first.device != device or first.dtype != dtype:  # loaded in place already: leave it
        module = module.to(device) if first.dtype == dtype else module.to(device, dtype)
    return module.eval().requires_grad_(False)


class DepthUNetBackend(DiffusionBackend):
    """A latent diffusion model (UNet, VAE, CLIP text encoder): depth-conditioned (the UNet takes the
    latents plus one depth channel, as SD2-depth) or, with ``depth=False``, plain text-to-image (as SD
    2.1 base, for Alg. 1; the depth argument of :meth:`predict_noise` is then ignored)."""

    def __init__(
        self,
        *,
        unet,
        vae,
        text_encoder,
        tokenizer,
        scheduler,
        name: str,
        model_id: str,
        device: torch.device,
        dtype: torch.dtype,
        weights_hash: str = "",
        depth: bool = True,
    ) -> None:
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
        self.tokenizer = tokenizer
        self.scheduler = scheduler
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


# --------------------------------------------------------------------------------------------------
# the real model


def _candidate_dirs(model_path: str | os.PathLike[str] | None, env: str, repo: str) -> list[Path]:
    if model_path:
        return [Path(model_path)]
    found: list[Path] = []
    if os.environ.get(env):
        found.append(Path(os.environ[env]))
    try:
        from huggingface_hub import snapshot_download

        found.append(Path(snapshot_download(repo, local_files_only=True)))
    except Exception:
        pass
    return found


def _hf_cache_dir() -> str:
    try:
        from huggingface_hub.constants import HF_HUB_CACHE

        return str(HF_HUB_CACHE)
    except Exception:  # pragma: no cover
        return "~/.cache/huggingface/hub"


def _find(model_path, env: str, repo: str, what: str) -> Path:
    looked = []
    for path in _candidate_dirs(model_path, env, repo):
        missing = [c for c in COMPONENTS if not (path / c).is_dir()]
        if path.is_dir() and (path / "model_index.json").is_file() and not missing:
            return path
        looked.append(f"{path} ({'missing ' + ', '.join(missing) if path.is_dir() else 'no such directory'})")
    where = "; ".join(looked) if looked else f"{env} is unset"
    raise ModelNotFoundError(
        f"{what} weights not found (looked in: {where}; and the Hugging Face cache "
        f"{_hf_cache_dir()} for {repo}). Weights are never downloaded at run time: put a "
        f"diffusers-format copy in a directory and set {env} to it."
    )


def find_sd2_depth(model_path: str | os.PathLike[str] | None = None) -> Path:
    """The directory of a complete SD2-depth pipeline, or :class:`ModelNotFoundError` saying where."""
    return _find(model_path, "MESHTEX_MODEL_PATH", SD2_DEPTH_REPO, "Stable Diffusion 2 depth")


def find_sd2_t2i(model_path: str | os.PathLike[str] | None = None) -> Path:
    """The directory of a text-to-image SD 2.x pipeline (SD 2.1 base layout) for Alg. 1."""
    return _find(
        model_path, "MESHTEX_T2I_MODEL_PATH", SD2_T2I_REPO, "Stable Diffusion 2.1 base (text-to-image)"
    )


def _files_hash(path: Path) -> str:
    """sha256 over the names, sizes and first/last MiB of the weight files (cheap and stable)."""
    h = hashlib.sha256()
    for f in sorted(path.rglob("*")):
        if f.is_file() and f.suffix in (".safetensors", ".bin", ".json", ".txt"):
            h.update(str(f.relative_to(path)).encode())
            size = f.stat().st_size
            h.update(str(size).encode())
            with open(f, "rb") as fh:
                h.update(fh.read(1 << 20))
                if size > 2 << 20:
                    fh.seek(-(1 << 20), os.SEEK_END)
                    h.update(fh.read())
    return h.hexdigest()


def weights_variant(folder: Path, dtype: torch.dtype) -> str | None:
    """``"fp16"`` when a component's folder (``unet``, ``vae``, ...) has fp16 variant files and either
    fp16 is wanted or they are its only weights (then upcast on load); None for the plain files."""
    files = folder.iterdir() if folder.is_dir() else ()
    names = [f.name for f in files if f.suffix in (".safetensors", ".bin")]
    has_fp16 = any(".fp16." in n for n in names)
    has_plain = any(".fp16." not in n for n in names)
    if has_fp16 and (dtype == torch.float16 or not has_plain):
        return "fp16"
    return None


def _load_components(path: Path, device: torch.device, dtype: torch.dtype):
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer

    # straight to the device in the target dtype: no float32 copy in host memory
    placement = {"device_map": str(device)} if device.type == "cuda" else {}

    def common(component: str) -> dict:
        variant = weights_variant(path / component, dtype)  # per component: snapshots mix them
        return {"subfolder": component, "variant": variant, "local_files_only": True, **placement}

    try:
        unet = UNet2DConditionModel.from_pretrained(path, torch_dtype=dtype, **common("unet"))
        vae = AutoencoderKL.from_pretrained(path, torch_dtype=dtype, **common("vae"))
        text_encoder = CLIPTextModel.from_pretrained(path, dtype=dtype, **common("text_encoder"))
        tokenizer = CLIPTokenizer.from_pretrained(path, subfolder="tokenizer", local_files_only=True)
        config = json.loads((path / "scheduler" / "scheduler_config.json").read_text())
    except (OSError, ValueError, json.JSONDecodeError) as exc:
        raise ModelNotFoundError(f"the model in {path} is incomplete or unreadable: {exc}") from exc
    return {"unet": unet, "vae": vae, "text_encoder": text_encoder, "tokenizer": tokenizer}, config


def load_sd2_depth(
    model_path: str | os.PathLike[str] | None = None,
    *,
    device: str | torch.device = "cpu",
    dtype: torch.dtype | None = None,
    scheduler: str = "ddim",
    name: str = "sd2-depth",
) -> DepthUNetBackend:
    """Load SD2-depth components offline (diffusers layout: unet, vae, text_encoder, tokenizer, scheduler).
    On CUDA the weights load in fp16 (the ``fp16`` variant files when the snapshot has them) straight
    onto the device; a snapshot with only the fp16 variant loads on the CPU too (upcast)."""
    return _load_pipeline(find_sd2_depth(model_path), device, dtype, scheduler, name, depth=True)


def load_sd2_t2i(
    model_path: str | os.PathLike[str] | None = None,
    *,
    device: str | torch.device = "cpu",
    dtype: torch.dtype | None = None,
    scheduler: str = "ddim",
    name: str = "sd2-t2i",
) -> DepthUNetBackend:
    """Load a text-to-image SD 2.x model (SD 2.1 base layout) offline, as :func:`load_sd2_depth`."""
    return _load_pipeline(find_sd2_t2i(model_path), device, dtype, scheduler, name, depth=False)


def _load_pipeline(path: Path, device, dtype, scheduler: str, name: str, *, depth: bool) -> DepthUNetBackend:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    device = torch.device(device)
    if dtype is None:
        dtype = torch.float16 if device.type == "cuda" else torch.float32
    parts, config = _load_components(path, device, dtype)
    return DepthUNetBackend(
        **parts,
        scheduler=make_scheduler(scheduler, config),
        name=name,
        model_id=str(path),
        device=device,
        dtype=dtype,
        weights_hash=_files_hash(path),
        depth=depth,
    )


# --------------------------------------------------------------------------------------------------
# tiny: small random components, seeded
