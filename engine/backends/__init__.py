"""Diffusion backends: ``sd2-depth`` (the real model, :mod:`engine.backends.sd2`), ``tiny`` (small
random components, :mod:`engine.backends.tiny`) and the oracle (a test instrument,
:mod:`engine.backends.oracle`). A backend is chosen from its name by
:func:`engine.pipeline.job.load_backend`."""

from __future__ import annotations

import os

from engine.backends.base import DiffusionBackend, ViewSet, depth_condition
from engine.params import MODELS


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
    "MODELS",
    "DiffusionBackend",
    "ViewSet",
    "depth_condition",
    "deterministic_cuda",
]
