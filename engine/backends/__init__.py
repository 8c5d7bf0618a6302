"""Diffusion backends: ``sd2-depth`` (the real model), ``tiny`` (small random components) and
``oracle:REFERENCE`` (a test instrument). Heavy imports happen inside :func:`load_backend`."""

from __future__ import annotations

import os

from engine.backends.base import DiffusionBackend, ViewSet, depth_condition
from engine.params import MODELS


def load_backend(
    spec: str,
    *,
    device: str = "cpu",
    model_path: str | os.PathLike[str] | None = None,
    scheduler: str = "ddim",
    seed: int = 0,
    oracle_shift: float = 0.0,
    oracle_offset: int = 0,
    oracle_scale: int = 1,
    oracle_texture: str | None = None,
    oracle_perturb: str = "targets",
) -> DiffusionBackend:
    """A backend from its spec: ``sd2-depth``, ``tiny`` or ``oracle:PATH`` (a textured reference mesh)."""
    name, _, arg = spec.partition(":")
    if name == "sd2-depth":
        from engine.backends.sd2 import load_sd2_depth

        return load_sd2_depth(model_path, device=device, scheduler=scheduler)
    if name == "tiny":
        from engine.backends.sd2 import load_tiny

        return load_tiny(seed=seed, device=device, scheduler=scheduler)
    if name == "oracle":
        if not arg:
            raise ValueError("model 'oracle' needs a reference mesh: oracle:PATH")
        if scheduler != "ddim":
            raise ValueError(f"the oracle runs with the ddim scheduler, got {scheduler!r}")
        from engine.backends.oracle import OracleBackend
        from engine.mesh import load_mesh

        reference = load_mesh(arg)
        if oracle_texture:
            import numpy as np
            from PIL import Image

            reference = reference.with_texture(np.asarray(Image.open(oracle_texture).convert("RGBA")))
        return OracleBackend(
            reference,
            scale_factor=oracle_scale,
            color_shift=oracle_shift,
            offset_px=oracle_offset,
            device=device,
        )
    raise ValueError(f"model must be one of {MODELS} (oracle as oracle:PATH), got {spec!r}")


def deterministic_cuda(device: str) -> bool:
    """Make a CUDA process give the same texture for the same inputs and seed: deterministic kernels
    where torch has them (``index_add_``, which the texture-space sums use, convolutions; cuBLAS with a
    fixed workspace), a warning where it has none. A no-op (False) for other devices. Call it once,
    before the first CUDA work (the worker and the CLI do)."""
    if not str(device).startswith("cuda"):
        return False
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    import torch

    torch.backends.cudnn.benchmark = False
    torch.use_deterministic_algorithms(True, warn_only=True)
    return True


def load_images_backend(
    spec: str,
    *,
    device: str = "cpu",
    model_path: str | os.PathLike[str] | None = None,
    t2i_model_path: str | os.PathLike[str] | None = None,
    scheduler: str = "ddim",
    seed: int = 0,
) -> tuple[DiffusionBackend, list[str]]:
    """The backend for Alg. 1 (consistent 2D diffusion) and its warnings. Alg. 1 has no geometry, so it
    runs on a text-to-image SD 2.x model (SD 2.1 base, looked for in ``t2i_model_path``, then
    MESHTEX_T2I_MODEL_PATH, then the Hugging Face cache); without one, ``sd2-depth`` with a flat depth map
    (outside what it was trained on), and a warning saying so. ``tiny`` is the tiny text-to-image model."""
    name = spec.partition(":")[0]
    if name == "tiny":
        from engine.backends.sd2 import load_tiny

        return load_tiny(seed=seed, device=device, scheduler=scheduler, depth=False), []
    if name != "sd2-depth":
        raise ValueError(f"model must be sd2-depth or tiny for images (the oracle needs a mesh): {spec!r}")
    from engine.backends.sd2 import ModelNotFoundError, load_sd2_depth, load_sd2_t2i

    try:
        return load_sd2_t2i(t2i_model_path, device=device, scheduler=scheduler), []
    except ModelNotFoundError as exc:
        backend = load_sd2_depth(model_path, device=device, scheduler=scheduler)
        return backend, [
            "no text-to-image SD 2.x model was found, so Alg. 1 ran on sd2-depth with a flat depth map, "
            f"which it was not trained on: {exc.message}"
        ]


__all__ = [
    "MODELS",
    "DiffusionBackend",
    "ViewSet",
    "depth_condition",
    "deterministic_cuda",
    "load_backend",
    "load_images_backend",
]
