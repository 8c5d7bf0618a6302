"""Stable Diffusion 2 depth: the offline loading of its weights into a
:class:`engine.backends.unet.DepthUNetBackend`, and the registry's loaders of ``sd2-depth`` (:func:`load`,
:func:`load_images`, :func:`has_weights`). ``tiny`` and the random full-size architecture, which run the
same code path with components built in code, are :mod:`engine.backends.tiny`.

The real weights load strictly offline from a local directory (``MESHTEX_MODEL_PATH``) or the Hugging
Face cache; they are never downloaded at run time.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch

from engine.backends.base import LoadRequest
from engine.backends.schedulers import make_scheduler
from engine.backends.unet import Components, DepthUNetBackend
from engine.errors import EngineError

SD2_DEPTH_REPO = "stabilityai/stable-diffusion-2-depth"
SD2_T2I_REPO = "stabilityai/stable-diffusion-2-1-base"
COMPONENTS = ("unet", "vae", "text_encoder", "tokenizer", "scheduler")


class ModelNotFoundError(EngineError):
    """The model's weights are not on this machine."""

    code = "model_not_found"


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
        Components(**parts, scheduler=make_scheduler(scheduler, config)),
        name=name,
        model_id=str(path),
        device=device,
        dtype=dtype,
        weights_hash=_files_hash(path),
        depth=depth,
    )


# --------------------------------------------------------------------------------------------------
# tiny: small random components, seeded


def load(request: LoadRequest) -> DepthUNetBackend:
    """The registry's loader of ``sd2-depth``."""
    return load_sd2_depth(request.model_path, device=request.device, scheduler=request.scheduler)


def load_images(request: LoadRequest) -> tuple[DepthUNetBackend, list[str]]:
    """The backend of Alg. 1 (no geometry) and its warnings: a text-to-image SD 2.x model (SD 2.1 base,
    in ``t2i_model_path``, then MESHTEX_T2I_MODEL_PATH, then the Hugging Face cache); without one,
    ``sd2-depth`` with a flat depth map (outside what it was trained on), and a warning saying so."""
    try:
        return load_sd2_t2i(request.t2i_model_path, device=request.device, scheduler=request.scheduler), []
    except ModelNotFoundError as exc:
        backend = load(request)
        return backend, [
            f"no text-to-image SD 2.x model was found, so Alg. 1 ran on {backend.name} with a flat depth "
            f"map, which it was not trained on: {exc.message}"
        ]


def has_weights(model_path: str | os.PathLike[str] | None = None) -> bool:
    """Whether SD2-depth's weights are on this machine (``model_path``, MESHTEX_MODEL_PATH, the cache)."""
    try:
        find_sd2_depth(model_path)
        return True
    except ModelNotFoundError:
        return False
