"""``tiny``: Stable Diffusion 2 depth's code path (:class:`engine.backends.unet.DepthUNetBackend`) with small
random-initialised components built in code, for tests and CPU machines (it makes noise, not textures);
and :func:`sd2_depth_architecture`, the full-size architecture with random weights, for what needs SD2's
real shapes and costs without its weights."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import torch

from engine.backends.base import LoadRequest
from engine.backends.schedulers import make_scheduler, sd2_ddim
from engine.backends.unet import Components, DepthUNetBackend


def _bytes_to_unicode() -> dict[int, str]:
    """GPT-2's reversible byte -> printable character table (CLIP's BPE alphabet)."""
    bs = (
        list(range(ord("!"), ord("~") + 1))
        + list(range(ord("¡"), ord("¬") + 1))
        + list(range(ord("®"), ord("ÿ") + 1))
    )
    cs = bs[:]
    extra = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + extra)
            extra += 1
    return dict(zip(bs, [chr(c) for c in cs]))


def tiny_tokenizer(folder: Path | None = None):
    """A character-level CLIPTokenizer from a vocab.json and merges.txt written here (no merges)."""
    from transformers import CLIPTokenizer

    if folder is None:  # the tokenizer reads its files once: a scratch folder that goes after
        with tempfile.TemporaryDirectory(prefix="meshtex-tok-") as tmp:
            return tiny_tokenizer(Path(tmp))
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    chars = list(_bytes_to_unicode().values())
    vocab: dict[str, int] = {}
    for c in chars:
        vocab[c] = len(vocab)
    for c in chars:
        vocab[c + "</w>"] = len(vocab)
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    return CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"), model_max_length=77)


def tiny_components(seed: int = 0, prediction_type: str = "epsilon", *, depth: bool = True) -> dict:
    """UNet (widths 32, 64; 5 input channels with ``depth``, else 4), a 4-level VAE (16-32), a 2-layer
    CLIP text model (32), DDIM; seeded."""
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    tokenizer = tiny_tokenizer()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        unet = UNet2DConditionModel(
            sample_size=64,
            in_channels=5 if depth else 4,
            out_channels=4,
            block_out_channels=(32, 64),
            layers_per_block=1,
            down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
            up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
            cross_attention_dim=32,
            attention_head_dim=(2, 4),
            use_linear_projection=True,
            norm_num_groups=8,
        )
        vae = AutoencoderKL(
            in_channels=3,
            out_channels=3,
            block_out_channels=(16, 32, 32, 32),
            down_block_types=("DownEncoderBlock2D",) * 4,
            up_block_types=("UpDecoderBlock2D",) * 4,
            latent_channels=4,
            layers_per_block=1,
            norm_num_groups=8,
            sample_size=128,
        )
        text_encoder = CLIPTextModel(
            CLIPTextConfig(
                hidden_size=32,
                intermediate_size=37,
                num_attention_heads=4,
                num_hidden_layers=2,
                vocab_size=len(tokenizer),
                max_position_embeddings=77,
                bos_token_id=tokenizer.bos_token_id,
                eos_token_id=tokenizer.eos_token_id,
                pad_token_id=tokenizer.pad_token_id,
                projection_dim=32,
            )
        )
    scheduler = sd2_ddim(prediction_type)
    return {
        "unet": unet,
        "vae": vae,
        "text_encoder": text_encoder,
        "tokenizer": tokenizer,
        "scheduler": scheduler,
    }


def save_tiny_pipeline(
    folder: str | os.PathLike[str],
    seed: int = 0,
    prediction_type: str = "epsilon",
    *,
    depth: bool = True,
    variant: str | None = None,
) -> Path:
    """Save tiny components in the SD2-depth diffusers layout (what the real loader reads), or with
    ``depth=False`` in the SD 2.1 base (text-to-image) layout; ``variant="fp16"`` saves fp16 variant
    files only, as fp16-only snapshots hold."""
    from diffusers import StableDiffusionDepth2ImgPipeline, StableDiffusionPipeline

    parts = tiny_components(seed, prediction_type, depth=depth)
    if depth:
        pipe = StableDiffusionDepth2ImgPipeline(**parts, depth_estimator=None, feature_extractor=None)
    else:
        pipe = StableDiffusionPipeline(
            **parts, safety_checker=None, feature_extractor=None, requires_safety_checker=False
        )
    if variant == "fp16":
        pipe = pipe.to(torch.float16)
    pipe.save_pretrained(folder, variant=variant)
    return Path(folder)


def load_tiny(
    *,
    seed: int = 0,
    device: str | torch.device = "cpu",
    scheduler: str = "ddim",
    dtype: torch.dtype | None = None,
    depth: bool = True,
) -> DepthUNetBackend:
    """``tiny``: small random components (the depth model, or with ``depth=False`` the text-to-image one)."""
    parts = tiny_components(seed, depth=depth)
    parts["scheduler"] = make_scheduler(scheduler, parts["scheduler"].config)
    device = torch.device(device)
    return DepthUNetBackend(
        Components(**parts),
        name="tiny" if depth else "tiny-t2i",
        model_id=f"meshtex/tiny{'' if depth else '-t2i'}-seed{seed}",
        device=device,
        dtype=dtype or torch.float32,
        depth=depth,
    )


# --------------------------------------------------------------------------------------------------
# the real architecture with random weights: the same shapes, FLOPs and memory as SD2-depth, no download

# per scale: UNet block widths and attention head dims, VAE widths, text encoder (width, MLP, heads, layers)
ARCHITECTURES = {
    "full": {
        "unet": {"block_out_channels": (320, 640, 1280, 1280), "attention_head_dim": (5, 10, 20, 20)},
        "vae": {"block_out_channels": (128, 256, 512, 512)},
        "text": {
            "hidden_size": 1024,
            "intermediate_size": 4096,
            "num_attention_heads": 16,
            "num_hidden_layers": 23,
        },
    },
    "smoke": {  # the same layout, scaled down: a code-path check in seconds
        "unet": {
            "block_out_channels": (32, 64, 64, 64),
            "attention_head_dim": (2, 4, 4, 4),
            "norm_num_groups": 8,
        },
        "vae": {"block_out_channels": (16, 32, 32, 32), "norm_num_groups": 8},
        "text": {
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_attention_heads": 4,
            "num_hidden_layers": 2,
        },
    },
}


def sd2_depth_architecture(
    scale: str = "full",
    *,
    seed: int = 0,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
) -> tuple[DepthUNetBackend, dict[str, int]]:
    """A :class:`DepthUNetBackend` with Stable Diffusion 2 depth's architecture and random weights
    (``scale`` "full": UNet 865.9M with 5 input channels, VAE 83.7M, the 23-layer 1024-wide text
    encoder 340.4M; "smoke": the same layout scaled down), DDIM with epsilon prediction as SD2-depth.
    The parameters are created on ``device`` from ``seed`` in float32, then cast once to ``dtype``.
    Returns the backend and the parameter count of each module. The output is noise: this is for
    timing, memory and dtype checks of the real shapes."""
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    if scale not in ARCHITECTURES:
        raise ValueError(f"scale must be one of {tuple(ARCHITECTURES)}, got {scale!r}")
    arch = ARCHITECTURES[scale]
    device = torch.device(device)
    tokenizer = tiny_tokenizer()  # character-level, 514 ids (< the vocabulary); its cost is negligible
    with torch.random.fork_rng(devices=[]), torch.device(device):
        torch.manual_seed(seed)
        unet = UNet2DConditionModel(
            sample_size=96,
            in_channels=5,
            out_channels=4,
            layers_per_block=2,
            down_block_types=(
                "CrossAttnDownBlock2D",
                "CrossAttnDownBlock2D",
                "CrossAttnDownBlock2D",
                "DownBlock2D",
            ),
            up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
            cross_attention_dim=arch["text"]["hidden_size"],
            use_linear_projection=True,
            **arch["unet"],
        )
        vae = AutoencoderKL(
            in_channels=3,
            out_channels=3,
            down_block_types=("DownEncoderBlock2D",) * 4,
            up_block_types=("UpDecoderBlock2D",) * 4,
            latent_channels=4,
            layers_per_block=2,
            sample_size=768,
            **arch["vae"],
        )
        text_encoder = CLIPTextModel(
            CLIPTextConfig(
                vocab_size=49408,
                max_position_embeddings=77,
                hidden_act="gelu",
                projection_dim=512,
                bos_token_id=tokenizer.bos_token_id,
                eos_token_id=tokenizer.eos_token_id,
                pad_token_id=tokenizer.pad_token_id,
                **arch["text"],
            )
        )
    counts = {
        name: sum(p.numel() for p in m.parameters())
        for name, m in (("unet", unet), ("vae", vae), ("text_encoder", text_encoder))
    }
    backend = DepthUNetBackend(
        Components(unet, vae, text_encoder, tokenizer, make_scheduler("ddim", sd2_ddim("epsilon").config)),
        name="sd2-depth-random" + ("" if scale == "full" else f"-{scale}"),
        model_id=f"random-init-{scale}-seed{seed}",
        device=device,
        dtype=dtype,
        weights_hash="random",
    )
    return backend, counts


def load(request: LoadRequest) -> DepthUNetBackend:
    """The registry's loader of ``tiny`` (its random weights from ``request.seed``)."""
    return load_tiny(seed=request.seed, device=request.device, scheduler=request.scheduler)


def load_images(request: LoadRequest) -> tuple[DepthUNetBackend, list[str]]:
    """The registry's images loader of ``tiny``: the tiny text-to-image model, no warnings."""
    return load_tiny(seed=request.seed, device=request.device, scheduler=request.scheduler, depth=False), []
