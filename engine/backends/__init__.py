"""Diffusion backends, one module each, named in :mod:`engine.registry` and loaded by name by
:func:`engine.backends.loading.load_backend`; the interface is :mod:`engine.backends.base`, the
schedulers :mod:`engine.backends.schedulers`, the diffusers latent model :mod:`engine.backends.unet`."""

from __future__ import annotations

import os

from engine.backends.base import DiffusionBackend, ViewSet, depth_condition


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


__all__ = [
    "DiffusionBackend",
    "ViewSet",
    "depth_condition",
    "deterministic_cuda",
]
